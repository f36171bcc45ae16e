"""Solvers: eigenbases and the action of the heat semigroup.

* :mod:`~hksmooth.solvers.factor`: sparse Cholesky / SuperLU factorisations;
* :mod:`~hksmooth.solvers.eigen`: :class:`~hksmooth.solvers.eigen.Eigenbasis`
  and :func:`~hksmooth.solvers.eigen.compute_eigenbasis` (dense ``eigh`` or
  shift-invert Lanczos, Rayleigh-Ritz, guards, cache);
* :mod:`~hksmooth.solvers.chebyshev`: the Chebyshev expansion of
  ``exp(-sigma x)``, its degree and error bound, the recurrence;
* :mod:`~hksmooth.solvers.operators`: the operators the recurrence applies
  (voxel stencil, CSR with lumped mass, CSR with inner consistent-mass solves);
* :mod:`~hksmooth.solvers.exact`: exact smoothing ``expm(-sigma A^-1 C) f``.

This package's ``__init__`` imports nothing, so that the domain classes can
use the operators without an import circle.
"""
