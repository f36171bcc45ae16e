/*
 * A sparse matrix times a block of vectors stored as rows: OUT = A W^T for a CSR matrix A
 * (n x n, int32 indices), W of shape (b, n) and OUT of shape (n, b), C order
 * (hksmooth.solvers.krylov.MassRows: the mass products of the block eigen-solver).
 *
 * The block is transposed into a scratch (n, g) array, g <= 8 rows at a time, so
 * that each stored entry of A reads one cache line (its g values are adjacent)
 * instead of g, and each row of OUT is written as one run.  Writing OUT as (b, n)
 * rows instead, 8 stores 8 * n bytes apart per row of A, was measured 1.7x slower
 * (163,842-vertex cotangent mass, 7 entries a row, b = 8: 4.9 ms against 2.8 ms).
 *
 * Plain C and the CPython buffer API only; the GIL is released during the product.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include "buffers.h"
#include <stdint.h>
#include <stdlib.h>

#define GROUP 8

/* OUT[i * ldo + j] = sum_k data[k] X[indices[k] * G + j] for j < G (X: G rows of the block, transposed);
   one function per G, so that the compiler keeps the G sums in registers */
#define PRODUCT(G)                                                                                           \
    static void product##G(const int32_t *indptr, const int32_t *indices, const double *data, const double *X, \
                           double *out, Py_ssize_t n, Py_ssize_t ldo)                                         \
    {                                                                                                          \
        for (Py_ssize_t i = 0; i < n; i++) {                                                                   \
            double s[G] = {0.0};                                                                               \
            for (int32_t k = indptr[i]; k < indptr[i + 1]; k++) {                                              \
                const double a = data[k];                                                                      \
                const double *x = X + (Py_ssize_t)indices[k] * G;                                              \
                for (int j = 0; j < G; j++) s[j] += a * x[j];                                                  \
            }                                                                                                  \
            double *o = out + i * ldo;                                                                         \
            for (int j = 0; j < G; j++) o[j] = s[j];                                                           \
        }                                                                                                      \
    }
PRODUCT(1)
PRODUCT(2)
PRODUCT(3)
PRODUCT(4)
PRODUCT(5)
PRODUCT(6)
PRODUCT(7)
PRODUCT(8)

typedef void (*product_fn)(const int32_t *, const int32_t *, const double *, const double *, double *, Py_ssize_t,
                           Py_ssize_t);
static const product_fn PRODUCTS[GROUP + 1] = {NULL,     product1, product2, product3, product4,
                                               product5, product6, product7, product8};

/* whether indptr is a valid row pointer of n rows and every index lies in [0, n) */
static int valid_pattern(const int32_t *indptr, const int32_t *indices, Py_ssize_t n, Py_ssize_t n_indices)
{
    if (indptr[0] != 0 || indptr[n] > n_indices) return 0;
    for (Py_ssize_t i = 0; i < n; i++)
        if (indptr[i + 1] < indptr[i]) return 0;
    const Py_ssize_t nnz = indptr[n];
    int32_t lo = 0, hi = 0;
    for (Py_ssize_t k = 0; k < nnz; k++) {
        const int32_t c = indices[k];
        lo = c < lo ? c : lo;
        hi = c > hi ? c : hi;
    }
    return lo >= 0 && hi < n;
}

PyDoc_STRVAR(rows_product_doc,
             "rows_product(indptr, indices, data, W, scratch, out, n, b)\n--\n\n"
             "out = A @ W.T for the n x n CSR matrix A (int32 indptr, indices; float64 data), W of shape\n"
             "(b, n) and out of shape (n, b), float64, C order; scratch: n * min(b, 8) float64 of workspace.\n"
             "Raises ValueError on an invalid pattern.");

static PyObject *rows_product(PyObject *self, PyObject *args)
{
    PyObject *o_indptr, *o_indices, *o_data, *o_W, *o_X, *o_out;
    Py_ssize_t n, b;
    if (!PyArg_ParseTuple(args, "OOOOOOnn", &o_indptr, &o_indices, &o_data, &o_W, &o_X, &o_out, &n, &b))
        return NULL;
    if (n < 1 || b < 1) {
        PyErr_SetString(PyExc_ValueError, "rows_product: n and b must be positive");
        return NULL;
    }
    const Py_ssize_t g_max = b < GROUP ? b : GROUP;
    Py_buffer v_indptr, v_indices, v_data, v_W, v_X, v_out;
    if (get_buffer(o_indptr, &v_indptr, 4, n + 1, 0, "indptr") < 0) return NULL;
    if (get_buffer(o_indices, &v_indices, 4, 0, 0, "indices") < 0) goto fail_indptr;
    const int32_t *indptr = (const int32_t *)v_indptr.buf, *indices = (const int32_t *)v_indices.buf;
    if (!valid_pattern(indptr, indices, n, v_indices.len / 4)) {
        PyErr_SetString(PyExc_ValueError, "rows_product: not a valid n x n CSR pattern");
        goto fail_indices;
    }
    if (get_buffer(o_data, &v_data, 8, indptr[n], 0, "data") < 0) goto fail_indices;
    if (get_buffer(o_W, &v_W, 8, b * n, 0, "W") < 0) goto fail_data;
    if (get_buffer(o_X, &v_X, 8, g_max * n, 1, "scratch") < 0) goto fail_W;
    if (get_buffer(o_out, &v_out, 8, b * n, 1, "out") < 0) goto fail_X;
    {
        const char *w0 = v_W.buf, *x0 = v_X.buf, *o0 = v_out.buf;
        const char *w1 = w0 + v_W.len, *x1 = x0 + v_X.len, *o1 = o0 + v_out.len;
        if ((o0 < w1 && w0 < o1) || (o0 < x1 && x0 < o1) || (x0 < w1 && w0 < x1)) {
            PyErr_SetString(PyExc_ValueError, "rows_product: W, scratch and out must not overlap");
            goto fail_out;
        }
    }
    const double *data = (const double *)v_data.buf, *W = (const double *)v_W.buf;
    double *X = (double *)v_X.buf, *out = (double *)v_out.buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t j0 = 0; j0 < b; j0 += GROUP) {
        const int g = (int)(b - j0 < GROUP ? b - j0 : GROUP);
        const double *Wg = W + j0 * n;
        for (Py_ssize_t i = 0; i < n; i++)
            for (int j = 0; j < g; j++) X[i * g + j] = Wg[j * n + i];
        PRODUCTS[g](indptr, indices, data, X, out + j0, n, b);
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&v_out);
    PyBuffer_Release(&v_X);
    PyBuffer_Release(&v_W);
    PyBuffer_Release(&v_data);
    PyBuffer_Release(&v_indices);
    PyBuffer_Release(&v_indptr);
    Py_RETURN_NONE;
fail_out:
    PyBuffer_Release(&v_out);
fail_X:
    PyBuffer_Release(&v_X);
fail_W:
    PyBuffer_Release(&v_W);
fail_data:
    PyBuffer_Release(&v_data);
fail_indices:
    PyBuffer_Release(&v_indices);
fail_indptr:
    PyBuffer_Release(&v_indptr);
    return NULL;
}

static PyMethodDef methods[] = {
    {"rows_product", rows_product, METH_VARARGS, rows_product_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "csparse",
    "A CSR matrix times a block of vectors stored as rows (hksmooth's block eigen-solver).", -1, methods,
};

PyMODINIT_FUNC PyInit_csparse(void) { return PyModule_Create(&module); }
