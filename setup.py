"""Build of the optional compiled kernel; everything else is in pyproject.toml.

``hksmooth.solvers.cstencil`` is one fused step of the voxel-stencil heat
operator (plain C, the CPython API only, no NumPy headers).  It is optional:
without a C compiler the build goes on and hksmooth uses its NumPy
implementation of the same step (``hksmooth.solvers.operators``).
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "hksmooth.solvers.cstencil",
            ["hksmooth/solvers/cstencil.c"],
            extra_compile_args=["-O3"],
            optional=True,
        )
    ]
)
