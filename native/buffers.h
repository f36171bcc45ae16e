/* Shared by the compiled kernels of hksmooth_native: reading NumPy arrays through the
   CPython buffer protocol (no NumPy headers). */
#ifndef HKSMOOTH_NATIVE_BUFFERS_H
#define HKSMOOTH_NATIVE_BUFFERS_H

#include <Python.h>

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

#endif
