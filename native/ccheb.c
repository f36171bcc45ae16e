/*
 * Chebyshev steps of the heat operator with a CSR matrix (hksmooth.solvers.operators.CsrHeatOperator):
 * the fused step T_k = S T_{k-1} - T_{k-2} (k = 1: T_1 = S T_0 / 2), acc_j += c_j T_k, in one pass
 * over the memory, and sweeps of q such steps over a banded matrix, in place.
 *
 * S is the stored n x n matrix 2 S~ (int32 indices; float64 or float32 values, the vectors' type).
 *
 * A sweep runs q "fronts" down the rows, front f computing T_{k+f} in rows that trail front f-1 by
 * `lag` rows, `rows` rows per visit.  With lag > the matrix's half-bandwidth (max |i - j| over the
 * stored entries), every row a front reads has been written by the front before it and not yet
 * overwritten by the one after it, so the sweep does exactly the arithmetic of q single steps, in
 * the same order, row by row; the matrix rows a front reads are in cache from the front before it.
 * The caller orders the unknowns to make the bandwidth small (reverse Cuthill-McKee).
 *
 * Plain C and the CPython buffer API only; the GIL is released during the arithmetic.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include "buffers.h"
#include <stdint.h>
#include <string.h>

/* at most this many sums (bandwidths) and steps per sweep */
#define MAX_ACCS 16
#define MAX_FRONTS 16

/* the product of row i of S with x: two partial sums, half the dependency chain of adds */
#define DOT(T, i, x, s_out)                                                                                  \
    do {                                                                                                     \
        T s_ = 0, s1_ = 0;                                                                                   \
        const int32_t e_ = indptr[(i) + 1];                                                                  \
        int32_t k_ = indptr[i];                                                                              \
        for (; k_ + 1 < e_; k_ += 2) {                                                                       \
            s_ += data[k_] * (x)[indices[k_]];                                                               \
            s1_ += data[k_ + 1] * (x)[indices[k_ + 1]];                                                      \
        }                                                                                                    \
        if (k_ < e_) s_ += data[k_] * (x)[indices[k_]];                                                      \
        (s_out) = s_ + s1_;                                                                                  \
    } while (0)

/* one step on rows r0 .. r1-1: dst = S src - old (old NULL: dst = S src / 2); with `first`,
   acc_j = first_j * t0 + c_j dst, else acc_j += c_j dst.  dst may be old (read before written).
   The common case (one sum, a step past the first) has a loop of its own, with no branch inside. */
#define ROWS(NAME, T)                                                                                        \
    static void NAME(const int32_t *restrict indptr, const int32_t *restrict indices, const T *restrict data, \
                     const T *restrict src, const T *old, T *dst, Py_ssize_t r0, Py_ssize_t r1, T **accs,    \
                     const T *coefs, int nacc, const T *t0, const T *first)                                  \
    {                                                                                                        \
        if (!first && nacc == 1 && old) {                                                                    \
            T *acc = accs[0];                                                                                \
            const T c = coefs[0];                                                                            \
            for (Py_ssize_t i = r0; i < r1; i++) {                                                           \
                T s;                                                                                         \
                DOT(T, i, src, s);                                                                           \
                const T v = s - old[i];                                                                      \
                dst[i] = v;                                                                                  \
                acc[i] += c * v;                                                                             \
            }                                                                                                \
            return;                                                                                          \
        }                                                                                                    \
        for (Py_ssize_t i = r0; i < r1; i++) {                                                               \
            T s;                                                                                             \
            DOT(T, i, src, s);                                                                               \
            const T v = old ? s - old[i] : (T)0.5 * s;                                                       \
            dst[i] = v;                                                                                      \
            if (first) {                                                                                     \
                for (int j = 0; j < nacc; j++) accs[j][i] = first[j] * t0[i] + coefs[j] * v;                 \
            } else {                                                                                         \
                for (int j = 0; j < nacc; j++) accs[j][i] += coefs[j] * v;                                   \
            }                                                                                                \
        }                                                                                                    \
    }
ROWS(rows_d, double)
ROWS(rows_f, float)

/* the arguments both entry points share, as buffers */
typedef struct {
    Py_buffer indptr, indices, data;
    int have_indptr, have_indices, have_data;
    Py_buffer vec[2 + MAX_ACCS + 1];
    int n_vec;
} Views;

static void release(Views *v)
{
    for (int i = 0; i < v->n_vec; i++) PyBuffer_Release(&v->vec[i]);
    if (v->have_data) PyBuffer_Release(&v->data);
    if (v->have_indices) PyBuffer_Release(&v->indices);
    if (v->have_indptr) PyBuffer_Release(&v->indptr);
}

/* the matrix: indptr of n + 1 rows, every index in [0, n), `itemsize` values */
static int get_matrix(Views *v, PyObject *o_indptr, PyObject *o_indices, PyObject *o_data, Py_ssize_t n,
                      Py_ssize_t itemsize)
{
    if (get_buffer(o_indptr, &v->indptr, 4, n + 1, 0, "indptr") < 0) return -1;
    v->have_indptr = 1;
    if (get_buffer(o_indices, &v->indices, 4, 0, 0, "indices") < 0) return -1;
    v->have_indices = 1;
    const int32_t *indptr = (const int32_t *)v->indptr.buf, *indices = (const int32_t *)v->indices.buf;
    if (indptr[0] != 0 || indptr[n] > v->indices.len / 4) goto bad;
    for (Py_ssize_t i = 0; i < n; i++)
        if (indptr[i + 1] < indptr[i]) goto bad;
    for (Py_ssize_t k = 0; k < indptr[n]; k++)
        if (indices[k] < 0 || indices[k] >= n) goto bad;
    if (get_buffer(o_data, &v->data, itemsize, indptr[n], 0, "data") < 0) return -1;
    v->have_data = 1;
    return 0;
bad:
    PyErr_SetString(PyExc_ValueError, "not a valid n x n CSR pattern");
    return -1;
}

static void *get_vector(Views *v, PyObject *obj, Py_ssize_t itemsize, Py_ssize_t n, int writable, const char *name)
{
    Py_buffer *b = &v->vec[v->n_vec];
    if (get_buffer(obj, b, itemsize, n, writable, name) < 0) return NULL;
    v->n_vec++;
    return b->buf;
}

/* the sums as buffers, and their coefficients as one row per step (q rows of nacc) */
static int get_accs(Views *v, PyObject *o_accs, Py_ssize_t itemsize, Py_ssize_t n, void **accs)
{
    if (!PyTuple_Check(o_accs) || PyTuple_GET_SIZE(o_accs) < 1 || PyTuple_GET_SIZE(o_accs) > MAX_ACCS) {
        PyErr_Format(PyExc_ValueError, "accs must be a tuple of 1 to %d arrays", MAX_ACCS);
        return -1;
    }
    const int nacc = (int)PyTuple_GET_SIZE(o_accs);
    for (int j = 0; j < nacc; j++)
        if (!(accs[j] = get_vector(v, PyTuple_GET_ITEM(o_accs, j), itemsize, n, 1, "acc"))) return -1;
    return nacc;
}

static int get_coefs(PyObject *row, int nacc, double *out)
{
    if (!PyTuple_Check(row) || PyTuple_GET_SIZE(row) != nacc) {
        PyErr_SetString(PyExc_ValueError, "each row of coefficients must be a tuple with one float per sum");
        return -1;
    }
    for (int j = 0; j < nacc; j++) {
        out[j] = PyFloat_AsDouble(PyTuple_GET_ITEM(row, j));
        if (out[j] == -1.0 && PyErr_Occurred()) return -1;
    }
    return 0;
}

/* the work of one sweep (or step), read by the arithmetic without the GIL */
typedef struct {
    const int32_t *indptr, *indices;
    const void *data;
    void *P, *C;  /* the two recurrence vectors */
    void *accs[MAX_ACCS];
    int nacc, q, start, have_first, f32;
    double coefs[MAX_FRONTS][MAX_ACCS], first[MAX_ACCS];
    Py_ssize_t n, lag, rows;
} Sweep;

/* front f of a sweep on rows r0 .. r1-1 */
static void run_front(const Sweep *w, int f, Py_ssize_t r0, Py_ssize_t r1)
{
    /* k >= 2: front f reads the vector it does not write; even fronts write P, odd ones C.
       start (T_0 in P): front 0 is T_1 = S P / 2 into C, then even fronts write C, odd ones P */
    const int to_p = w->start ? (f % 2 == 1) : (f % 2 == 0);
    void *dst = to_p ? w->P : w->C;
    const void *src = to_p ? w->C : w->P;
    const int half = w->start && f == 0;
    const int first = half && w->have_first;
    if (w->f32) {
        float c[MAX_ACCS], fi[MAX_ACCS];
        for (int j = 0; j < w->nacc; j++) {
            c[j] = (float)w->coefs[f][j];
            fi[j] = (float)w->first[j];
        }
        rows_f(w->indptr, w->indices, (const float *)w->data, (const float *)src, half ? NULL : (const float *)dst,
               (float *)dst, r0, r1, (float **)w->accs, c, w->nacc, (const float *)w->P, first ? fi : NULL);
    } else {
        rows_d(w->indptr, w->indices, (const double *)w->data, (const double *)src,
               half ? NULL : (const double *)dst, (double *)dst, r0, r1, (double **)w->accs, w->coefs[f], w->nacc,
               (const double *)w->P, first ? w->first : NULL);
    }
}

static void run_sweep(const Sweep *w)
{
    const Py_ssize_t n = w->n, lag = w->lag, rows = w->rows;
    const Py_ssize_t end = n + (Py_ssize_t)(w->q - 1) * lag;
    for (Py_ssize_t p = 0; p < end; p += rows) {
        for (int f = 0; f < w->q; f++) {
            Py_ssize_t r0 = p - (Py_ssize_t)f * lag, r1 = r0 + rows;
            if (r1 <= 0) break; /* the later fronts have not started */
            if (r0 < 0) r0 = 0;
            if (r1 > n) r1 = n;
            if (r0 < r1) run_front(w, f, r0, r1);
        }
    }
}

PyDoc_STRVAR(sweep_doc,
             "sweep(indptr, indices, data, P, C, accs, coefs, start, first, lag, rows, float32)\n--\n\n"
             "q = len(coefs) Chebyshev steps of the n x n CSR matrix S = 2 S~ (n = len(indptr) - 1) in one\n"
             "sweep, in place.  P and C hold T_{k-2} and T_{k-1}; T_{k+i} replaces T_{k+i-2} (in P for\n"
             "even i, C for odd i) and accs[j] += coefs[i][j] T_{k+i}.  start: P holds T_0 and the sweep\n"
             "starts the recurrence (T_1 = S T_0 / 2): T_{1+i} goes into C for even i and P for odd i;\n"
             "first (with start: a tuple of one float per sum, or None) sets the sums to\n"
             "first[j] T_0 + sum_i coefs[i][j] T_{1+i} instead of adding to them.  lag: rows between\n"
             "fronts, more than the half-bandwidth of S (not checked here: the caller measures it);\n"
             "rows: rows per visit of a front.  float32: the values and vectors are float32, else\n"
             "float64.  q = 1 is one step.");

static PyObject *sweep(PyObject *self, PyObject *args)
{
    PyObject *o_indptr, *o_indices, *o_data, *o_P, *o_C, *o_accs, *o_coefs, *o_first;
    Py_ssize_t lag, rows;
    int f32, start;
    if (!PyArg_ParseTuple(args, "OOOOOOOpOnnp", &o_indptr, &o_indices, &o_data, &o_P, &o_C, &o_accs, &o_coefs,
                          &start, &o_first, &lag, &rows, &f32))
        return NULL;
    Views v;
    memset(&v, 0, sizeof v);
    Sweep w;
    memset(&w, 0, sizeof w);
    const Py_ssize_t itemsize = f32 ? 4 : 8;
    {
        Py_buffer probe;
        if (PyObject_GetBuffer(o_indptr, &probe, PyBUF_C_CONTIGUOUS) < 0) return NULL;
        w.n = probe.len / 4 - 1;
        PyBuffer_Release(&probe);
    }
    if (w.n < 1 || lag < 1 || rows < 1) {
        PyErr_SetString(PyExc_ValueError, "sweep: n, lag and rows must be positive");
        return NULL;
    }
    w.lag = lag;
    w.rows = rows;
    w.f32 = f32;
    if (get_matrix(&v, o_indptr, o_indices, o_data, w.n, itemsize) < 0) goto fail;
    w.indptr = (const int32_t *)v.indptr.buf;
    w.indices = (const int32_t *)v.indices.buf;
    w.data = v.data.buf;
    if (!(w.P = get_vector(&v, o_P, itemsize, w.n, 1, "P"))) goto fail;
    if (!(w.C = get_vector(&v, o_C, itemsize, w.n, 1, "C"))) goto fail;
    if ((w.nacc = get_accs(&v, o_accs, itemsize, w.n, w.accs)) < 0) goto fail;
    if (!PyTuple_Check(o_coefs) || PyTuple_GET_SIZE(o_coefs) < 1 || PyTuple_GET_SIZE(o_coefs) > MAX_FRONTS) {
        PyErr_Format(PyExc_ValueError, "sweep: coefs must be a tuple of 1 to %d rows", MAX_FRONTS);
        goto fail;
    }
    w.q = (int)PyTuple_GET_SIZE(o_coefs);
    for (int f = 0; f < w.q; f++)
        if (get_coefs(PyTuple_GET_ITEM(o_coefs, f), w.nacc, w.coefs[f]) < 0) goto fail;
    w.start = start;
    w.have_first = start && o_first != Py_None;
    if (w.have_first && get_coefs(o_first, w.nacc, w.first) < 0) goto fail;
    {   /* P, C and the sums are distinct arrays */
        for (int a = 0; a < v.n_vec; a++)
            for (int b = a + 1; b < v.n_vec; b++) {
                const char *a0 = v.vec[a].buf, *b0 = v.vec[b].buf;
                if (a0 < b0 + v.vec[b].len && b0 < a0 + v.vec[a].len) {
                    PyErr_SetString(PyExc_ValueError, "sweep: P, C and the sums must not overlap");
                    goto fail;
                }
            }
    }
    Py_BEGIN_ALLOW_THREADS
    run_sweep(&w);
    Py_END_ALLOW_THREADS
    release(&v);
    Py_RETURN_NONE;
fail:
    release(&v);
    return NULL;
}

PyDoc_STRVAR(bandwidth_doc,
             "bandwidth(indptr, indices)\n--\n\n"
             "max |i - j| over the stored entries of an n x n CSR pattern (int32; n = len(indptr) - 1).");

static PyObject *bandwidth(PyObject *self, PyObject *args)
{
    PyObject *o_indptr, *o_indices;
    if (!PyArg_ParseTuple(args, "OO", &o_indptr, &o_indices)) return NULL;
    Py_buffer bp, bi;
    if (PyObject_GetBuffer(o_indptr, &bp, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    const Py_ssize_t n = bp.len / 4 - 1;
    if (bp.itemsize != 4 || n < 0) {
        PyBuffer_Release(&bp);
        PyErr_SetString(PyExc_ValueError, "bandwidth: indptr must be int32");
        return NULL;
    }
    if (get_buffer(o_indices, &bi, 4, 0, 0, "indices") < 0) {
        PyBuffer_Release(&bp);
        return NULL;
    }
    const int32_t *indptr = bp.buf, *indices = bi.buf;
    if (n > 0 && (indptr[0] != 0 || indptr[n] > bi.len / 4)) {
        PyBuffer_Release(&bi);
        PyBuffer_Release(&bp);
        PyErr_SetString(PyExc_ValueError, "bandwidth: not a valid CSR pattern");
        return NULL;
    }
    Py_ssize_t band = 0;
    for (Py_ssize_t i = 0; i < n; i++)
        for (int32_t k = indptr[i]; k < indptr[i + 1]; k++) {
            const Py_ssize_t d = i > indices[k] ? i - indices[k] : indices[k] - i;
            band = d > band ? d : band;
        }
    PyBuffer_Release(&bi);
    PyBuffer_Release(&bp);
    return PyLong_FromSsize_t(band);
}

static PyMethodDef methods[] = {
    {"sweep", sweep, METH_VARARGS, sweep_doc},
    {"bandwidth", bandwidth, METH_VARARGS, bandwidth_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "ccheb",
    "Fused Chebyshev steps and sweeps of the heat operator with a CSR matrix (hksmooth's exact method).", -1,
    methods,
};

PyMODINIT_FUNC PyInit_ccheb(void) { return PyModule_Create(&module); }
