"""Build of the optional compiled kernels; everything else is in pyproject.toml.

The kernels are the package ``hksmooth_native`` (folder ``native/``), a
top-level name of its own so that the installed build is the one imported
even when the tests run from a source checkout.

``hksmooth_native.cstencil`` is one fused step of the voxel-stencil heat
operator (plain C, the CPython API only, no NumPy headers).  It is optional:
without a C compiler the build goes on and hksmooth uses its NumPy
implementation of the same step (``hksmooth.solvers.operators``).

``hksmooth_native.csparse`` is a CSR matrix times a block of vectors stored
as rows (the mass products of the block eigen-solver), optional in the same
way: without it hksmooth uses scipy's product (``hksmooth.solvers.krylov``).

``hksmooth_native.ccheb`` is the fused Chebyshev step of the CSR heat
operator (surfaces, tets and graphs with a diagonal mass), and sweeps of
several steps over its banded (reverse Cuthill-McKee) ordering, optional in
the same way: without it hksmooth uses scipy's product
(``hksmooth.solvers.operators.CsrHeatOperator``).

``hksmooth_native.ctfce`` is the exact incremental (union-find) TFCE
(plain C, the CPython buffer API only), optional in the same way: without it
hksmooth uses the scipy ``connected_components`` implementation
(``hksmooth.analysis.tfce``).
"""

from setuptools import Extension, setup

#: the kernels, each ``native/<name>.c`` built as ``hksmooth_native.<name>``, all alike
KERNELS = ("cstencil", "csparse", "ctfce", "ccheb")

setup(
    ext_modules=[
        Extension(
            f"hksmooth_native.{name}",
            [f"native/{name}.c"],
            depends=["native/buffers.h"],
            extra_compile_args=["-O3"],
            optional=True,
        )
        for name in KERNELS
    ]
)
