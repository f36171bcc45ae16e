"""Compiled kernels of hksmooth (installed as ``hksmooth_native``), each optional.

* ``cstencil``: one fused Chebyshev step of the voxel-stencil heat operator,
  and two steps per sweep (:class:`hksmooth.solvers.operators.VoxelStencilHeatOperator`).
* ``csparse``: a CSR matrix times a block of vectors stored as rows
  (:class:`hksmooth.solvers.krylov.MassRows`).
* ``ctfce``: the exact incremental (union-find) TFCE (:mod:`hksmooth.analysis.tfce`).

Plain C with the CPython buffer API only (no NumPy headers), built by
``setup.py`` when a C compiler is there.  Without them hksmooth runs the NumPy
and scipy implementations of the same computations, which are also the
references the compiled ones are tested against.  The package has its own
top-level name so that the installed build is found even when the tests run
from a source checkout (where ``hksmooth/`` comes first on ``sys.path``).
"""
