/*
 * Exact incremental TFCE (hksmooth.analysis.tfce.TFCE.positive, compiled).
 *
 * Input per map: the integer level L[p] = number of thresholds h_k = k dh
 * with s(p) >= h_k (computed in Python with the library's convention), the
 * neighbour graph in CSR form (both directions) and the point extents w[p].
 * TFCE(p) = sum_{k = 1 .. L[p]} e(cluster(p, k))^E (k dh)^H dh.
 *
 * The points enter a union-find (union by extent, path halving) level by
 * level from the highest level down (a counting sort of the integer levels): at level k every point with L[p] = k is added
 * and joined to its neighbours already present, so that the union-find roots
 * are the clusters of {L >= k}.  Instead of per-root accumulators with
 * "potentials" (differences of running sums, which cancel for a point that
 * joins a big cluster late), the sums are kept on the nodes of the component
 * tree: every union-find root holds the tree node of its current cluster; a
 * root whose cluster changes at level k (a point added, a merge) gets a new
 * node at level k, the parent of its previous node(s).  Each level adds
 * e^E (k dh)^H dh to the node of every current root (one power of the extent
 * per node: the extent is fixed while the node lives).  A point's score is
 * the sum of the node values from its node (its cluster at level L[p]) to the
 * tree's root: a sum of non-negative terms, accumulated from the root down in
 * one pass over the nodes.  Each term e^E * (k dh)^H * dh is computed exactly
 * as the scipy implementation computes it, so the two differ only by the
 * order of the additions.
 *
 * Cost per map: O(n + K) for the sort, O(m alpha(n)) for the union-find over
 * the m edges, O(K * clusters) for the levels; at most 2 n tree nodes.  Plain C and the CPython buffer API only.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include "buffers.h"
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* the points of a level are known in advance: fetch their memory ahead (their positions are random) */
#if defined(__GNUC__) || defined(__clang__)
#define PREFETCH(addr) __builtin_prefetch(addr)
#else
#define PREFETCH(addr) ((void)0)
#endif
#define AHEAD 16

/* what a union-find root holds (read together on a union) */
typedef struct {
    int32_t node;   /* tree node of a root's cluster, -1: none yet */
    int32_t stamp;  /* level at which a root's node was made */
    double size;    /* extent of a root's cluster */
} point_t;

typedef struct {
    int32_t *parent;   /* union-find parent (n); the hot array of the finds, kept small */
    int32_t *lev;      /* the map's levels as int32 (n): a point is present at level k when lev >= k */
    point_t *pt;       /* (n) */
    int32_t *roots;    /* current roots (n) */
    int32_t *order;    /* points by level, descending (n) */
    int64_t *start;    /* first position of each level in order (K + 2) */
    int32_t *tparent;  /* tree node parent (2 n), -1: a root of the tree */
    double *tval;      /* tree node value, then cumulative score (2 n) */
    double *tpow;      /* e^E of the tree node (2 n) */
    int32_t *pnode;    /* tree node of each point (n) */
    int32_t *path;     /* a path up the tree (2 n) */
    char *done;        /* tree node's cumulative sum is final (2 n) */
} work_t;

static inline int32_t find(int32_t *parent, int32_t x)
{
    while (parent[x] != x) {
        const int32_t g = parent[parent[x]];
        parent[x] = g;
        x = g;
    }
    return x;
}

/* a new tree node for root r at level k (once per level), parent of r's previous node */
static inline void touch(work_t *w, int32_t r, int32_t k, int32_t *n_nodes)
{
    point_t *P = &w->pt[r];
    if (P->stamp == k) return;
    const int32_t t = (*n_nodes)++;
    w->tparent[t] = -1;
    w->tval[t] = 0.0;
    if (P->node >= 0) w->tparent[P->node] = t;
    P->node = t;
    P->stamp = k;
}

/* one map: levels L (n, each in 0 .. kmax), out (n) */
static void tfce_map(work_t *w, const int64_t *L, const int64_t *indptr, const int32_t *indices, const double *wt,
                     int32_t n, double E, double H, double dh, double *out)
{
    int32_t K = 0;
    for (int32_t p = 0; p < n; p++)
        if (L[p] > K) K = (int32_t)L[p];
    if (K == 0) {
        memset(out, 0, (size_t)n * sizeof(double));
        return;
    }
    /* counting sort of the points with L >= 1 by level, descending, in index order within a level:
       level k occupies order[start[k] .. start[k - 1]) */
    int64_t *start = w->start;
    for (int32_t k = 0; k <= K + 1; k++) start[k] = 0;
    for (int32_t p = 0; p < n; p++)
        if (L[p] > 0) start[L[p]]++;
    int64_t pos = 0;
    for (int32_t k = K; k >= 1; k--) {
        const int64_t c = start[k];
        start[k] = pos;
        pos += c;
    }
    start[0] = pos;
    for (int32_t p = 0; p < n; p++)
        if (L[p] > 0) w->order[start[L[p]]++] = p;
    /* start[k] is now the end of level k = the old start[k - 1]: shift back */
    for (int32_t k = 1; k <= K; k++) start[k] = k < K ? start[k + 1] : 0;
    point_t *pt = w->pt;
    int32_t *parent = w->parent, *lev = w->lev;
    for (int32_t p = 0; p < n; p++) lev[p] = (int32_t)L[p];

    int32_t n_roots = 0, n_nodes = 0;
    for (int32_t k = K; k >= 1; k--) {
        const int64_t a = start[k], b = start[k - 1];
        /* add the points of level k, join them to present neighbours */
        for (int64_t i = a; i < b; i++) {
            if (i + AHEAD < b) {
                const int32_t f = w->order[i + AHEAD];
                PREFETCH(&parent[f]);
                PREFETCH(&pt[f]);
                PREFETCH(&wt[f]);
                PREFETCH(&indptr[f]);
            }
            const int32_t p = w->order[i];
            parent[p] = p;
            pt[p].node = -1;
            pt[p].stamp = 0;
            pt[p].size = wt[p];
            w->roots[n_roots++] = p;
        }
        for (int64_t i = a; i < b; i++) {
            if (i + AHEAD < b) PREFETCH(&indices[indptr[w->order[i + AHEAD]]]);
            if (i + AHEAD / 2 < b) { /* its row is there by now: fetch its neighbours */
                const int32_t f = w->order[i + AHEAD / 2];
                for (int64_t e = indptr[f]; e < indptr[f + 1]; e++) {
                    PREFETCH(&lev[indices[e]]);
                    PREFETCH(&parent[indices[e]]);
                }
            }
            const int32_t p = w->order[i];
            int32_t rp = find(parent, p);
            for (int64_t e = indptr[p]; e < indptr[p + 1]; e++) {
                const int32_t q = indices[e];
                /* present, and not a point of this level still to come (that one takes the edge) */
                const int32_t lq = lev[q];
                if (lq < k || (lq == k && q > p)) continue;
                int32_t rq = find(parent, q);
                if (rp == rq) continue;
                int32_t big = rp, small = rq;
                if (pt[rp].size < pt[rq].size || (pt[rp].size == pt[rq].size && rp > rq)) {
                    big = rq;
                    small = rp;
                }
                /* small goes under big: both clusters end here; big's cluster gets a node at level k */
                touch(w, big, k, &n_nodes);
                if (pt[small].node >= 0) w->tparent[pt[small].node] = pt[big].node;
                parent[small] = big;
                pt[big].size += pt[small].size;
                rp = big;
            }
        }
        for (int64_t i = a; i < b; i++) touch(w, find(parent, w->order[i]), k, &n_nodes);
        /* drop the absorbed roots; e^E of every node made at this level; every cluster of {L >= k}
           adds e^E h_k^H dh, the term of the scipy implementation */
        const double hH = pow((double)k * dh, H);
        int32_t m = 0;
        for (int32_t i = 0; i < n_roots; i++) {
            const int32_t r = w->roots[i];
            if (parent[r] != r) continue;
            w->roots[m++] = r;
            const int32_t t = pt[r].node;
            if (pt[r].stamp == k) w->tpow[t] = pow(pt[r].size, E);
            w->tval[t] += w->tpow[t] * hH * dh;
        }
        n_roots = m;
        for (int64_t i = a; i < b; i++) w->pnode[w->order[i]] = pt[find(parent, w->order[i])].node;
    }
    /* cumulative sums from the tree's roots down (a node made at level k may be the parent of one made
       later at the same level: walk up to a finished node, then add down the path) */
    char *done = w->done;
    memset(done, 0, (size_t)n_nodes);
    for (int32_t t = 0; t < n_nodes; t++) {
        int32_t depth = 0, x = t;
        while (x >= 0 && !done[x]) {
            w->path[depth++] = x;
            x = w->tparent[x];
        }
        double base = x >= 0 ? w->tval[x] : 0.0;
        while (depth > 0) {
            const int32_t y = w->path[--depth];
            w->tval[y] += base;
            done[y] = 1;
            base = w->tval[y];
        }
    }
    for (int32_t p = 0; p < n; p++) out[p] = L[p] > 0 ? w->tval[w->pnode[p]] : 0.0;
}

static PyObject *py_positive(PyObject *self, PyObject *args)
{
    PyObject *oL, *oip, *oix, *ow, *odh, *oout;
    Py_ssize_t b, n;
    double E, H;
    if (!PyArg_ParseTuple(args, "OOOOddOOnn", &oL, &oip, &oix, &ow, &E, &H, &odh, &oout, &b, &n)) return NULL;
    if (b < 0 || n < 1 || n >= (1 << 30)) {
        PyErr_SetString(PyExc_ValueError, "need b >= 0 maps of 1 <= n < 2^30 points");
        return NULL;
    }
    Py_buffer vb[6];
    int held = 0;
    PyObject *result = NULL;
    work_t w;
    memset(&w, 0, sizeof(w));
    if (get_buffer(oL, &vb[held], 8, b * n, 0, "levels") < 0) goto done;
    const int64_t *L = vb[held++].buf;
    if (get_buffer(oip, &vb[held], 8, n + 1, 0, "indptr") < 0) goto done;
    const int64_t *ip = vb[held++].buf;
    if (ip[0] != 0) {
        PyErr_SetString(PyExc_ValueError, "indptr must start at 0");
        goto done;
    }
    for (Py_ssize_t p = 0; p < n; p++)
        if (ip[p + 1] < ip[p]) {
            PyErr_SetString(PyExc_ValueError, "indptr must not decrease");
            goto done;
        }
    if (get_buffer(oix, &vb[held], 4, ip[n], 0, "indices") < 0) goto done;
    const int32_t *ix = vb[held++].buf;
    for (int64_t e = 0; e < ip[n]; e++)
        if (ix[e] < 0 || ix[e] >= n) {
            PyErr_SetString(PyExc_ValueError, "neighbour index out of range");
            goto done;
        }
    if (get_buffer(ow, &vb[held], 8, n, 0, "weights") < 0) goto done;
    const double *wt = vb[held++].buf;
    if (get_buffer(odh, &vb[held], 8, b, 0, "dh") < 0) goto done;
    const double *dh = vb[held++].buf;
    if (get_buffer(oout, &vb[held], 8, b * n, 1, "out") < 0) goto done;
    double *out = vb[held++].buf;

    int64_t kmax = 0;
    for (Py_ssize_t i = 0; i < b * n; i++) {
        if (L[i] < 0) {
            PyErr_SetString(PyExc_ValueError, "levels must be non-negative");
            goto done;
        }
        if (L[i] > kmax) kmax = L[i];
    }
    if (kmax >= INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "too many thresholds (at most 2^31 - 2)");
        goto done;
    }
    w.pt = malloc((size_t)n * sizeof(point_t));
    w.parent = malloc((size_t)n * sizeof(int32_t));
    w.lev = malloc((size_t)n * sizeof(int32_t));
    w.roots = malloc((size_t)n * sizeof(int32_t));
    w.order = malloc((size_t)n * sizeof(int32_t));
    w.start = malloc((size_t)(kmax + 2) * sizeof(int64_t));
    w.tparent = malloc((size_t)(2 * n) * sizeof(int32_t));
    w.tval = malloc((size_t)(2 * n) * sizeof(double));
    w.tpow = malloc((size_t)(2 * n) * sizeof(double));
    w.pnode = malloc((size_t)n * sizeof(int32_t));
    w.path = malloc((size_t)(2 * n) * sizeof(int32_t));
    w.done = malloc((size_t)(2 * n));
    if (!w.pt || !w.parent || !w.lev || !w.roots || !w.order || !w.start || !w.tparent || !w.tval || !w.tpow || !w.pnode || !w.path ||
        !w.done) {
        PyErr_NoMemory();
        goto done;
    }
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t r = 0; r < b; r++)
        tfce_map(&w, L + r * n, ip, ix, wt, (int32_t)n, E, H, dh[r], out + r * n);
    Py_END_ALLOW_THREADS
    result = Py_None;
    Py_INCREF(result);
done:
    free(w.pt);
    free(w.parent);
    free(w.lev);
    free(w.roots);
    free(w.order);
    free(w.start);
    free(w.tparent);
    free(w.tval);
    free(w.tpow);
    free(w.pnode);
    free(w.path);
    free(w.done);
    for (int i = 0; i < held; i++) PyBuffer_Release(&vb[i]);
    return result;
}

static PyMethodDef methods[] = {
    {"positive", py_positive, METH_VARARGS,
     "positive(levels, indptr, indices, weights, E, H, dh, out, b, n): TFCE of b maps of n points from their "
     "integer levels (int64, (b, n)), a symmetric CSR neighbour graph (int64 indptr, int32 indices), point "
     "extents (float64), the step of each map (float64, (b,)); writes out (float64, (b, n))."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "ctfce", "Exact incremental TFCE (union-find).", -1,
                                    methods};

PyMODINIT_FUNC PyInit_ctfce(void) { return PyModule_Create(&module); }
