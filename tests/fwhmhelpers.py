"""An estimate of smoothness written apart from hksmooth's (tests and benchmarks compare against it)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["classic_fwhm"]


def classic_fwhm(volumes, spacing, inner):
    """AFNI 3dFWHMx's classic estimate per axis, in numpy: ``rho = 1 - Var(diff) / (2 Var)`` over ``inner``.

    ``volumes`` has the shape of ``inner`` (3D), optionally with a trailing axis of fields (pooled);
    the FWHM of a Gaussian autocorrelation with that neighbour correlation is ``h sqrt(-2 ln 2 / ln rho)``.
    """
    r = volumes - volumes[inner].mean(axis=0)
    out = []
    for a, h in enumerate(spacing):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[a], hi[a] = slice(0, -1), slice(1, None)
        both = inner[tuple(lo)] & inner[tuple(hi)]
        d = (r[tuple(hi)] - r[tuple(lo)])[both]
        rho = 1.0 - np.mean(d**2) / (2.0 * np.mean(r[inner] ** 2))
        out.append(h * math.sqrt(-2.0 * math.log(2.0) / math.log(rho)))
    return np.array(out)
