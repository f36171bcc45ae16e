/*
 * One fused Chebyshev step of the voxel-stencil heat operator
 * (hksmooth.solvers.operators.VoxelStencilHeatOperator.step, one column).
 *
 * The NumPy implementation makes about ten passes over each cache-sized chunk
 * (a shift, the block-row products, the diagonal, the recurrence, one pass per
 * accumulator); this makes one.  It computes exactly the same sums in the same
 * order per voxel up to the association of additions, so the two agree to
 * rounding (tests/test_cstencil.py).
 *
 * Layout (hksmooth.fem.stencil.VoxelBlockLayout): R stored blocks of B voxels,
 * a state vector holds (R + 2) * B values with one zero block of padding on
 * each side.  For voxel j (0 <= j < R * B, padded index jp = j + B):
 *
 *   z  = wz (X[jp - 1] + X[jp + 1])                        (pure last-axis pairs)
 *      + sum over groups g:  P_g[j + dz_g]                 (other offsets)
 *        with P_g[q] = sum_{e in row q / B of A_g} a_e X[B + col_e B + q % B]
 *        and P_g[q] = 0 outside 0 <= q < R B
 *   Tk = mw[j] z + dd[j] X[jp]            then  Tk /= 2 (k = 1)  or  Tk -= T[jp]
 *   out[jp] = Tk,  acc_i[jp] += c_i Tk
 *
 * out may be T (read and written at jp only); it is never X.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <string.h>

#include "buffers.h"

/* On x86-64 Linux with GCC the two loops are also compiled for x86-64-v3 (AVX2, FMA) and
   the best version is picked when the module loads (function multi-versioning): a
   portable build that still uses the wider vectors where the processor has them. */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__) && __GNUC__ >= 11
#define HK_CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define HK_CLONES
#endif

#if defined(__GNUC__)
#define HK_INLINE __attribute__((always_inline))
#else
#define HK_INLINE
#endif

/* HK_SCALAR_ROWS (-DHK_SCALAR_ROWS): build the scalar rows only, as other compilers do */
#if defined(__GNUC__) && !defined(HK_SCALAR_ROWS)
/* 32-byte vectors (AVX2; split in two elsewhere), loads and stores at any element boundary */
#define HK_VBYTES 32
#define HK_ROW16 1
typedef double hk_vf64 __attribute__((vector_size(HK_VBYTES), aligned(sizeof(double))));
typedef float hk_vf32 __attribute__((vector_size(HK_VBYTES), aligned(sizeof(float))));
#else
#define HK_VBYTES 32
#define HK_ROW16 0
typedef double hk_vf64; /* unused: row16 is never called */
typedef float hk_vf32;
#endif

#define MAX_GROUPS 3
#define MAX_ACCS 64
#define MAX_SWEEP 8
/* rows a sweep's front does per visit: long enough runs of each array for the hardware
   prefetchers (one row per visit, 2 cache lines per stream, measured 1.5x slower than
   plain steps on an AMD EPYC), short enough that the fronts' rows stay in cache */
#define SWEEP_ROWS 64

typedef struct {
    long dz;
    const int *indptr;
    const int *indices;
    const void *data;
} group_t;

#define DEFINE_STEP(SUFFIX, REAL, VEC)                                                      \
/* z += the group's products for row r (dz != 0): P on row r shifted by dz, voxel i     \
   reading P[j0 + i + dz], and the one voxel whose source is the neighbouring row */     \
static inline HK_INLINE void shifted_##SUFFIX(REAL *z, const REAL *X, const group_t *gr,  \
                                             long B, long R, long r)                    \
{                                                                                        \
    const long dz = gr->dz;                                                              \
    const int *ip = gr->indptr;                                                          \
    const int *ix = gr->indices;                                                         \
    const REAL *a = (const REAL *)gr->data;                                              \
    const long lo = dz > 0 ? 0 : 1; /* the voxels whose source lies in row r */          \
    const long hi = dz > 0 ? B - 1 : B;                                                  \
    for (int e = ip[r]; e < ip[r + 1]; e++) {                                            \
        const REAL w = a[e];                                                             \
        const REAL *Xc = X + B + (long)ix[e] * B + dz;                                   \
        for (long i = lo; i < hi; i++) z[i] += w * Xc[i];                                \
    }                                                                                    \
    const long rr = dz > 0 ? r + 1 : r - 1;                                              \
    if (rr >= 0 && rr < R) {                                                             \
        const long i = dz > 0 ? B - 1 : 0;                                               \
        const long q = dz > 0 ? 0 : B - 1; /* position inside row rr */                  \
        REAL s = 0;                                                                      \
        for (int e = ip[rr]; e < ip[rr + 1]; e++) s += a[e] * X[B + (long)ix[e] * B + q]; \
        z[i] += s;                                                                       \
    }                                                                                    \
}                                                                                        \
                                                                                         \
/* one block row r of the step */                                                        \
static inline HK_INLINE void row_impl_##SUFFIX(const REAL *X, const REAL *T, REAL *out, REAL **accs, \
                                const REAL *c, int n_accs, const group_t *groups,         \
                                int n_groups, int use_z, const REAL *dd, const REAL *mw,  \
                                int half, long B, long R, long r)                         \
{                                                                                        \
    REAL z[512];                                                                         \
    const long j0 = r * B;                                                               \
    const REAL *Xr = X + B + j0;                                                         \
    if (use_z) {                                                                         \
        for (long i = 0; i < B; i++) z[i] = Xr[i - 1] + Xr[i + 1];                       \
    } else {                                                                             \
        for (long i = 0; i < B; i++) z[i] = 0;                                           \
    }                                                                                    \
    for (int g = 0; g < n_groups; g++) {                                                 \
        const long dz = groups[g].dz;                                                    \
        const int *ip = groups[g].indptr;                                                \
        const int *ix = groups[g].indices;                                               \
        const REAL *a = (const REAL *)groups[g].data;                                    \
        if (dz == 0) {                                                                   \
            for (int e = ip[r]; e < ip[r + 1]; e++) {                                    \
                const REAL w = a[e];                                                     \
                const REAL *Xc = X + B + (long)ix[e] * B;                                \
                for (long i = 0; i < B; i++) z[i] += w * Xc[i];                          \
            }                                                                            \
            continue;                                                                    \
        }                                                                                \
        shifted_##SUFFIX(z, X, &groups[g], B, R, r);                                     \
    }                                                                                    \
    const REAL *ddr = dd + j0, *mwr = mw + j0;                                           \
    REAL *outr = out + B + j0;                                                           \
    if (half) {                                                                          \
        for (long i = 0; i < B; i++) outr[i] = (REAL)0.5 * (mwr[i] * z[i] + ddr[i] * Xr[i]); \
    } else {                                                                             \
        const REAL *Tr = T + B + j0;                                                     \
        for (long i = 0; i < B; i++) outr[i] = mwr[i] * z[i] + ddr[i] * Xr[i] - Tr[i];   \
    }                                                                                    \
    for (int k = 0; k < n_accs; k++) {                                                   \
        REAL *ar = accs[k] + B + j0;                                                     \
        const REAL ck = c[k];                                                            \
        for (long i = 0; i < B; i++) ar[i] += ck * outr[i];                              \
    }                                                                                    \
}                                                                                        \
                                                                                         \
/* row r for blocks of 16 voxels (the layout's default) with the sums in vector registers: \
   the same arithmetic as row_impl, in the same order, per voxel.  GCC and clang vector    \
   extensions; other compilers take row_impl. */                                         \
static inline HK_INLINE void row16_##SUFFIX(const REAL *X, const REAL *T, REAL *out, REAL **accs, \
                                const REAL *c, int n_accs, const group_t *groups,         \
                                int n_groups, int use_z, const REAL *dd, const REAL *mw,  \
                                int half, long R, long r)                                 \
{                                                                                        \
    enum { L = HK_VBYTES / sizeof(REAL), NV = 16 / L };                                  \
    VEC z[NV], o[NV];                                                                    \
    const long j0 = r * 16;                                                              \
    const REAL *Xr = X + 16 + j0;                                                        \
    for (int v = 0; v < NV; v++)                                                         \
        z[v] = use_z ? *(const VEC *)(Xr + v * L - 1) + *(const VEC *)(Xr + v * L + 1)    \
                     : (VEC){0};                                                         \
    int shifted = 0;                                                                     \
    for (int g = 0; g < n_groups; g++) {                                                 \
        if (groups[g].dz != 0) {                                                         \
            shifted = 1;                                                                 \
            continue;                                                                    \
        }                                                                                \
        const int *ip = groups[g].indptr;                                                \
        const int *ix = groups[g].indices;                                               \
        const REAL *a = (const REAL *)groups[g].data;                                    \
        for (int e = ip[r]; e < ip[r + 1]; e++) {                                        \
            const REAL w = a[e];                                                         \
            const REAL *Xc = X + 16 + (long)ix[e] * 16;                                  \
            for (int v = 0; v < NV; v++) z[v] += w * *(const VEC *)(Xc + v * L);         \
        }                                                                                \
    }                                                                                    \
    if (shifted) { /* a 26- or 18-neighbour stencil: the shifted groups on a copy */     \
        REAL zs[16];                                                                     \
        memcpy(zs, z, sizeof z);                                                        \
        for (int g = 0; g < n_groups; g++)                                               \
            if (groups[g].dz != 0) shifted_##SUFFIX(zs, X, &groups[g], 16, R, r);        \
        memcpy(z, zs, sizeof z);                                                        \
    }                                                                                    \
    const REAL *ddr = dd + j0, *mwr = mw + j0, *Tr = half ? NULL : T + 16 + j0;          \
    REAL *outr = out + 16 + j0;                                                          \
    for (int v = 0; v < NV; v++) {                                                       \
        const VEC t = *(const VEC *)(mwr + v * L) * z[v] + *(const VEC *)(ddr + v * L) * *(const VEC *)(Xr + v * L); \
        o[v] = half ? (REAL)0.5 * t : t - *(const VEC *)(Tr + v * L);                    \
        *(VEC *)(outr + v * L) = o[v];                                                   \
    }                                                                                    \
    for (int k = 0; k < n_accs; k++) {                                                   \
        REAL *ar = accs[k] + 16 + j0;                                                    \
        const REAL ck = c[k];                                                            \
        for (int v = 0; v < NV; v++) *(VEC *)(ar + v * L) += ck * o[v];                  \
    }                                                                                    \
}                                                                                        \
                                                                                         \
static inline HK_INLINE void row_##SUFFIX(const REAL *X, const REAL *T, REAL *out, REAL **accs, \
                                const REAL *c, int n_accs, const group_t *groups,         \
                                int n_groups, int use_z, const REAL *dd, const REAL *mw,  \
                                int half, long B, long R, long r)                         \
{                                                                                        \
    if (HK_ROW16 && B == 16)                                                             \
        row16_##SUFFIX(X, T, out, accs, c, n_accs, groups, n_groups, use_z, dd, mw, half, R, r); \
    else                                                                                 \
        row_impl_##SUFFIX(X, T, out, accs, c, n_accs, groups, n_groups, use_z, dd, mw, half, B, R, r); \
}                                                                                        \
                                                                                         \
HK_CLONES static void step_##SUFFIX(const REAL *X, const REAL *T, REAL *out, REAL **accs,           \
                          const double *coefs, int n_accs, const group_t *groups,         \
                          int n_groups, int use_z, const REAL *dd, const REAL *mw,        \
                          int half, long B, long R)                                       \
{                                                                                        \
    REAL c[MAX_ACCS];                                                                    \
    for (int i = 0; i < n_accs; i++) c[i] = (REAL)coefs[i];                              \
    for (long r = 0; r < R; r++)                                                         \
        row_##SUFFIX(X, T, out, accs, c, n_accs, groups, n_groups, use_z, dd, mw, half, B, R, r); \
}                                                                                        \
                                                                                         \
/* q steps in one sweep (k >= 2): on entry P = T_{k-2}, C = T_{k-1}; step i (0 <= i < q)   \
   writes T_{k+i} over T_{k+i-2}, into P for even i and C for odd i.  Row r of T_{k+i}     \
   needs T_{k+i-1} on rows r - W .. r + W, so front i runs i W rows behind front 0 and     \
   each array is overwritten only where no front reads it again. */                       \
HK_CLONES static void sweep_##SUFFIX(REAL *P, REAL *C, REAL **accs, const double *coefs, int q,      \
                           int n_accs, const group_t *groups, int n_groups, int use_z,     \
                           const REAL *dd, const REAL *mw, long B, long R, long W,         \
                           const double *coefs0, long G)                                  \
{                                                                                        \
    REAL c[MAX_SWEEP][MAX_ACCS], c0[MAX_ACCS];                                            \
    for (int i = 0; i < q; i++)                                                          \
        for (int a = 0; a < n_accs; a++) c[i][a] = (REAL)coefs[i * n_accs + a];          \
    if (coefs0)                                                                          \
        for (int a = 0; a < n_accs; a++) c0[a] = (REAL)coefs0[a];                        \
    /* first (coefs0 given): front 0 is the half step T_1 = S T_0 from P into C, and      \
       sets acc = c0 T_0 before adding c[0] T_1; the roles of P and C then alternate      \
       from C, so that front i writes T_{1+i} */                                          \
    REAL *A0 = coefs0 ? C : P, *A1 = coefs0 ? P : C;                                     \
    for (long r = 0; r < R + (q - 1) * W; r += G)                                        \
        for (int i = 0; i < q; i++) {                                                    \
            const long r0 = r - i * W < 0 ? 0 : r - i * W;                               \
            const long r1 = r - i * W + G > R ? R : r - i * W + G;                       \
            REAL *out = (i % 2 == 0) ? A0 : A1;                                          \
            const REAL *X = (i % 2 == 0) ? A1 : A0;                                      \
            for (long rr = r0; rr < r1; rr++) {                                          \
            if (coefs0 && i == 0) {                                                      \
                const REAL *Xr = X + B + rr * B;                                         \
                for (int a = 0; a < n_accs; a++) {                                       \
                    REAL *ar = accs[a] + B + rr * B;                                     \
                    for (long j = 0; j < B; j++) ar[j] = c0[a] * Xr[j];                  \
                }                                                                        \
                row_##SUFFIX(X, NULL, out, accs, c[0], n_accs, groups, n_groups, use_z, dd, mw, 1, B, R, rr); \
            } else {                                                                     \
                row_##SUFFIX(X, out, out, accs, c[i], n_accs, groups, n_groups, use_z, dd, mw, 0, B, R, rr); \
            }                                                                            \
            }                                                                            \
        }                                                                                \
}

DEFINE_STEP(f64, double, hk_vf64)
DEFINE_STEP(f32, float, hk_vf32)

/* the buffers of one call */
typedef struct {
    Py_buffer b[8 + MAX_ACCS + 3 * MAX_GROUPS];
    int n;
} held_t;

static void release_all(held_t *h)
{
    for (int i = 0; i < h->n; i++) PyBuffer_Release(&h->b[i]);
    h->n = 0;
}

static void *hold(held_t *h, PyObject *obj, Py_ssize_t itemsize, Py_ssize_t n, int writable, const char *name)
{
    if (get_buffer(obj, &h->b[h->n], itemsize, n, writable, name) < 0) return NULL;
    return h->b[h->n++].buf;
}

/* the block-row adjacencies: a tuple of (dz, indptr, indices, data), data of item size isz */
static int parse_groups(held_t *h, PyObject *ogroups, group_t *groups, int *n_groups, Py_ssize_t isz, Py_ssize_t R)
{
    if (!PyTuple_Check(ogroups)) {
        PyErr_SetString(PyExc_TypeError, "groups must be a tuple");
        return -1;
    }
    if (PyTuple_GET_SIZE(ogroups) > MAX_GROUPS) {
        PyErr_SetString(PyExc_ValueError, "too many groups");
        return -1;
    }
    *n_groups = (int)PyTuple_GET_SIZE(ogroups);
    for (int g = 0; g < *n_groups; g++) {
        long dz;
        PyObject *oip, *oix, *oa;
        if (!PyArg_ParseTuple(PyTuple_GET_ITEM(ogroups, g), "lOOO", &dz, &oip, &oix, &oa)) return -1;
        if (dz < -1 || dz > 1) {
            PyErr_SetString(PyExc_ValueError, "dz must be -1, 0 or 1");
            return -1;
        }
        const int *ip = hold(h, oip, 4, R + 1, 0, "indptr");
        if (!ip) return -1;
        if (ip[0] != 0) {
            PyErr_SetString(PyExc_ValueError, "indptr must start at 0");
            return -1;
        }
        for (Py_ssize_t r = 0; r < R; r++)
            if (ip[r + 1] < ip[r]) {
                PyErr_SetString(PyExc_ValueError, "indptr must not decrease");
                return -1;
            }
        const Py_ssize_t nnz = ip[R];
        const int *ix = hold(h, oix, 4, nnz, 0, "indices");
        if (!ix) return -1;
        for (Py_ssize_t e = 0; e < nnz; e++)
            if (ix[e] < 0 || ix[e] >= R) {
                PyErr_SetString(PyExc_ValueError, "block index out of range");
                return -1;
            }
        const void *a = hold(h, oa, isz, nnz, 0, "data");
        if (!a) return -1;
        groups[g].dz = dz;
        groups[g].indptr = ip;
        groups[g].indices = ix;
        groups[g].data = a;
    }
    return 0;
}

/* accs (tuple of state vectors), coefficient tuples (one per acc) and groups */
static int parse_common(held_t *h, PyObject *oaccs, PyObject **ocoefs, int n_coef_sets, double coefs[][MAX_ACCS],
                        PyObject *ogroups, void **acc_ptrs, int *n_accs, group_t *groups, int *n_groups,
                        Py_ssize_t isz, Py_ssize_t S, Py_ssize_t R)
{
    if (!PyTuple_Check(oaccs)) {
        PyErr_SetString(PyExc_TypeError, "accs must be a tuple");
        return -1;
    }
    *n_accs = (int)PyTuple_GET_SIZE(oaccs);
    if (*n_accs > MAX_ACCS) {
        PyErr_SetString(PyExc_ValueError, "too many accumulators");
        return -1;
    }
    for (int t = 0; t < n_coef_sets; t++) {
        if (!PyTuple_Check(ocoefs[t]) || PyTuple_GET_SIZE(ocoefs[t]) != *n_accs) {
            PyErr_SetString(PyExc_ValueError, "coefs must be a tuple with one value per accumulator");
            return -1;
        }
        for (int i = 0; i < *n_accs; i++) {
            coefs[t][i] = PyFloat_AsDouble(PyTuple_GET_ITEM(ocoefs[t], i));
            if (PyErr_Occurred()) return -1;
        }
    }
    for (int i = 0; i < *n_accs; i++)
        if (!(acc_ptrs[i] = hold(h, PyTuple_GET_ITEM(oaccs, i), isz, S, 1, "acc"))) return -1;
    return parse_groups(h, ogroups, groups, n_groups, isz, R);
}

/* the largest distance in block rows between a row and a row it reads (at least 1: the
   pure last-axis neighbours of a row's end voxels are in the next and previous rows) */
static long max_lag(const group_t *groups, int n_groups, long R)
{
    long W = 1;
    for (int g = 0; g < n_groups; g++)
        for (long r = 0; r < R; r++)
            for (int e = groups[g].indptr[r]; e < groups[g].indptr[r + 1]; e++) {
                const long d = labs((long)groups[g].indices[e] - r) + (groups[g].dz != 0);
                if (d > W) W = d;
            }
    return W;
}

static PyObject *py_step(PyObject *self, PyObject *args)
{
    PyObject *oX, *oT, *oout, *oaccs, *ocoefs, *ogroups, *odd, *omw;
    int use_z, half, is32;
    Py_ssize_t B, R;
    if (!PyArg_ParseTuple(args, "OOOOOOpOOpnnp", &oX, &oT, &oout, &oaccs, &ocoefs, &ogroups, &use_z,
                          &odd, &omw, &half, &B, &R, &is32))
        return NULL;
    if (B <= 0 || B > 512 || R < 0) {
        PyErr_SetString(PyExc_ValueError, "block must be in 1..512");
        return NULL;
    }
    const Py_ssize_t isz = is32 ? 4 : 8, S = (R + 2) * B, E = R * B;
    held_t h = {.n = 0};
    group_t groups[MAX_GROUPS];
    void *acc_ptrs[MAX_ACCS];
    double coefs[1][MAX_ACCS];
    int n_accs, n_groups;
    const void *X, *T = NULL, *dd, *mw;
    void *out;
    if (!(X = hold(&h, oX, isz, S, 0, "X")) || !(out = hold(&h, oout, isz, S, 1, "out"))) goto fail;
    if (out == X) {
        PyErr_SetString(PyExc_ValueError, "out must not be X");
        goto fail;
    }
    if (oT != Py_None) {
        if (!(T = hold(&h, oT, isz, S, 0, "T"))) goto fail;
    } else if (!half) {
        PyErr_SetString(PyExc_ValueError, "T is needed after the first step");
        goto fail;
    }
    if (!(dd = hold(&h, odd, isz, E, 0, "dd")) || !(mw = hold(&h, omw, isz, E, 0, "mw"))) goto fail;
    if (parse_common(&h, oaccs, &ocoefs, 1, coefs, ogroups, acc_ptrs, &n_accs, groups, &n_groups, isz, S, R) < 0)
        goto fail;
    Py_BEGIN_ALLOW_THREADS
    if (is32)
        step_f32(X, T, out, (float **)acc_ptrs, coefs[0], n_accs, groups, n_groups, use_z, dd, mw, half, B, R);
    else
        step_f64(X, T, out, (double **)acc_ptrs, coefs[0], n_accs, groups, n_groups, use_z, dd, mw, half, B, R);
    Py_END_ALLOW_THREADS
    release_all(&h);
    Py_RETURN_NONE;
fail:
    release_all(&h);
    return NULL;
}

static PyObject *py_sweep(PyObject *self, PyObject *args)
{
    PyObject *oP, *oC, *oaccs, *ocoefs, *ogroups, *odd, *omw, *ocoefs0 = Py_None;
    int use_z, is32;
    Py_ssize_t B, R, W, G = SWEEP_ROWS;
    if (!PyArg_ParseTuple(args, "OOOOOpOOnnnp|On", &oP, &oC, &oaccs, &ocoefs, &ogroups, &use_z,
                          &odd, &omw, &B, &R, &W, &is32, &ocoefs0, &G))
        return NULL;
    if (B <= 0 || B > 512 || R < 0 || W < 1 || G < 1) {
        PyErr_SetString(PyExc_ValueError, "block must be in 1..512, the lag and the rows per visit at least 1");
        return NULL;
    }
    if (!PyTuple_Check(ocoefs) || PyTuple_GET_SIZE(ocoefs) < 1 || PyTuple_GET_SIZE(ocoefs) > MAX_SWEEP) {
        PyErr_SetString(PyExc_ValueError, "coefs must be a tuple of 1 to 8 coefficient tuples (one per step)");
        return NULL;
    }
    const int q = (int)PyTuple_GET_SIZE(ocoefs);
    const Py_ssize_t isz = is32 ? 4 : 8, S = (R + 2) * B, E = R * B;
    held_t h = {.n = 0};
    group_t groups[MAX_GROUPS];
    void *acc_ptrs[MAX_ACCS];
    double coefs[MAX_SWEEP + 1][MAX_ACCS];
    double flat[MAX_SWEEP * MAX_ACCS];
    PyObject *sets[MAX_SWEEP + 1];
    const int first = ocoefs0 != Py_None;
    int n_accs, n_groups;
    void *P, *C;
    const void *dd, *mw;
    for (int i = 0; i < q; i++) sets[i] = PyTuple_GET_ITEM(ocoefs, i);
    if (first) sets[q] = ocoefs0; /* the coefficients of T_0 (acc = c0 T_0 + ...) */
    if (!(P = hold(&h, oP, isz, S, 1, "P")) || !(C = hold(&h, oC, isz, S, 1, "C"))) goto fail;
    if (P == C) {
        PyErr_SetString(PyExc_ValueError, "P and C must differ");
        goto fail;
    }
    if (!(dd = hold(&h, odd, isz, E, 0, "dd")) || !(mw = hold(&h, omw, isz, E, 0, "mw"))) goto fail;
    if (parse_common(&h, oaccs, sets, q + first, coefs, ogroups, acc_ptrs, &n_accs, groups, &n_groups, isz, S,
                     R) < 0)
        goto fail;
    if (max_lag(groups, n_groups, R) > W) { /* the lag must cover every neighbour row */
        PyErr_SetString(PyExc_ValueError, "the lag is smaller than a neighbour distance");
        goto fail;
    }
    for (int i = 0; i < q; i++)
        for (int a = 0; a < n_accs; a++) flat[i * n_accs + a] = coefs[i][a];
    Py_BEGIN_ALLOW_THREADS
    if (is32)
        sweep_f32(P, C, (float **)acc_ptrs, flat, q, n_accs, groups, n_groups, use_z, dd, mw, B, R, W,
                  first ? coefs[q] : NULL, G);
    else
        sweep_f64(P, C, (double **)acc_ptrs, flat, q, n_accs, groups, n_groups, use_z, dd, mw, B, R, W,
                  first ? coefs[q] : NULL, G);
    Py_END_ALLOW_THREADS
    release_all(&h);
    Py_RETURN_NONE;
fail:
    release_all(&h);
    return NULL;
}

/* degree(inside, groups, wz, B, R, out): out[j] = weighted count of voxel j's in-mask
   neighbours (float64, 0 outside the mask), from the mask's indicator in the layout
   (uint8, R B slots) and the block-row adjacencies with their true weights. */
static PyObject *py_degree(PyObject *self, PyObject *args)
{
    PyObject *oin, *ogroups, *oout;
    double wz;
    Py_ssize_t B, R;
    if (!PyArg_ParseTuple(args, "OOdnnO", &oin, &ogroups, &wz, &B, &R, &oout)) return NULL;
    if (B <= 0 || B > 512 || R < 0) {
        PyErr_SetString(PyExc_ValueError, "block must be in 1..512");
        return NULL;
    }
    const Py_ssize_t E = R * B;
    held_t h = {.n = 0};
    group_t groups[MAX_GROUPS];
    int n_groups;
    const unsigned char *in = hold(&h, oin, 1, E, 0, "inside");
    double *out = in ? hold(&h, oout, 8, E, 1, "out") : NULL;
    if (!out || parse_groups(&h, ogroups, groups, &n_groups, 8, R) < 0) {
        release_all(&h);
        return NULL;
    }
    double lo = 1.0 / 0.0, hi = -1.0 / 0.0; /* over the mask's slots (inf, -inf: none) */
    Py_BEGIN_ALLOW_THREADS
    for (long r = 0; r < R; r++) {
        double z[512];
        const long j0 = r * B;
        for (long i = 0; i < B; i++) {
            const long j = j0 + i;
            z[i] = wz * ((j > 0 ? in[j - 1] : 0) + (j + 1 < E ? in[j + 1] : 0));
        }
        for (int g = 0; g < n_groups; g++) { /* as row_f64, on the indicator */
            const long dz = groups[g].dz;
            const int *ip = groups[g].indptr, *ix = groups[g].indices;
            const double *a = (const double *)groups[g].data;
            const long lo = dz > 0 ? 0 : (dz < 0 ? 1 : 0), hi = dz > 0 ? B - 1 : B;
            for (int e = ip[r]; e < ip[r + 1]; e++) {
                const double w = a[e];
                const unsigned char *c = in + (long)ix[e] * B + dz;
                for (long i = lo; i < hi; i++) z[i] += w * c[i];
            }
            if (dz != 0) {
                const long rr = dz > 0 ? r + 1 : r - 1;
                if (rr >= 0 && rr < R) {
                    const long i = dz > 0 ? B - 1 : 0, q = dz > 0 ? 0 : B - 1;
                    double t = 0;
                    for (int e = ip[rr]; e < ip[rr + 1]; e++) t += a[e] * in[(long)ix[e] * B + q];
                    z[i] += t;
                }
            }
        }
        for (long i = 0; i < B; i++) {
            out[j0 + i] = in[j0 + i] ? z[i] : 0.0;
            if (in[j0 + i]) {
                if (z[i] < lo) lo = z[i];
                if (z[i] > hi) hi = z[i];
            }
        }
    }
    Py_END_ALLOW_THREADS
    release_all(&h);
    return Py_BuildValue("dd", lo, hi);
}

/* lag(groups, R): the largest distance in block rows between a row and a row it reads */
static PyObject *py_lag(PyObject *self, PyObject *args)
{
    PyObject *ogroups;
    Py_ssize_t R;
    int is32;
    if (!PyArg_ParseTuple(args, "Onp", &ogroups, &R, &is32)) return NULL;
    held_t h = {.n = 0};
    group_t groups[MAX_GROUPS];
    int n_groups;
    if (parse_groups(&h, ogroups, groups, &n_groups, is32 ? 4 : 8, R) < 0) {
        release_all(&h);
        return NULL;
    }
    const long W = max_lag(groups, n_groups, R);
    release_all(&h);
    return PyLong_FromLong(W);
}

static PyMethodDef methods[] = {
    {"step", py_step, METH_VARARGS,
     "step(X, T, out, accs, coefs, groups, use_z, dd, mw, half, B, R, is32): one fused Chebyshev step."},
    {"degree", py_degree, METH_VARARGS,
     "degree(inside_u8, groups, wz, B, R, out) -> (min, max) over the mask: the weighted in-mask neighbour count of every slot."},
    {"lag", py_lag, METH_VARARGS, "lag(groups, R, is32): the largest block-row distance a row reads."},
    {"sweep", py_sweep, METH_VARARGS,
     "sweep(P, C, accs, (coefs_k, ...), groups, use_z, dd, mw, B, R, W, is32[, coefs_0]): q <= 8 steps in one "
     "sweep; with coefs_0 the sweep starts at T_1 = S P (into C) and sets acc = coefs_0 T_0 first."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "cstencil", "Fused voxel-stencil Chebyshev step.", -1, methods};

PyMODINIT_FUNC PyInit_cstencil(void) { return PyModule_Create(&module); }
