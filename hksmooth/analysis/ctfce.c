/*
 * Exact incremental TFCE (hksmooth.analysis.tfce.TFCE.positive, compiled).
 *
 * Input per map: the integer level L[p] = number of thresholds h_k = k dh
 * with s(p) >= h_k (computed in Python with the library's convention), the
 * neighbour graph in CSR form (both directions) and the point extents w[p].
 * TFCE(p) = sum_{k = 1 .. L[p]} e(cluster(p, k))^E (k dh)^H dh.
 *
 * The points enter a union-find (union by size, path halving) level by level
 * from the highest level down: at level k every point with L[p] = k is added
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
 * one pass over the nodes.  Each
 * term e^E * (k dh)^H * dh is computed exactly as the scipy implementation
 * computes it, so the two differ only by the order of the additions.
 *
 * Cost per map: O(n + m alpha(n)) for the union-find, O(K * roots) for the
 * levels, at most 2 n tree nodes.  Plain C and the CPython buffer API only.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    int64_t *parent;   /* union-find parent (n), -1: not yet added */
    double *size;      /* extent of a root's cluster (n) */
    int64_t *node;     /* tree node of a root's cluster (n), -1: none yet */
    int64_t *stamp;    /* level at which a root's node was made (n) */
    int64_t *roots;    /* current roots (n) */
    int64_t *order;    /* points by level, descending (n) */
    int64_t *start;    /* first position of each level in order (K + 2) */
    int64_t *tparent;  /* tree node parent (2 n), -1: a root of the tree */
    double *tval;      /* tree node value, then cumulative score (2 n) */
    double *tpow;      /* e^E of the tree node (2 n) */
    int64_t *pnode;    /* tree node of each point (n) */
    int64_t *path;     /* a path up the tree (2 n) */
    char *done;        /* tree node's cumulative sum is final (2 n) */
} work_t;

static inline int64_t find(int64_t *parent, int64_t x)
{
    while (parent[x] != x) {
        parent[x] = parent[parent[x]];
        x = parent[x];
    }
    return x;
}

/* a new tree node for root r at level k (once per level), child of r's previous node */
static inline void touch(work_t *w, int64_t r, int64_t k, int64_t *n_nodes)
{
    if (w->stamp[r] == k) return;
    const int64_t t = (*n_nodes)++;
    w->tparent[t] = -1;
    w->tval[t] = 0.0;
    if (w->node[r] >= 0) w->tparent[w->node[r]] = t;
    w->node[r] = t;
    w->stamp[r] = k;
}

/* one map: levels L (n), out (n); returns -1 on a level beyond kmax */
static int tfce_map(work_t *w, const int64_t *L, const int64_t *indptr, const int32_t *indices, const double *wt,
                    int64_t n, double E, double H, double dh, int64_t kmax, double *out)
{
    int64_t K = 0;
    for (int64_t p = 0; p < n; p++) {
        if (L[p] > kmax || L[p] < 0) return -1;
        if (L[p] > K) K = L[p];
    }
    if (K == 0) {
        memset(out, 0, (size_t)n * sizeof(double));
        return 0;
    }
    /* counting sort of the points with L >= 1 by level, descending: level k occupies start[k] .. start[k - 1] */
    int64_t *start = w->start;
    for (int64_t k = 0; k <= K + 1; k++) start[k] = 0;
    for (int64_t p = 0; p < n; p++)
        if (L[p] > 0) start[L[p]]++;
    int64_t pos = 0;
    for (int64_t k = K; k >= 1; k--) {
        const int64_t c = start[k];
        start[k] = pos;
        pos += c;
    }
    start[0] = pos;
    for (int64_t p = 0; p < n; p++) {
        w->parent[p] = -1;
        w->node[p] = -1;
        w->stamp[p] = 0;
    }
    /* place the points: start[k] is advanced while filling, then restored */
    for (int64_t p = 0; p < n; p++)
        if (L[p] > 0) w->order[start[L[p]]++] = p;
    /* after filling, start[k] is the end of level k = the start of level k - 1; shift back */
    for (int64_t k = 1; k <= K; k++) start[k] = (k < K) ? start[k + 1] : 0;
    /* now level k occupies start[k] .. start[k - 1] (start[K] = 0, start[0] = count) */

    int64_t n_roots = 0, n_nodes = 0;
    for (int64_t k = K; k >= 1; k--) {
        const int64_t a = start[k], b = start[k - 1];
        /* add the points of level k, join them to present neighbours */
        for (int64_t i = a; i < b; i++) {
            const int64_t p = w->order[i];
            w->parent[p] = p;
            w->size[p] = wt[p];
            w->roots[n_roots++] = p;
        }
        for (int64_t i = a; i < b; i++) {
            const int64_t p = w->order[i];
            for (int64_t e = indptr[p]; e < indptr[p + 1]; e++) {
                const int64_t q = indices[e];
                if (w->parent[q] < 0) continue;
                int64_t rp = find(w->parent, p), rq = find(w->parent, q);
                if (rp == rq) continue;
                if (w->size[rp] < w->size[rq] || (w->size[rp] == w->size[rq] && rp > rq)) {
                    const int64_t t = rp;
                    rp = rq;
                    rq = t;
                }
                /* rq goes under rp: both clusters end here; rp's cluster gets a node at level k */
                touch(w, rp, k, &n_nodes);
                if (w->node[rq] >= 0 && w->node[rq] != w->node[rp]) w->tparent[w->node[rq]] = w->node[rp];
                w->parent[rq] = rp;
                w->size[rp] += w->size[rq];
            }
        }
        for (int64_t i = a; i < b; i++) touch(w, find(w->parent, w->order[i]), k, &n_nodes);
        /* drop the absorbed roots; e^E of every node made at this level */
        int64_t m = 0;
        for (int64_t i = 0; i < n_roots; i++) {
            const int64_t r = w->roots[i];
            if (w->parent[r] != r) continue;
            w->roots[m++] = r;
            if (w->stamp[r] == k) w->tpow[w->node[r]] = pow(w->size[r], E);
        }
        n_roots = m;
        const double hH = pow((double)k * dh, H);
        for (int64_t i = 0; i < n_roots; i++) {
            const int64_t t = w->node[w->roots[i]];
            w->tval[t] += w->tpow[t] * hH * dh;
        }
        for (int64_t i = a; i < b; i++) w->pnode[w->order[i]] = w->node[find(w->parent, w->order[i])];
    }
    /* cumulative sums from the tree's roots down (a node made at level k may be the parent of one made
       later at the same level: walk up to a finished node, then add down the path) */
    char *done = w->done;
    memset(done, 0, (size_t)n_nodes);
    for (int64_t t = 0; t < n_nodes; t++) {
        int64_t depth = 0, x = t;
        while (x >= 0 && !done[x]) {
            w->path[depth++] = x;
            x = w->tparent[x];
        }
        double base = x >= 0 ? w->tval[x] : 0.0;
        while (depth > 0) {
            const int64_t y = w->path[--depth];
            w->tval[y] += base;
            done[y] = 1;
            base = w->tval[y];
        }
    }
    for (int64_t p = 0; p < n; p++) out[p] = L[p] > 0 ? w->tval[w->pnode[p]] : 0.0;
    return 0;
}

/* a contiguous buffer of the expected item size and at least n items */
static int get_buffer(PyObject *obj, Py_buffer *view, Py_ssize_t itemsize, Py_ssize_t n, int writable,
                      const char *name)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) return -1;
    if (view->itemsize != itemsize || view->len < n * itemsize) {
        PyErr_Format(PyExc_ValueError, "%s: expected at least %zd items of %zd bytes", name, n, itemsize);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static PyObject *py_positive(PyObject *self, PyObject *args)
{
    PyObject *oL, *oip, *oix, *ow, *odh, *oout;
    Py_ssize_t b, n;
    double E, H;
    if (!PyArg_ParseTuple(args, "OOOOddOOnn", &oL, &oip, &oix, &ow, &E, &H, &odh, &oout, &b, &n)) return NULL;
    if (b < 0 || n < 1) {
        PyErr_SetString(PyExc_ValueError, "need b >= 0 maps of n >= 1 points");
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
    for (Py_ssize_t i = 0; i < b * n; i++)
        if (L[i] > kmax) kmax = L[i];
    w.parent = malloc((size_t)n * sizeof(int64_t));
    w.size = malloc((size_t)n * sizeof(double));
    w.node = malloc((size_t)n * sizeof(int64_t));
    w.stamp = malloc((size_t)n * sizeof(int64_t));
    w.roots = malloc((size_t)n * sizeof(int64_t));
    w.order = malloc((size_t)n * sizeof(int64_t));
    w.start = malloc((size_t)(kmax + 2) * sizeof(int64_t));
    w.tparent = malloc((size_t)(2 * n) * sizeof(int64_t));
    w.tval = malloc((size_t)(2 * n) * sizeof(double));
    w.tpow = malloc((size_t)(2 * n) * sizeof(double));
    w.pnode = malloc((size_t)n * sizeof(int64_t));
    w.path = malloc((size_t)(2 * n) * sizeof(int64_t));
    w.done = malloc((size_t)(2 * n));
    if (!w.parent || !w.size || !w.node || !w.stamp || !w.roots || !w.order || !w.start || !w.tparent || !w.tval ||
        !w.tpow || !w.pnode || !w.path || !w.done) {
        PyErr_NoMemory();
        goto done;
    }
    int bad = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t r = 0; r < b && !bad; r++) {
        if (tfce_map(&w, L + r * n, ip, ix, wt, n, E, H, dh[r], kmax, out + r * n) < 0) bad = 1;
    }
    Py_END_ALLOW_THREADS
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "levels must be non-negative");
        goto done;
    }
    result = Py_None;
    Py_INCREF(result);
done:
    free(w.parent);
    free(w.size);
    free(w.node);
    free(w.stamp);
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
