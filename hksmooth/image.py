"""Heat-kernel smoothing of NIfTI images inside a mask (nibabel in, nibabel out)."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ._version import __version__
from .domains import Domain
from .errors import ConvergenceError, DomainError, InputDataError, MaskError
from .bandwidth import (
    check_bandwidth,
    check_bandwidths,
    check_fwhm_per_axis,
    domain_bandwidth,
    resolve_bandwidths,
    resolve_fwhm_xyz,
    resolve_sigma,
)
from .heat import check_fwhm_range, sigma_to_fwhm
from .analysis.variance import estimate_smoothness
from .smoothing import HeatSmoother, choose_method
from .validation import (
    NAN_POLICIES,
    check_bc,
    check_fwhm_convention,
    check_lumped,
    check_method,
    check_nan,
    check_sigma,
    check_tol,
)

__all__ = [
    "smooth_image",
    "ImageSmoother",
    "resolve_sigma",
    "resolve_bandwidths",
    "resolve_fwhm_xyz",
    "estimate_fwhm",
    "image_bandwidths",
    "image_domain_mask",
    "image_like",
    "threshold_mask",
    "output_dtype_for",
    "OUTPUT_DTYPES",
    "SmoothingReport",
    "TO_FWHM_RTOL",
    "TO_FWHM_DAMPING",
    "TO_FWHM_MAX_STEPS",
    "NAN_POLICIES",
]

logger = logging.getLogger(__name__)

#: what ``output_dtype=`` accepts (``None``: keep the input's precision, :func:`output_dtype_for`)
OUTPUT_DTYPES = (None, "float32", "float64")

#: ``to_fwhm``: stop when the estimated FWHM is within this fraction of the target
TO_FWHM_RTOL = 0.05
#: ``to_fwhm``: fraction of the flat-space step ``(F^2 - F_cur^2) / (16 ln 2)`` taken (< 1: no overshoot)
TO_FWHM_DAMPING = 0.8
#: ``to_fwhm``: most smoothing steps before giving up
TO_FWHM_MAX_STEPS = 10


@dataclass(frozen=True)
class SmoothingReport:
    """What :func:`smooth_image` did (attached to the output as ``img.hksmooth_report``).

    ``reason`` says why the method ran (``method='auto'``'s choice), ``tol``
    is the tolerance it was asked for (truncation weight or error bound) and
    ``error_estimate`` the bound it reached; ``timings`` are seconds per stage.
    """

    sigma: float
    bc: str
    method: str
    n_voxels: int
    n_volumes: int
    n_eigs: int | None
    error_estimate: float
    timings: dict
    degree: int | None = None
    domain: str = "voxel"
    n_points: int | None = None
    lumped: bool = True
    reason: str = ""
    tol: float | None = None
    fwhm_xyz: tuple | None = None
    to_fwhm: float | None = None
    to_fwhm_steps: int | None = None
    fwhm_estimate: float | None = None
    #: labels of a per-label smoothing (``labels=``), None without labels
    n_labels: int | None = None
    #: voxels of the mask (or labels) left out of the domain by ``nan='exclude'``
    n_nonfinite_excluded: int = 0
    #: the operator pair (``'voxel6+lumped'``, ``'monotone+lumped'``, ...; :meth:`hksmooth.Domain.operator_name`)
    operator: str = ""
    #: whether that pair is monotone, read off its matrices (:meth:`hksmooth.Domain.is_monotone`)
    monotone: bool | None = None
    #: the :class:`~hksmooth.bandwidth.Bandwidth`: the FWHM asked for and its convention, the sigma
    #: per axis and the effective FWHM in the flat interior (None for ``to_fwhm``)
    bandwidth: object = None
    #: the domain smoothed in (its pieces are counted when first asked for)
    smoothed_domain: object = field(default=None, repr=False, compare=False)
    #: the :class:`~hksmooth.smoothing.SmoothingInfo` of this bandwidth (every field of it is in
    #: :meth:`provenance`)
    info: object = field(default=None, repr=False, compare=False)

    @property
    def n_components(self) -> int:
        """Connected pieces of the domain (each conserves its integral under Neumann)."""
        return int(self.smoothed_domain.n_components)

    @property
    def mass(self) -> str:
        """``'lumped'`` or ``'consistent'``."""
        return "lumped" if self.lumped else "consistent"

    @property
    def truncated(self) -> bool:
        """Whether the error bound exceeds the tolerance asked for (a truncation accepted by name)."""
        return self.tol is not None and self.error_estimate > self.tol

    def provenance(self, **run) -> dict:
        """What was asked for and what ran, as plain JSON-ready values (``descrip`` is its short form).

        :func:`hksmooth.provenance.smoothing_provenance` of :attr:`info` (every
        field of the :class:`~hksmooth.smoothing.SmoothingInfo`: operator,
        monotone, inertia, ...) and of this report (every field, the
        bandwidth's as its own keys: ``fwhm_requested``, ``fwhm_convention``,
        ``sigma_xyz``, ``fwhm_effective``), with ``run`` (the caller's: files,
        command) after them.
        """
        from .provenance import smoothing_provenance

        out = smoothing_provenance(self.info) if self.info is not None else {}
        out.update(smoothing_provenance(self, **run))
        return out

    def describe(self, bandwidth: str | None = None) -> str:
        """Short summary for the NIfTI ``descrip`` field (at most 79 characters, every word whole).

        The version and the bandwidth: a FWHM run says the FWHM asked for,
        its convention and, where the 79 characters leave room, the sigma per
        axis (``fwhm=6 effective sigma=3.844``); ``bandwidth`` is another text
        for it (a stack's ``stack sigma=1,2``).  Then, in this order, as many
        of the ``to_fwhm`` result, an accepted truncation's bound, labels,
        excluded voxels, bc, method, mass, domain and monotone as fit, the most
        important first (method, mass, the bound, the ``to_fwhm`` result,
        labels, excluded voxels, bc); :meth:`provenance` (the JSON sidecar)
        has everything.
        """
        bw = self.bandwidth
        if bandwidth is not None:
            heads = [bandwidth]
        elif bw is not None and bw.fwhm is not None:
            # the longest form that fits: per-axis sigmas to 4 digits, then 3, then the convention abbreviated,
            # then without the sigmas (per axis on anisotropic voxels they rarely fit: provenance() has them)
            forms = [dict(digits=4), dict(digits=3), dict(digits=3, short=True), dict(sigma=False)]
            heads = [bw.describe(**f).replace("fwhm=", "fwhm_xyz=" if self.fwhm_xyz is not None else "fwhm=", 1)
                     for f in forms]
        elif self.fwhm_xyz is not None:
            heads = [f"fwhm_xyz={'x'.join(f'{f:.4g}' for f in self.fwhm_xyz)}"]
        else:  # the total sigma of to_fwhm is an outcome, not a request: 4 digits
            heads = [f"sigma={self.sigma:{'.4g' if self.to_fwhm is not None else '.6g'}}"]
        parts = []  # (priority, text) in the order shown; priorities below 6 must fit
        if self.to_fwhm is not None:
            parts.append((2, f"to_fwhm={self.to_fwhm:.4g} est={self.fwhm_estimate:.4g} steps={self.to_fwhm_steps}"))
        if self.truncated:  # accepted by name (allow_truncation): right after the essentials, never left out
            parts.append((1.5, f"bound={self.error_estimate:.2g}"))
        if self.n_labels is not None:
            parts.append((3, f"labels={self.n_labels}"))
        if self.n_nonfinite_excluded:
            parts.append((4, f"nan-excluded={self.n_nonfinite_excluded}"))
        parts += [(5, f"bc={self.bc}"), (0, f"method={self.method}"), (1, f"mass={self.mass}")]
        if self.domain != "voxel":
            parts.append((6, f"domain={self.domain}"))
        if self.monotone is not None:
            parts.append((7, f"mono={int(self.monotone)}"))
        return _fit_descrip([f"hksmooth {__version__} {h}" for h in heads], parts)


#: the NIfTI-1 ``descrip`` field holds 80 bytes, the last a NUL
DESCRIP_LENGTH = 79
#: parts of a descrip of lower priority than this may be left out before a shorter bandwidth text is used
_DESCRIP_OPTIONAL = 6


def _fit_descrip(heads, parts) -> str:
    """The first of ``heads`` (longest first) with which every essential part fits, and the parts that do.

    ``parts`` are ``(priority, text)`` in the order shown; they are taken by
    priority (0 first) while they fit whole in :data:`DESCRIP_LENGTH`, then
    shown in their order.  Never a word cut off.
    """
    for k, head in enumerate(heads):
        room = DESCRIP_LENGTH - len(head)
        taken = set()
        for i in sorted(range(len(parts)), key=lambda i: parts[i][0]):
            if len(parts[i][1]) + 1 <= room:
                taken.add(i)
                room -= len(parts[i][1]) + 1
        essential = {i for i, (priority, _) in enumerate(parts) if priority < _DESCRIP_OPTIONAL}
        if essential <= taken or k == len(heads) - 1:
            return " ".join([head[:DESCRIP_LENGTH]] + [parts[i][1] for i in sorted(taken)])
    return ""


def _label_volume(labels, spatial_shape, affine) -> np.ndarray:
    """Label values (any dtype, not yet checked for integers) on the image grid: shape and affine checked."""
    import nibabel as nib

    spatial_shape = tuple(int(n) for n in spatial_shape)
    regrid = "resample the labels onto the image grid (nearest neighbour)"
    if isinstance(labels, nib.spatialimages.SpatialImage):
        lab = np.asanyarray(labels.dataobj)
        if not np.allclose(labels.affine, affine, atol=1e-4, rtol=1e-6):
            raise InputDataError(f"labels have a different affine (voxel-to-world transform) than the image; {regrid}")
    else:
        lab = np.asarray(labels)
    if lab.ndim == 3 and lab.shape[2] == 1 and len(spatial_shape) == 2:
        lab = lab[:, :, 0]
    if lab.shape != spatial_shape:
        raise InputDataError(
            f"labels have shape {_shape_text(lab.shape)}, the image's spatial shape is {_shape_text(spatial_shape)}; "
            f"{regrid}"
        )
    if lab.dtype == bool or lab.dtype.kind not in "iuf":
        raise InputDataError(f"labels must be integers (a label volume such as an atlas), got dtype {lab.dtype}")
    return lab


def _exclude_nonfinite(data4, m, nan, what="the mask"):
    """The domain ``m`` without the voxels that are NaN or Inf in any volume (``nan='exclude'``), and how many.

    ``nan='error'`` raises instead when there is any.
    """
    bad = m & ~np.all(np.isfinite(data4), axis=-1)
    n_bad = int(bad.sum())
    if not n_bad:
        return m, 0
    if nan == "error":
        raise InputDataError(
            f"{n_bad} voxels inside {what} are NaN or Inf (in at least one volume); fix the data, leave them out "
            "of the mask, or smooth around them with nan='exclude' (command line: --nan exclude): they become "
            "holes in the domain, with no-flux (or Dirichlet) boundaries"
        )
    m = m & ~bad
    if not m.any():
        raise InputDataError(f"every voxel inside {what} is NaN or Inf: nothing is left to smooth")
    logger.info("nan='exclude': %d NaN/Inf voxels left out of the domain (their output stays as input)", n_bad)
    return m, n_bad


def _exact_in_float32(values: np.ndarray) -> bool:
    """Whether every integer (or boolean) value is exactly a float32 (all of them up to 2^24 are)."""
    if values.dtype.kind == "b" or values.dtype.itemsize <= 2:
        return True
    big = values[(values > 2**24) | (values < -(2**24))]
    if big.size == 0:
        return True
    f = big.astype(np.float32)
    if values.dtype.itemsize <= 4:  # 32-bit integers are exact in float64
        return bool(np.array_equal(f.astype(np.float64), big.astype(np.float64)))
    limit = 2.0**64 if values.dtype.kind == "u" else 2.0**63  # 64-bit integers: compare as integers
    if not np.all(np.abs(f.astype(np.float64)) < limit):
        return False
    return bool(np.array_equal(f.astype(values.dtype), big))


def output_dtype_for(data, requested=None) -> np.dtype:
    """The type an output of these input data is written in: the input's precision.

    float64 data are written as float64 (so that outside the domain the
    output is the input, bit for bit), float32 and float16 as float32;
    integers and booleans as float32 when every value is exactly a float32,
    else float64 (an int32 of 1,073,743,655 is not).  Scaled integers
    (``scl_slope``) are read as float64 and so written as float64.

    Parameters
    ----------
    data : ndarray
        The input image's data as read (``np.asanyarray(img.dataobj)``).
    requested : {None, 'float32', 'float64'}
        ``None``: the rule above; otherwise that type (``--dtype``).
    """
    if requested not in OUTPUT_DTYPES:
        raise InputDataError(f"output_dtype must be None, 'float32' or 'float64', got {requested!r}")
    if requested is not None:
        return np.dtype(requested)
    if data.dtype.kind == "f":
        return np.dtype(np.float64 if data.dtype.itemsize >= 8 else np.float32)
    return np.dtype(np.float32 if _exact_in_float32(np.asarray(data)) else np.float64)


def _spatial_view(data: np.ndarray):
    """Split image data into a spatial part (2D or 3D) and a volume axis.

    Returns ``(data4, spatial_shape)`` where ``data4`` has shape
    ``spatial_shape + (T,)``.  ``(X, Y, 1)`` and ``(X, Y, 1, T)`` images are 2D.
    """
    if data.dtype.fields is not None or data.dtype.kind not in "biuf":
        kind = "complex" if data.dtype.kind == "c" else ("RGB/structured" if data.dtype.fields else str(data.dtype))
        raise InputDataError(f"image data are {kind}; hksmooth smooths real scalar images only")
    spatial = _spatial_shape(data.shape)
    n_vol = data.shape[3] if data.ndim == 4 else 1
    return data.reshape(spatial + (n_vol,)), spatial


def _spatial_shape(shape) -> tuple:
    """The spatial part (2D or 3D) of an image shape; ``(X, Y, 1)`` and ``(X, Y, 1, T)`` are 2D."""
    shape = tuple(shape)
    if len(shape) == 2:
        return shape
    if len(shape) in (3, 4):
        return shape[:2] if shape[2] == 1 else shape[:3]
    raise InputDataError(
        f"image is {len(shape)}D with shape {shape}; hksmooth takes 2D, 3D or 4D (a series of volumes)"
    )


def image_domain_mask(data4: np.ndarray) -> np.ndarray:
    """Default domain: voxels finite in every volume and nonzero in at least one."""
    if data4.shape[-1] == 1:  # one volume: no reductions over the last axis
        v = data4[..., 0]
        m = v != 0
        m &= np.isfinite(v)
        return m
    finite = np.all(np.isfinite(data4), axis=-1)
    nonzero = np.any(data4 != 0, axis=-1)
    return finite & nonzero


def _shape_text(shape) -> str:
    return "x".join(str(int(n)) for n in shape)


def threshold_mask(values, threshold) -> np.ndarray:
    """``values > threshold`` as a mask (NaN is outside), for a probability or label map.

    Raises
    ------
    MaskError
        A threshold that is not a finite number, or one that leaves no voxel.
    """
    try:
        t = float(threshold)
    except (TypeError, ValueError):
        t = math.nan
    if not np.isfinite(t):
        raise MaskError(f"threshold {threshold!r} is not a finite number", "give a finite threshold",
                        parameter="mask_threshold")
    m = np.nan_to_num(np.asarray(values).astype(float), nan=-np.inf) > t
    if not m.any():
        raise MaskError(f"is empty: no voxel is above the threshold {t:g}", "give a lower threshold",
                        parameter="mask_threshold")
    return m


def _mask_array(mask, spatial_shape, affine, threshold=None):
    """Mask from an array or a nibabel image, checked against the image grid.

    Only 0/1 or boolean values are accepted, unless ``threshold`` is given:
    then the mask is ``values > threshold`` (a probabilistic or label map).
    Problems raise :class:`~hksmooth.errors.MaskError`.
    """
    import nibabel as nib

    spatial_shape = tuple(int(n) for n in spatial_shape)
    regrid = "resample the mask onto the image grid"
    if isinstance(mask, nib.spatialimages.SpatialImage):
        m = np.asanyarray(mask.dataobj)
        same_affine = np.allclose(mask.affine, affine, atol=1e-4, rtol=1e-6)
    else:
        m = np.asarray(mask)
        same_affine = True
    if m.ndim == 3 and m.shape[2] == 1 and len(spatial_shape) == 2:
        m = m[:, :, 0]
    if m.shape != spatial_shape:
        also = "" if same_affine else " and a different affine (voxel-to-world transform)"
        raise MaskError(
            f"is on another grid: shape {_shape_text(m.shape)}{also}, the image's spatial shape is "
            f"{_shape_text(spatial_shape)}",
            regrid,
        )
    if not same_affine:
        raise MaskError(
            f"has the image's shape {_shape_text(m.shape)} but a different affine (voxel-to-world transform)",
            regrid,
        )
    if m.dtype.kind not in "biuf":
        raise MaskError(f"holds {m.dtype} values", "give a boolean or 0/1 mask")
    if threshold is not None:
        m = threshold_mask(m, threshold)
    elif m.dtype != bool:
        finite = np.isfinite(m) if m.dtype.kind == "f" else np.ones(m.shape, bool)
        values = np.unique(m[finite])
        others = values[~np.isin(values, (0, 1))]
        if not finite.all() or others.size:
            found = ", ".join(f"{v:g}" for v in others[:3]) + (", ..." if others.size > 3 else "")
            what = f"values other than 0 and 1 (e.g. {found})" if others.size else "NaN or Inf values"
            raise MaskError(
                f"is not binary: {what}",
                "give a threshold to use the voxels above it, or binarise the mask first",
                parameter="mask_threshold",
            )
        m = m.astype(bool)
    if not m.any():
        raise MaskError("is empty: no voxel is inside the domain", "give a mask with at least one voxel set")
    return m


def smooth_image(
    img,
    *,
    sigma=None,
    fwhm=None,
    fwhm_xyz=None,
    to_fwhm=None,
    mask=None,
    mask_threshold=None,
    bc: str = "neumann",
    n_eigs=None,
    tol: float = 1e-6,
    connectivity: int = 6,
    memory_budget=None,
    method: str = "auto",
    lumped=None,
    dtype=np.float64,
    domain: str = "voxel",
    edge_length=None,
    mesh_cache: bool = True,
    basis_cache: bool = False,
    cache_dir=None,
    progress=None,
    labels=None,
    nan: str = "error",
    laplacian=None,
    fwhm_convention: str = "effective",
    allow_truncation: bool = False,
    output_dtype=None,
):
    """Heat-kernel smoothing of a NIfTI image inside a domain.

    Parameters
    ----------
    img : nibabel.Nifti1Image or Nifti2Image
        2D, 3D (``X x Y x 1`` counts as 2D) or 4D (a series smoothed volume by
        volume with one eigenbasis).
    sigma : float or sequence of float, optional
        Diffusion time in the affine's units squared (mm^2).  A sequence of
        distinct values smooths at every bandwidth with one domain and one
        plan (the eigenbasis of the smallest sigma, or one Chebyshev
        recurrence whose degree the largest sigma sets) and returns a list.
    fwhm : float or sequence of float, optional
        Full width at half maximum instead of ``sigma`` (affine units): the
        effective smoothness (see ``fwhm_convention``).  On a voxel grid it
        maps to a diffusion time per axis (:meth:`hksmooth.Domain.bandwidth`):
        on anisotropic voxels the graph gets the diagonal conductivity that
        gives ``fwhm`` along every axis.
    fwhm_xyz : sequence of float, optional
        Anisotropic smoothing instead of ``sigma``: the FWHM along each image
        axis (2 or 3 values, affine units, the same convention), like
        nilearn's ``smooth_img`` with a vector.  The voxel graph gets a
        diagonal conductivity (``du/dt = div(D grad u)``, see
        :func:`resolve_fwhm_xyz` for the parametrisation); voxel domains only.
    to_fwhm : float, optional
        Instead of a bandwidth, smooth until the data's estimated smoothness
        (geometric mean FWHM of :func:`estimate_fwhm`) reaches ``to_fwhm``
        (affine units), like AFNI ``3dBlurToFWHM``: estimate, smooth the
        current result by ``sigma = TO_FWHM_DAMPING (F^2 - F_cur^2) / g``
        with ``g = 16 ln 2`` (the flat-space growth of FWHM^2 per unit
        sigma) for the first step and the growth measured in the previous
        step afterwards, re-estimate, and stop once the estimate is within
        ``TO_FWHM_RTOL / 2`` below the target (never more than
        ``TO_FWHM_RTOL`` = 5 % away), at most ``TO_FWHM_MAX_STEPS`` steps
        (exact method, one operator; by the semigroup the result is the
        smoothing at the total ``sigma``).  Data already as smooth as ``F``
        (within 5 %) are refused; an estimate that jumps more than 5 % past
        ``F`` or never reaches it raises
        :class:`~hksmooth.errors.ConvergenceError`.  The report holds the
        steps, the total ``sigma`` and the final estimate.
    mask : array_like or nibabel image, optional
        The domain (0/1 or boolean, the image's spatial grid and affine).
        Default: voxels finite in every volume and nonzero in at least one
        (with ``labels``: the labelled voxels).
    mask_threshold : float, optional
        Take ``mask > mask_threshold`` (for a probability or label map);
        without it the mask must be binary.
    bc : {'neumann', 'dirichlet'}
    n_eigs : int, optional
        Number of modes; default from ``sigma`` and ``tol``.  Too few for
        ``sigma`` (error bound ``exp(-sigma lambda_k)`` above ``tol``) is
        refused (:class:`~hksmooth.errors.TruncationError`) unless
        ``allow_truncation``.
    allow_truncation : bool
        Accept, by name, a spectral result whose error bound exceeds ``tol``;
        the bound is in the report (``error_estimate``) and in ``descrip``.
    tol : float
        Truncation weight ``exp(-sigma lambda_k)`` for the mode count
        (spectral) or bound on the relative error (exact).
    connectivity : int
        Voxel-graph connectivity (3D: 6, 18, 26; 2D: 4, 8).
    memory_budget : int, optional
        Bytes allowed for the eigenfunctions.
    method : {'auto', 'spectral', 'exact'}
        Spectral (eigenbasis, truncation weight ``tol``) or exact (Chebyshev
        action of ``expm(-sigma A^-1 C)``, error below ``tol``, no
        eigenvectors); ``'auto'`` picks spectral when few modes are needed
        (:func:`hksmooth.smoothing.choose_method`); both smooth the same
        discrete heat equation.
    lumped : bool or None
        Mass: ``None`` the domain's default (the voxel volume on the
        diagonal; the consistent P1 mass of a tet domain), ``True`` lumped,
        ``False`` consistent (tet domains).  The same for every method.
    dtype : {numpy.float64, numpy.float32}
        Arithmetic of the exact method (float32 is faster; its rounding bound
        is part of the reported error estimate).
    domain : {'voxel', 'tet'}
        ``'voxel'``: the voxel graph of the mask.  ``'tet'`` (3D only): a
        tetrahedral mesh of the mask (:meth:`hksmooth.Domain.from_mask_tetra`)
        whose boundary follows the mask's shape; the image is interpolated to
        the mesh vertices (trilinear, from the mask's voxels) and the result
        back to the mask's voxels (barycentric).
    edge_length : float, optional
        Target tet edge length in the affine's units (``domain='tet'``;
        default 1.5 voxel sizes).
    laplacian : {'monotone', 'fem'}, optional
        Operators of the tet mesh (``domain='tet'``): ``'monotone'``
        (default; the moment-matched non-negative weights with the lumped
        mass) or ``'fem'`` (the P1 FEM pair, which does not keep the maximum
        principle); see :meth:`hksmooth.Domain.from_tets`.
    mesh_cache : bool
        Read and write meshes in the on-disk cache (``domain='tet'``).
    basis_cache : bool
        Read and write the eigenbasis of the spectral method in the on-disk
        cache (see :func:`hksmooth.compute_eigenbasis`).
    cache_dir : str or Path, optional
        Cache directory for meshes and bases (default
        :func:`hksmooth.cache.resolve_cache_dir`: ``$HKSMOOTH_CACHE_DIR`` or
        ``~/.cache/hksmooth``).
    progress : callable, optional
        ``progress(done, total)`` called as volumes are smoothed.
    labels : array_like or nibabel image of int, optional
        Per-label smoothing (like AFNI ``3dBlurInMask -Mmask``): an integer
        label volume on the image grid (same spatial shape and affine);
        every nonzero label is smoothed as a domain of its own (nothing
        flows between labels; with Neumann each label's integral is
        conserved), all labels in one solve (see
        :meth:`hksmooth.Domain.from_mask`).  With ``mask`` the domain is
        the labelled voxels inside the mask.  Voxel domains only.
    nan : {'error', 'exclude'}
        NaN or Inf inside the mask (in any volume of a series): ``'error'``
        raises; ``'exclude'`` leaves those voxels out of the domain, so they
        become holes with the boundary condition on their faces (not zeros
        pulled into their neighbours); their output keeps the input (NaN
        stays NaN).  How many is recorded (``n_nonfinite_excluded``).  The
        default domain (no mask) never holds non-finite voxels.
    fwhm_convention : {'effective', 'continuum'}
        What ``fwhm`` and ``fwhm_xyz`` mean.  ``'effective'`` (default): the
        FWHM that a Gaussian of that FWHM gives in the flat interior, as the
        lag-1 estimator of :func:`estimate_fwhm` (AFNI's classic
        ``3dFWHMx``) measures it on smoothed white noise; the diffusion time
        is calibrated to the voxel grid and connectivity
        (:func:`hksmooth.fem.lattice.calibrate_diffusion`: on 2 mm voxels
        ``fwhm=6`` is ``sigma`` 3.84, not 3.25).  ``'continuum'``: ``sigma =
        FWHM^2 / (16 ln 2)`` on every grid (smooths less than asked on coarse
        grids: 5.40 mm at ``fwhm=6`` on 2 mm voxels).  Tet domains have no
        lattice calibration and use the continuum law.  The report records
        the request, the convention, the sigma per axis and the effective
        FWHM (:class:`SmoothingReport`, ``descrip``).
    output_dtype : {None, 'float32', 'float64'}
        Type of the output data.  ``None`` keeps the input's precision
        (:func:`output_dtype_for`): float64 for float64 input, float32 for
        float32, and for integers float32 only where every value is exactly
        a float32, else float64.

    Returns
    -------
    nibabel image, or list of them (one per bandwidth, in the order given) when ``sigma`` or ``fwhm`` is a sequence
        Same class, affine and header (qform/sform codes kept), data of the
        input's precision (``output_dtype``).  Outside the domain the data
        equal the input, bit for bit when the type is kept (NaN stays NaN).  The
        attribute ``hksmooth_report`` holds a :class:`SmoothingReport`,
        ``hksmooth_domain`` the :class:`~hksmooth.Domain`, and for a tet
        domain (whose points are not the image's voxels:
        :attr:`hksmooth.Domain.returns_point_values`) ``hksmooth_vertex_values``
        the smoothed values at the mesh vertices, shape ``(n_vertices, T)``.
    """
    img = _check_image(img)
    # ---- check: every option, before the data are read
    target = _check_request(sigma=sigma, fwhm=fwhm, fwhm_xyz=fwhm_xyz, to_fwhm=to_fwhm, method=method, n_eigs=n_eigs,
                            domain=domain, labels=labels, laplacian=laplacian, bc=bc, tol=tol, lumped=lumped,
                            fwhm_convention=fwhm_convention, nan=nan, output_dtype=output_dtype)
    # ---- read: the data, and the voxels of the domain
    data = np.asanyarray(img.dataobj)
    data4, spatial = _spatial_view(data)
    lab = None if labels is None else _label_volume(labels, spatial, img.affine)
    m, n_excluded, source = _domain_voxels(data4, img.affine, mask=mask, mask_threshold=mask_threshold, labels=lab,
                                           nan=nan)
    # ---- plan of to_fwhm: its first step, from the data's smoothness
    first = None
    if target is not None:
        first = _first_step(data4, m, img.affine, target)
        sigma, method = first[0], "exact"
    # ---- build the domain and plan the smoothing (ImageSmoother), then solve and write
    smoother = ImageSmoother(
        m, affine=img.affine, sigma=sigma, fwhm=fwhm, fwhm_xyz=fwhm_xyz, fwhm_convention=fwhm_convention, bc=bc,
        n_eigs=n_eigs, tol=tol,
        connectivity=connectivity, memory_budget=memory_budget, method=method, lumped=lumped, dtype=dtype,
        domain=domain, edge_length=edge_length, mesh_cache=mesh_cache, basis_cache=basis_cache, cache_dir=cache_dir,
        source=source, labels=lab, laplacian=laplacian, allow_truncation=allow_truncation, output_dtype=output_dtype,
    )
    if first is not None:
        return smoother._smooth_to_fwhm(img, data, data4, target, first[1], progress, n_excluded=n_excluded)
    return smoother._smooth_data(img, data, data4, progress, n_excluded=n_excluded)


def _check_image(img):
    import nibabel as nib

    if not isinstance(img, (nib.Nifti1Image, nib.Nifti2Image)):
        raise InputDataError(f"img must be a nibabel NIfTI image, got {type(img).__name__}")
    return img


def _check_request(*, sigma, fwhm, fwhm_xyz, to_fwhm, method, n_eigs, domain, labels, laplacian, bc, tol, lumped,
                   fwhm_convention, nan, output_dtype):
    """Check stage of :func:`smooth_image`: every option, before any data are read.

    Returns the ``to_fwhm`` target (a float), or None.  Raises
    :class:`~hksmooth.errors.InputDataError` for the first problem.
    """
    check_bandwidth(sigma, fwhm, fwhm_xyz, to_fwhm)
    target = None
    if to_fwhm is not None:
        target = float(check_sigma(to_fwhm, what="smooth_image (to_fwhm)"))
        check_fwhm_range(target, "to_fwhm")  # the steps square it
        if method == "spectral" or n_eigs is not None:
            raise InputDataError("to_fwhm smooths by steps with the exact method; leave method='auto' or 'exact'")
    elif fwhm_xyz is None:
        check_bandwidths(sigma, fwhm)
    _check_domain_options(domain, to_fwhm=to_fwhm, fwhm_xyz=fwhm_xyz, labels=labels, laplacian=laplacian)
    check_bc(bc), check_tol(tol), check_lumped(lumped), check_fwhm_convention(fwhm_convention)
    _check_options(method, n_eigs, domain)
    check_nan(nan)
    output_dtype_for(np.zeros(0), output_dtype)
    return target


def _check_domain_options(domain, *, to_fwhm=None, fwhm_xyz=None, labels=None, laplacian=None):
    """The options only one value of ``domain=`` takes (the voxel graph, or the tet mesh of the mask)."""
    if to_fwhm is not None:
        if domain != "voxel":
            raise InputDataError("to_fwhm estimates the smoothness per voxel axis; it needs domain='voxel'")
        if labels is not None:
            raise InputDataError("to_fwhm estimates the smoothness of one domain; it does not take labels")
    if fwhm_xyz is not None and domain != "voxel":
        raise InputDataError("fwhm_xyz (anisotropic smoothing) needs domain='voxel'")
    if labels is not None and domain != "voxel":
        raise InputDataError("labels need the voxel domain (domain='voxel')")
    if laplacian is not None and domain != "tet":
        raise InputDataError(f"laplacian={laplacian!r} chooses the operators of a tet mesh; it needs domain='tet'")


def _check_options(method, n_eigs, domain):
    check_method(method)
    if method == "exact" and n_eigs is not None:
        raise InputDataError("n_eigs applies to the spectral method only (the exact method uses no modes)")
    if domain not in ("voxel", "tet"):
        raise InputDataError(f"domain must be 'voxel' or 'tet', got {domain!r}")


def _domain_voxels(data4, affine, *, mask=None, mask_threshold=None, labels=None, nan="error"):
    """Read stage of :func:`smooth_image`: the voxels of the domain, ``(mask, n_excluded, source)``.

    Without ``mask`` and ``labels``: the finite nonzero voxels
    (:func:`image_domain_mask`; nothing is excluded from it).  Otherwise the
    mask (checked against the grid), its labelled voxels, or the labelled
    voxels, without the NaN/Inf voxels per ``nan`` (``n_excluded`` of them).
    ``labels`` is the label volume on the grid; ``source`` says what the
    domain is, for the log.
    """
    if mask is None and labels is None:
        m = image_domain_mask(data4)
        if not m.any():
            raise InputDataError("the image has no finite nonzero voxel to define a domain; give a mask")
        # non-finite voxels are outside the default domain by definition, not excluded from it
        return m, 0, "finite nonzero voxels of the image"
    if mask is None:
        m, source = labels != 0, "the labelled voxels"
        if not m.any():
            raise InputDataError("labels: no voxel has a nonzero label")
    else:
        m = _mask_array(mask, data4.shape[:-1], affine, threshold=mask_threshold)
        source = "the mask"
        if labels is not None:
            m = m & (labels != 0)
            source = "the labelled voxels of the mask"
            if not m.any():
                raise InputDataError("labels: no voxel of the mask has a nonzero label")
    m, n_excluded = _exclude_nonfinite(data4, m, nan, what=source)
    return m, n_excluded, source


def _check_inside(data4, m):
    inside = data4[m]
    if not np.all(np.isfinite(inside)):
        raise InputDataError(
            f"{int(np.sum(~np.isfinite(inside).all(axis=-1)))} voxels inside the mask are NaN or Inf; "
            "fix the data or exclude them from the mask (smooth_image(nan='exclude') does this per image)"
        )


def _mask_spatial_shape(shape) -> tuple:
    """Spatial shape of a mask array: ``(X, Y, 1)`` is 2D."""
    if len(shape) not in (2, 3):
        raise InputDataError(f"mask must be 2D or 3D, got shape {tuple(shape)}")
    return _spatial_shape(shape)


def _mask_on_grid(mask, affine=None, *, mask_threshold=None, labels=None):
    """Read stage of :class:`ImageSmoother`: ``(affine, mask, labels)`` of a mask image or array.

    The affine is the mask image's (``affine``, if given, must agree) or, for
    an array, ``affine`` (default the identity); the mask is checked on its
    grid (:func:`_mask_array`); ``labels`` (the label volume on that grid,
    or None) cut it to the labelled voxels.
    """
    import nibabel as nib

    if isinstance(mask, nib.spatialimages.SpatialImage):
        mask_affine = np.asarray(mask.affine, dtype=float)
        if affine is not None and not np.allclose(affine, mask_affine, atol=1e-4, rtol=1e-6):
            raise InputDataError("affine differs from the mask image's; give one of them")
        affine = mask_affine
        spatial = _mask_spatial_shape(mask.shape)
    else:
        spatial = _mask_spatial_shape(np.shape(mask))
        affine = np.eye(4) if affine is None else np.asarray(affine, dtype=float)
    m = _mask_array(mask, spatial, affine, threshold=mask_threshold)
    lab = None
    if labels is not None:
        lab = _label_volume(labels, spatial, affine)
        m = m & (lab != 0)  # an empty result is refused by Domain.from_mask
    return affine, m, lab


def _build_domain(mask, affine, domain: str = "voxel", *, connectivity: int = 6, labels=None, edge_length=None,
                  mesh_cache: bool = True, cache_dir=None, laplacian=None) -> Domain:
    """Build stage: the :class:`~hksmooth.Domain` of a mask, its voxel graph or (``domain='tet'``) a tet mesh.

    A problem with the mask's shape (:class:`~hksmooth.errors.DomainError`)
    is the input's: :class:`~hksmooth.errors.InputDataError`.
    """
    if domain == "tet" and mask.ndim != 3:
        raise InputDataError(f"domain='tet' needs a 3D image, this one is 2D {tuple(mask.shape)}; use domain='voxel'")
    try:
        if domain == "tet":
            return Domain.from_mask_tetra(mask, affine=affine, edge_length=edge_length, cache=mesh_cache,
                                          cache_dir=cache_dir,
                                          **({} if laplacian is None else {"laplacian": laplacian}))
        return Domain.from_mask(mask, affine=affine, connectivity=connectivity, labels=labels)
    except DomainError as exc:
        raise InputDataError(str(exc)) from None


def _plan(dom, sigmas, *, method, bc, lumped, tol, n_eigs, dtype, memory_budget, basis_cache, cache_dir,
          allow_truncation):
    """Plan stage: ``(HeatSmoother, reason)``, one plan for every bandwidth in ``sigmas``.

    With several bandwidths the method is chosen for all of them
    (:func:`hksmooth.smoothing.choose_method`) and the smoother is built for
    the smallest sigma (its eigenbasis is enough for the larger ones).
    ``reason`` says why the method ran.
    """
    reason = None
    if len(sigmas) > 1:
        method, reason = choose_method(
            dom, sigmas, tol=tol, n_eigs=n_eigs, method=method, bc=dom.effective_bc(bc),
            lumped=dom.resolve_lumped(lumped), cache=basis_cache, cache_dir=cache_dir,
        )
    smoother = HeatSmoother(
        dom, min(sigmas), method=method, bc=bc, lumped=lumped, tol=tol, n_eigs=n_eigs, dtype=dtype,
        memory_budget=memory_budget, cache=basis_cache, cache_dir=cache_dir, allow_truncation=allow_truncation,
    )
    return smoother, reason or smoother.reason


class ImageSmoother:
    """Heat-kernel smoothing of many images on one mask: the domain and its operator are built once.

    The domain of the mask (voxel graph or tet mesh), the choice of method
    and its eigenbasis or exact operator (:class:`hksmooth.smoothing.HeatSmoother`)
    are built on construction; :meth:`smooth` then smooths any image on the
    mask's grid (same spatial shape and affine) at the cost of one projection
    or one Chebyshev recurrence per volume.  :func:`smooth_image` is one
    ``ImageSmoother`` used once; :func:`hksmooth.smooth_cohort` sends one to
    every worker of a cluster.

    Parameters
    ----------
    mask : nibabel image or array_like
        The domain: 0/1 or boolean values (or any values with
        ``mask_threshold``), 2D, ``X x Y x 1`` or 3D.  A nibabel image gives
        the affine.
    affine : array_like, shape (4, 4), optional
        Voxel-to-world transform of an array mask (default: that of the mask
        image; the identity for an array).
    sigma, fwhm, fwhm_xyz, fwhm_convention, mask_threshold, bc, n_eigs, tol, connectivity, memory_budget, method,
    lumped, dtype, domain, edge_length, laplacian, mesh_cache, basis_cache, cache_dir, allow_truncation, output_dtype
        As in :func:`smooth_image`; with several bandwidths :meth:`smooth`
        returns a list of images (one domain and one plan for all of them,
        except several FWHMs on anisotropic voxels, whose calibrations need
        different conductivities: one smoother each).
    source : str
        What the mask is, for the log.
    labels : array_like or nibabel image of int, optional
        Per-label domains, as in :func:`smooth_image` (the domain is the
        labelled voxels of the mask).

    Attributes
    ----------
    mask : ndarray of bool
        The domain's voxels, the spatial shape of the images.
    sigma : float or tuple of float
        The bandwidth (a tuple when several were given); ``sigmas`` is
        always a tuple.
    bandwidths : tuple of Bandwidth
        What each bandwidth asked for and the diffusion that gives it
        (:meth:`hksmooth.Domain.bandwidth`).
    affine : ndarray, shape (4, 4)
    domain : Domain
    smoother : HeatSmoother
    """

    def __init__(self, mask, *, affine=None, sigma=None, fwhm=None, mask_threshold=None, bc: str = "neumann",
                 n_eigs=None, tol: float = 1e-6, connectivity: int = 6, memory_budget=None, method: str = "auto",
                 lumped=None, dtype=np.float64, domain: str = "voxel", edge_length=None, mesh_cache: bool = True,
                 basis_cache: bool = False, cache_dir=None, source: str = "the mask", fwhm_xyz=None, labels=None,
                 laplacian=None, fwhm_convention: str = "effective", allow_truncation: bool = False,
                 output_dtype=None):
        output_dtype_for(np.zeros(0), output_dtype)  # checked first
        self.output_dtype = output_dtype
        # ---- check: every option, before the mask is read
        if fwhm_xyz is None:
            name, values, scalar = check_bandwidths(sigma, fwhm)
        else:
            check_bandwidth(sigma, fwhm, fwhm_xyz, None)
            name, scalar = "fwhm", True
        _check_domain_options(domain, fwhm_xyz=fwhm_xyz, labels=labels, laplacian=laplacian)
        fwhm_convention = check_fwhm_convention(fwhm_convention)
        bc, tol, lumped = check_bc(bc), check_tol(tol), check_lumped(lumped)
        _check_options(method, n_eigs, domain)
        # ---- read: the mask on its grid (cut to the labelled voxels)
        self.affine, self.mask, lab = _mask_on_grid(mask, affine, mask_threshold=mask_threshold, labels=labels)
        self.fwhm_xyz = None
        if fwhm_xyz is not None:
            values = (check_fwhm_per_axis(fwhm_xyz, self.mask.ndim),)
            self.fwhm_xyz = tuple(float(f) for f in values[0])
        self.tol, self.domain_kind = tol, domain
        # ---- build the domain, and the bandwidths on its grid (an effective FWHM is calibrated to it, per axis)
        t0 = time.perf_counter()
        dom = _build_domain(self.mask, self.affine, domain, connectivity=connectivity, labels=lab,
                            edge_length=edge_length, mesh_cache=mesh_cache, cache_dir=cache_dir, laplacian=laplacian)
        planned = [domain_bandwidth(dom, convention=fwhm_convention, **{name: v}) for v in values]
        self.bandwidths = tuple(bw for _, bw in planned)
        self.sigmas = tuple(bw.sigma for bw in self.bandwidths)
        self.sigma = self.sigmas[0] if scalar else self.sigmas
        self._parts = ()
        if len({bw.conductivity for bw in self.bandwidths}) > 1:
            # several FWHMs on anisotropic voxels: each calibration has its own conductivity, so its own operator
            logger.info("%d FWHMs on anisotropic voxels need %d operators: one smoother each", len(values),
                        len(values))
            self._parts = tuple(ImageSmoother(
                self.mask, affine=self.affine, fwhm=v, fwhm_convention=fwhm_convention, bc=bc, n_eigs=n_eigs,
                tol=tol, connectivity=connectivity, memory_budget=memory_budget, method=method, lumped=lumped,
                dtype=dtype, basis_cache=basis_cache, cache_dir=cache_dir, source=source, labels=lab,
                allow_truncation=allow_truncation, output_dtype=output_dtype) for v in values)
            first = self._parts[0]
            self.domain, self.n_labels = first.domain, first.n_labels
            self.smoother, self.reason, self.timings = first.smoother, first.reason, dict(first.timings)
            return
        self.domain = dom = planned[0][0]
        self.timings = {"assembly": time.perf_counter() - t0}
        if logger.isEnabledFor(logging.INFO):  # counting the pieces is a graph search
            logger.info(
                "%s domain from %s: %d points, %d mask voxels in %d connected pieces",
                dom.description, source, dom.n_points, int(self.mask.sum()), dom.n_components,
            )
        self.n_labels = getattr(dom, "n_labels", None)
        # ---- plan: one method (and eigenbasis or recurrence) for every bandwidth
        self.smoother, self.reason = _plan(
            dom, self.sigmas, method=method, bc=bc, lumped=lumped, tol=tol, n_eigs=n_eigs, dtype=dtype,
            memory_budget=memory_budget, basis_cache=basis_cache, cache_dir=cache_dir,
            allow_truncation=allow_truncation,
        )
        logger.info("method %s (%s)", self.smoother.method, self.reason)
        self.timings.update(self.smoother.timings)

    @property
    def method(self) -> str:
        """``'spectral'`` or ``'exact'``."""
        return self.smoother.method

    @property
    def bc(self) -> str:
        """The boundary condition used (a closed domain has no Dirichlet boundary)."""
        return self.smoother.bc

    @property
    def lumped(self) -> bool:
        return self.smoother.lumped

    def check_grid(self, img):
        """Raise :class:`~hksmooth.errors.InputDataError` unless ``img`` lies on the mask's grid."""
        if _spatial_shape(img.shape) != tuple(self.mask.shape):
            raise InputDataError(
                f"image shape {tuple(img.shape)} does not match the mask's {tuple(self.mask.shape)}; "
                "resample the image onto the mask's grid"
            )
        if not np.allclose(img.affine, self.affine, atol=1e-4, rtol=1e-6):
            raise InputDataError(
                "image and mask have different affines (voxel-to-world transforms); "
                "resample the image onto the mask's grid"
            )

    def smooth(self, img, *, data=None, progress=None):
        """Smooth a NIfTI image on the mask's grid.

        Parameters
        ----------
        img : nibabel.Nifti1Image or Nifti2Image
            2D, 3D or 4D; its spatial shape and affine must be the mask's,
            and its data finite inside the mask (the domain is fixed; for a
            NaN policy per image use :func:`smooth_image` with ``nan``).
        data : ndarray, optional
            ``img``'s data when already read (as :func:`hksmooth.io.load_nifti`
            returns them), so that they are not read again.
        progress : callable, optional
            ``progress(done, total)`` called as volumes are smoothed.

        Returns
        -------
        nibabel image, or a list of them (several bandwidths)
            As :func:`smooth_image` returns.
        """
        img = _check_image(img)
        self.check_grid(img)
        data = np.asanyarray(img.dataobj) if data is None else np.asanyarray(data)
        if data.shape != tuple(img.shape):
            raise InputDataError(f"data of shape {data.shape} do not belong to an image of shape {tuple(img.shape)}")
        data4, _ = _spatial_view(data)
        _check_inside(data4, self.mask)
        return self._smooth_data(img, data, data4, progress)

    def _smooth_values(self, values):
        """Smooth ``(n_points, m)`` values at every bandwidth: ``(n_points, m, s)`` and its SmoothingInfo."""
        return self.smoother.smooth(values, sigmas=self.sigmas)

    def _smooth_data(self, img, data, data4, progress, n_excluded=0):
        """:meth:`smooth` on data already read and checked."""
        if self._parts:
            return [part._smooth_data(img, data, data4, progress, n_excluded=n_excluded) for part in self._parts]
        dom, smoother, n_sig = self.domain, self.smoother, len(self.sigmas)
        values = dom.from_volume(data4).reshape(dom.n_points, -1)  # (n_points, T)
        kept = output_dtype_for(data, self.output_dtype)  # outside the domain: the input, in its own precision
        outs = [np.array(data4, dtype=kept) for _ in range(n_sig)]
        point_values = [np.empty(values.shape) for _ in range(n_sig)] if dom.returns_point_values else None
        # ---- solve: every bandwidth, a chunk of volumes at a time, into outs (and point_values)
        t0 = time.perf_counter()
        infos = self._solve(values, outs, point_values, progress)
        timings = dict(self.timings, smoothing=time.perf_counter() - t0)
        if smoother.method != "spectral":
            timings["assembly_exact"] = smoother.exact.assembly_seconds
        info = _merge_chunks(infos, spectral=smoother.method == "spectral")
        # ---- write: an image per bandwidth, with its report
        results = []
        for k, sigma in enumerate(self.sigmas):
            report = self._report(
                replace(info, sigma=info.sigma[k: k + 1], error_estimate=info.error_estimate[k: k + 1]),
                sigma=sigma, method=info.method, n_volumes=values.shape[1], n_eigs=infos[-1].n_eigs,
                degree=info.degree, error_estimate=float(info.error_estimate[k]), timings=timings,
                reason=self.reason, n_labels=self.n_labels, fwhm_xyz=self.fwhm_xyz, bandwidth=self.bandwidths[k],
                n_nonfinite_excluded=int(n_excluded),
            )
            results.append(_result_image(img, outs[k].reshape(data.shape), report,
                                         None if point_values is None else point_values[k]))
        logger.info(
            "smoothed %d volume(s) at %d bandwidth(s): method %s, %s mass, %s, error <= %.2e; %s%s",
            values.shape[1],
            n_sig,
            info.method,
            results[0].hksmooth_report.mass,
            f"{infos[-1].n_eigs} modes" if info.method == "spectral" else f"Chebyshev degree {info.degree}",
            float(info.error_estimate.max()),
            ", ".join(f"{k} {v:.3f} s" for k, v in timings.items()),
            f"; {self.n_labels} labels" if self.n_labels is not None else "",
        )
        return results[0] if isinstance(self.sigma, float) else results

    def _solve(self, values, outs, point_values=None, progress=None) -> list:
        """Solve stage: smooth ``(n_points, T)`` values at every bandwidth, :func:`_volume_chunk` volumes at a time.

        Bandwidth ``k`` goes into ``outs[k]`` (the image's ``(..., T)``
        array) inside the mask and, where given, into ``point_values[k]``
        (``(n_points, T)``); ``progress(done, T)`` after each chunk.  Returns
        the chunks' :class:`~hksmooth.smoothing.SmoothingInfo`.
        """
        dom, m = self.domain, self.mask
        n_vol = values.shape[1]
        chunk = _volume_chunk(self.smoother.method, dom.n_points, n_vol, len(self.sigmas))
        infos = []
        for start in range(0, n_vol, chunk):
            stop = min(n_vol, start + chunk)
            smoothed, info = self._smooth_values(values[:, start:stop])
            infos.append(info)
            for k in range(len(self.sigmas)):
                if point_values is not None:
                    point_values[k][:, start:stop] = smoothed[:, :, k]
                _put_inside(outs[k], m, dom.to_mask_values(smoothed[:, :, k]), start)
            if progress is not None:
                progress(stop, n_vol)
        return infos

    def _report(self, info, **fields) -> SmoothingReport:
        """The :class:`SmoothingReport` of a run: what the domain and the plan fix, then the run's ``fields``."""
        dom, smoother = self.domain, self.smoother
        return SmoothingReport(
            bc=smoother.bc, n_voxels=int(self.mask.sum()), domain=self.domain_kind, n_points=dom.n_points,
            lumped=smoother.lumped, operator=dom.operator_name(smoother.lumped),
            monotone=dom.is_monotone(smoother.bc, lumped=smoother.lumped), tol=self.tol, smoothed_domain=dom,
            info=info, **fields,
        )

    def _smooth_to_fwhm(self, img, data, data4, target, start_fwhm, progress, n_excluded=0):
        """Smooth by exact steps until the estimated FWHM is within ``TO_FWHM_RTOL`` of ``target``."""
        dom = self.domain
        values = dom.from_volume(data4).reshape(dom.n_points, -1).astype(np.float64)
        n_vol = values.shape[1]
        current, total, err, degree = start_fwhm, 0.0, 0.0, 0
        step_sigma, steps, history = self.sigma, 0, [start_fwhm]
        t0 = time.perf_counter()
        while True:
            steps += 1
            step_err, step_degree, info = self._exact_step(values, step_sigma)
            degree = max(degree, step_degree)
            total += step_sigma
            err += step_err  # the heat operator is a contraction: the step errors add up at most
            previous, current = current, float(estimate_smoothness(dom, values, warn=False).fwhm_mean)
            history.append(current)
            logger.info("to_fwhm step %d: sigma %.4g (total %.4g), estimated FWHM %.4g (target %.4g)",
                        steps, step_sigma, total, current, target)
            if _to_fwhm_reached(target, history, total):
                break
            # the growth of FWHM^2 per unit sigma seen in the last step (16 ln 2 in flat space)
            rate = (current**2 - previous**2) / step_sigma
            if not rate > 0:
                rate = 16.0 * math.log(2.0)
            step_sigma = TO_FWHM_DAMPING * (target**2 - current**2) / rate
        timings = dict(self.timings, smoothing=time.perf_counter() - t0)
        if progress is not None:
            progress(n_vol, n_vol)
        out = np.array(data4, dtype=output_dtype_for(data, self.output_dtype))
        _put_inside(out, self.mask, dom.to_mask_values(values))
        reason = f"to_fwhm {target:g}: {steps} exact step(s) of one operator"
        report = self._report(
            replace(info, sigma=np.array([total]), error_estimate=np.array([err]), degree=degree, reason=reason,
                    elapsed=timings["smoothing"]),
            sigma=total, method="exact", n_volumes=n_vol, n_eigs=None, degree=degree, error_estimate=err,
            timings=timings, reason=reason, to_fwhm=target, to_fwhm_steps=steps, fwhm_estimate=current,
            n_nonfinite_excluded=int(n_excluded),
        )
        logger.info(
            "smoothed to FWHM %.4g (target %.4g, from %.4g) in %d step(s): total sigma %.6g (FWHM %.4g in flat "
            "space), error <= %.2e",
            current, target, start_fwhm, steps, total, float(sigma_to_fwhm(total)), err,
        )
        return _result_image(img, out.reshape(data.shape), report, values if dom.returns_point_values else None)

    def _exact_step(self, values, sigma):
        """One ``to_fwhm`` step: ``values`` (``(n_points, T)``) smoothed in place at ``sigma``, by chunks.

        Returns the step's error bound (the largest of the chunks'), its
        Chebyshev degree and the last chunk's SmoothingInfo.
        """
        n_vol = values.shape[1]
        chunk = _volume_chunk(self.smoother.method, self.domain.n_points, n_vol, 1)
        err, degree, info = 0.0, 0, None
        for start in range(0, n_vol, chunk):
            stop = min(n_vol, start + chunk)
            out, info = self.smoother.smooth(values[:, start:stop], sigmas=[sigma])
            values[:, start:stop] = out[..., 0]
            err = max(err, float(np.max(info.error_estimate)))
            degree = max(degree, int(info.degree))
        return err, degree, info


def _volume_chunk(method: str, n_points: int, n_volumes: int, n_sigmas: int) -> int:
    """Volumes smoothed at once: 32 for the exact method; the spectral one up to 2^27 values of all bandwidths."""
    if method == "spectral":
        return max(1, min(n_volumes, int(2**27 // max(1, n_points * n_sigmas))))
    return max(1, min(n_volumes, 32))


def _merge_chunks(infos, *, spectral: bool):
    """One :class:`~hksmooth.smoothing.SmoothingInfo` of a series smoothed in chunks of volumes.

    Every field of the first chunk's, with the largest error bound of each
    bandwidth over the chunks, the method (``'exact-mixed'`` where the
    chunks ran different ones), the largest Chebyshev degree (None for the
    spectral method), the summed time and the largest bound correction.
    """
    err = np.max(np.array([i.error_estimate for i in infos]), axis=0)  # per bandwidth, over the chunks
    methods = {i.method for i in infos}
    ran = methods.pop() if len(methods) == 1 else "exact-mixed"
    degree = None if spectral else max(int(i.degree) for i in infos)
    return replace(infos[0], method=ran, degree=degree, error_estimate=err,
                   elapsed=float(sum(i.elapsed for i in infos)),
                   bound_correction=float(max(i.bound_correction for i in infos)))


def _to_fwhm_reached(target: float, history, total: float) -> bool:
    """Whether ``to_fwhm`` stops after the estimates ``history`` (the data's first): within ``TO_FWHM_RTOL / 2``
    below the target (or above it), or within ``TO_FWHM_RTOL`` after :data:`TO_FWHM_MAX_STEPS` steps.

    Raises :class:`~hksmooth.errors.ConvergenceError` when the estimate
    jumped more than ``TO_FWHM_RTOL`` past the target, or stayed short of
    it after the last step.
    """
    current, steps = history[-1], len(history) - 1
    if current > (1.0 + TO_FWHM_RTOL) * target:
        raise ConvergenceError(
            f"to_fwhm {target:g}: the estimated FWHM jumped past the target to {current:.4g} after "
            f"{steps} step(s) (total sigma {total:.4g}); smooth with an explicit sigma or fwhm instead"
        )
    # aim at the inner half of the band: stop once within RTOL / 2 below (or above) the target
    if current >= (1.0 - 0.5 * TO_FWHM_RTOL) * target:
        return True
    if steps < TO_FWHM_MAX_STEPS:
        return False
    if current >= (1.0 - TO_FWHM_RTOL) * target:
        return True
    raise ConvergenceError(
        f"to_fwhm {target:g}: the estimated FWHM reached only {current:.4g} after {steps} steps "
        f"(total sigma {total:.4g}; estimates {', '.join(f'{h:.4g}' for h in history)})"
    )


def _result_image(img, data, report, point_values=None):
    """Write stage: the output image (``img``'s class, header and codes, ``data``) with its report and domain.

    ``hksmooth_report`` is the :class:`SmoothingReport`, ``hksmooth_domain``
    the domain smoothed in and, where given (a domain whose points are not
    the image's voxels, :attr:`hksmooth.Domain.returns_point_values`),
    ``hksmooth_vertex_values`` the smoothed values at its points.
    """
    result = _output_image(img, data, report)
    result.hksmooth_domain = report.smoothed_domain
    if point_values is not None:
        result.hksmooth_vertex_values = point_values
    return result


def _put_inside(out, m, inside, start: int = 0):
    """``out[m, start + j] = inside[:, j]`` for a ``(..., T)`` volume, volume by volume: NumPy's
    boolean index of the spatial axes alone is several times faster than one with a trailing axis."""
    for j in range(inside.shape[1]):
        out[..., start + j][m] = inside[:, j]


def _first_step(data4, mask, affine, target):
    """``(sigma, fwhm)``: the first ``to_fwhm`` step and the data's estimated FWHM; refuses smooth data."""
    try:
        dom = Domain.from_mask(mask, affine=affine)
    except DomainError as exc:
        raise InputDataError(str(exc)) from None
    start = float(estimate_smoothness(dom, data4[mask].reshape(dom.n_points, -1), warn=False).fwhm_mean)
    if start > target:
        raise InputDataError(
            f"the data are already smoother than to_fwhm {target:g}: their estimated FWHM is {start:.4g}; "
            "smoothing can only increase it"
        )
    if start >= (1.0 - TO_FWHM_RTOL) * target:
        raise InputDataError(
            f"the data's estimated FWHM {start:.4g} is already within {100 * TO_FWHM_RTOL:g}% of to_fwhm {target:g}; "
            "there is nothing to smooth"
        )
    logger.info("to_fwhm %g: the data's estimated FWHM is %.4g", target, start)
    return TO_FWHM_DAMPING * (target**2 - start**2) / (16.0 * math.log(2.0)), start


def image_bandwidths(img, *, sigma=None, fwhm=None, connectivity: int = 6, fwhm_convention: str = "effective",
                     domain: str = "voxel"):
    """The :class:`~hksmooth.bandwidth.Bandwidth` of each bandwidth on ``img``'s grid, as :func:`smooth_image` resolves it.

    Known before any data or mask is read (it depends on the grid's spacing
    and connectivity only): for output names and plans.  A tet domain has no
    lattice calibration (the continuum law).

    Returns
    -------
    list of Bandwidth
        One per value of ``sigma`` or ``fwhm``, in the order given.
    """
    name, values, _ = check_bandwidths(sigma, fwhm)
    spatial = _spatial_shape(img.shape)
    try:
        grid = Domain.from_mask(np.ones((2,) * len(spatial), bool), affine=img.affine, connectivity=connectivity)
    except DomainError as exc:
        raise InputDataError(str(exc)) from None
    convention = "continuum" if domain == "tet" else check_fwhm_convention(fwhm_convention)
    return [domain_bandwidth(grid, convention=convention, **{name: v})[1] for v in values]


def estimate_fwhm(img, *, mask=None, mask_threshold=None, detrend: str = "mean"):
    """Smoothness of an image inside a domain, per voxel axis, like AFNI ``3dFWHMx``.

    The FWHM along each image axis comes from the correlation of face
    neighbours of the residuals (:func:`hksmooth.estimate_smoothness`,
    :func:`hksmooth.effective_smoothness` with ``residuals=``, Gaussian
    autocorrelation assumed): for a 4D series each voxel's mean (or linear
    trend) over time is removed and the volumes are pooled; for a 3D image
    the mean inside the mask is removed.

    Parameters
    ----------
    img : nibabel.Nifti1Image or Nifti2Image
        2D, 3D or 4D.
    mask : array_like or nibabel image, optional
        The domain (0/1, the image's grid); default the finite nonzero voxels.
    mask_threshold : float, optional
        Take ``mask > mask_threshold``.
    detrend : {'mean', 'linear'}
        For a series: remove each voxel's mean, or its least-squares line in
        time (``3dFWHMx -detrend``; at least 3 volumes).

    Returns
    -------
    Smoothness
        ``fwhm`` per image axis ``i, j(, k)`` in affine units (mm),
        ``fwhm_mean`` their geometric mean, ``resels``, ``n_edges`` (face
        pairs) and ``n_points`` (voxels of the domain).
    """
    img = _check_image(img)
    data = np.asanyarray(img.dataobj)
    data4, spatial = _spatial_view(data)
    if mask is None:
        m = image_domain_mask(data4)
        if not m.any():
            raise InputDataError("the image has no finite nonzero voxel to define a domain; give a mask")
    else:
        m = _mask_array(mask, spatial, img.affine, threshold=mask_threshold)
        _check_inside(data4, m)
    try:
        dom = Domain.from_mask(m, affine=img.affine)
    except DomainError as exc:
        raise InputDataError(str(exc)) from None
    return estimate_smoothness(dom, data4[m].reshape(dom.n_points, -1), detrend=detrend)


def image_like(template, data, *, dtype=np.float32, descrip: str = ""):
    """A NIfTI image of ``template``'s class with new data: affine, header and codes kept.

    Parameters
    ----------
    template : nibabel.Nifti1Image or Nifti2Image
    data : ndarray
        Stored as ``dtype``; the scaling (``scl_slope``/``scl_inter``) is reset.
    dtype : numpy dtype
    descrip : str
        Text for the ``descrip`` field (cut to 79 ASCII characters).
    """
    header = template.header.copy()
    new = template.__class__(np.asarray(data).astype(dtype, copy=False), template.affine, header=header)
    new.set_data_dtype(dtype)
    qform, qcode = template.get_qform(coded=True)
    sform, scode = template.get_sform(coded=True)
    new.set_qform(template.get_qform(), code=int(qcode) if qform is not None else 0)
    new.set_sform(template.get_sform(), code=int(scode) if sform is not None else 0)
    new.header["scl_slope"] = np.nan
    new.header["scl_inter"] = np.nan
    new.header["descrip"] = descrip[:79].encode("ascii", "replace")
    return new


def _output_image(img, data, report):
    """A copy of ``img`` with new data (stored in their type), header and codes kept."""
    new = image_like(img, data, dtype=data.dtype, descrip=report.describe())
    new.hksmooth_report = report
    return new
