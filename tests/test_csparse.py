"""The compiled block mass product (``hksmooth_native.csparse``) against scipy's product.

:class:`hksmooth.solvers.krylov.MassRows` forms ``A W`` for a block of vectors
stored as rows, the products of the block eigen-solver's A-inner products.
The kernel sums each row's stored entries in CSR order, as scipy does, so the
two agree to rounding (a fused multiply-add, where a compiler contracts one,
changes the last bits), for every block size (the kernel groups 8 rows at a
time, so sizes below, at and above 8 are checked), on unsorted and duplicate
entries, and on a matrix with empty rows.  Its memory safety is checked too:
an invalid pattern, short or overlapping buffers raise instead of reading or
writing out of bounds.

Without a C compiler the package falls back to scipy's product and these tests
skip, except on CI (``CI=true``), where a missing build is a failure.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from nativehelpers import require_compiled

from hksmooth.solvers.krylov import MassRows, csparse

require_compiled(csparse, "csparse", "product")


def _matrix(n, seed, *, empty_rows=0):
    """A random symmetric sparse matrix with unsorted and duplicate entries (CSR, int32, not canonical)."""
    rng = np.random.default_rng(seed)
    m = 6 * n
    rows, cols = rng.integers(0, n, m), rng.integers(0, n, m)
    rows, cols = np.concatenate([rows, cols, np.arange(n)]), np.concatenate([cols, rows, np.arange(n)])
    vals = rng.standard_normal(rows.size)
    keep = ~np.isin(rows, np.arange(empty_rows))
    A = sp.coo_matrix((vals[keep], (rows[keep], cols[keep])), shape=(n, n))
    # CSR without summing duplicates or sorting: the kernel must take what scipy takes
    order = np.argsort(A.row, kind="stable")
    r, c, v = A.row[order], A.col[order], A.data[order]
    indptr = np.zeros(n + 1, dtype=np.int32)
    np.add.at(indptr, r + 1, 1)
    indptr = np.cumsum(indptr, dtype=np.int32)
    M = sp.csr_matrix((v, c.astype(np.int32), indptr), shape=(n, n))
    assert not M.has_canonical_format
    return M


def _assert_product(out, A, W):
    """``out == (A W^T)^T`` to the rounding of the sums: ``4 eps sum_k |a_ik| |w_jk|`` per entry."""
    ref = (A @ W.T).T
    bound = 4 * np.finfo(float).eps * (abs(A) @ np.abs(W).T).T
    assert out.shape == ref.shape
    assert np.all(np.abs(out - ref) <= bound)


@pytest.mark.parametrize("b", [1, 3, 8, 11, 16, 21])
def test_rows_product_matches_scipy(b):
    A = _matrix(503, seed=b, empty_rows=3)
    W = np.random.default_rng(100 + b).standard_normal((b, A.shape[0]))
    out = MassRows(A)(W)
    _assert_product(out, A, W)
    assert np.all(out[:, :3] == 0.0)  # the empty rows


def test_rows_product_of_a_basis_slice_and_a_transposed_view():
    """The solver passes rows of its basis (C-ordered slices) and transposed views (copied first)."""
    A = _matrix(301, seed=7)
    V = np.random.default_rng(8).standard_normal((20, A.shape[0]))
    mr = MassRows(A)
    _assert_product(mr(V[4:12]), A, V[4:12])
    F = np.asfortranarray(V[:8])
    _assert_product(mr(F), A, F)


def test_diagonal_and_int64_fallbacks_agree():
    A = _matrix(211, seed=3)
    W = np.random.default_rng(4).standard_normal((5, A.shape[0]))
    wide = sp.csr_matrix(A)
    wide.indices = wide.indices.astype(np.int64)
    wide.indptr = wide.indptr.astype(np.int64)
    assert MassRows(wide)._csr is None  # scipy's product
    np.testing.assert_allclose(MassRows(wide)(W), (A @ W.T).T, rtol=0, atol=1e-13)
    d = np.random.default_rng(5).random(A.shape[0]) + 0.5
    np.testing.assert_array_equal(MassRows(sp.diags(d), a_diag=d)(W), W * d)


def _args(A, W, b=None):
    n = A.shape[0]
    b = W.shape[0] if b is None else b
    return [A.indptr, A.indices, A.data, W, np.empty(n * min(b, 8)), np.empty((n, b)), n, b]


def test_invalid_input_raises():
    A = sp.csr_matrix(_matrix(50, seed=1))
    W = np.ones((4, 50))
    csparse.rows_product(*_args(A, W))  # valid: no error
    bad = A.copy()
    bad.indices = bad.indices.copy()
    bad.indices[3] = 50  # out of range
    with pytest.raises(ValueError, match="CSR pattern"):
        csparse.rows_product(*_args(bad, W))
    bad.indices[3] = -1
    with pytest.raises(ValueError, match="CSR pattern"):
        csparse.rows_product(*_args(bad, W))
    bad = A.copy()
    bad.indptr = bad.indptr.copy()
    bad.indptr[5], bad.indptr[6] = bad.indptr[6], bad.indptr[5] - 1  # decreasing
    with pytest.raises(ValueError, match="CSR pattern"):
        csparse.rows_product(*_args(bad, W))
    args = _args(A, W)
    args[3] = np.ones((3, 50))  # W shorter than b rows
    with pytest.raises(ValueError, match="W"):
        csparse.rows_product(*args)
    args = _args(A, W)
    args[4] = np.empty(10)  # scratch too small
    with pytest.raises(ValueError, match="scratch"):
        csparse.rows_product(*args)
    args = _args(A, W)
    args[1] = A.indices.astype(np.int64)
    with pytest.raises(ValueError, match="indices"):
        csparse.rows_product(*args)
    args = _args(A, W)
    buf = np.empty(4 * 50 + 4 * 50)
    args[3], args[5] = buf[:200], buf[100:300]  # out overlaps W
    buf[:200] = 1.0
    with pytest.raises(ValueError, match="overlap"):
        csparse.rows_product(*args)
    args = _args(A, W)
    args[5] = np.empty((50, 4))[:, ::2]  # not contiguous
    with pytest.raises((ValueError, BufferError)):
        csparse.rows_product(*args)
