"""Heat-kernel smoothing of dense CIFTI-2 data: each brain structure on its own domain.

A dense CIFTI-2 file (HCP grayordinates) holds surface structures (the
vertices of CORTEX_LEFT / CORTEX_RIGHT that the file has: usually without
the medial wall) and volume structures (subcortical voxel sets on one
volume grid).  :func:`smooth_cifti` smooths

* each surface structure on its mesh, restricted to the vertices the file
  has: an ROI, through :func:`hksmooth.smooth_surface` (the same code path
  as ``hksmooth surface --roi``), so the border of the ROI (the medial wall's
  edge) is insulated under Neumann conditions;
* each volume structure in its own voxel mask (from the brain model's voxel
  indices, the volume shape and affine of the header), a voxel-graph domain.

Nothing crosses between structures, even where two volume structures touch.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .domains.surface import DEFAULT_LAPLACIAN
from .domains import Domain
from .errors import InputDataError
from .bandwidth import domain_bandwidth, resolve_sigma
from .io.cifti import cifti_like
from .smoothing import SmoothingInfo, heat_kernel_smooth
from .surface import smooth_surface
from .validation import check_fwhm_convention, check_nan

__all__ = ["smooth_cifti", "StructureSmoothing", "cifti_structure_name"]

logger = logging.getLogger(__name__)

_SIDES = {"left": "CIFTI_STRUCTURE_CORTEX_LEFT", "right": "CIFTI_STRUCTURE_CORTEX_RIGHT"}


@dataclass(frozen=True)
class StructureSmoothing:
    """How one brain structure of a CIFTI file was smoothed.

    Attributes
    ----------
    name : str
        CIFTI structure name, e.g. ``'CIFTI_STRUCTURE_CORTEX_LEFT'``.
    model : str
        ``'surface'`` or ``'volume'``.
    n_grayordinates : int
        Columns of the file in this structure.
    n_smoothed : int
        Of them, those smoothed (a surface vertex on no triangle of the
        file's vertices keeps its value; an unsmoothed structure has 0).
    info : SmoothingInfo or None
        Method, mass, boundary condition and error estimate; None for a
        structure left unsmoothed.
    """

    name: str
    model: str
    n_grayordinates: int
    n_smoothed: int
    info: SmoothingInfo | None


def cifti_structure_name(name: str) -> str:
    """The CIFTI structure name of ``name``: ``'left'`` / ``'right'`` are the cortices, else nibabel's
    spellings (``'CORTEX_LEFT'``, ``'CortexLeft'``, ``'thalamus_left'``, ``'CIFTI_STRUCTURE_...'``)."""
    from nibabel.cifti2 import BrainModelAxis

    key = str(name).strip()
    if key.lower() in _SIDES:
        return _SIDES[key.lower()]
    try:
        return BrainModelAxis.to_cifti_brain_structure_name(key)
    except (ValueError, IndexError):
        raise InputDataError(f"{name!r} is not a CIFTI brain structure name (e.g. CORTEX_LEFT, THALAMUS_RIGHT)") from None


def _surface_domain(name, mesh, n_vertices, laplacian):
    if isinstance(mesh, Domain):
        domain = mesh
    else:
        try:
            vertices, faces = mesh
        except (TypeError, ValueError):
            raise InputDataError(f"surfaces[{name!r}] must be a Domain or a (vertices, faces) pair") from None
        domain = Domain.from_mesh(vertices, faces, laplacian=laplacian)
    if domain.n_points != n_vertices:
        raise InputDataError(
            f"{name}: the mesh has {domain.n_points} vertices, the CIFTI file's surface has {n_vertices}; "
            "give the mesh of the same resolution (e.g. 32k_fs_LR for HCP grayordinates)"
        )
    return domain


def _voxel_box(ijk, affine):
    """A boolean mask of the voxels ``ijk`` in their bounding box (one empty voxel of margin) and its affine.

    The margin keeps every axis at least 3 voxels long, so a flat structure
    is still a 3D mask; the voxel graph depends only on the mask and the
    spacing, so the box gives the same domain as the whole volume grid.
    """
    lo = ijk.min(axis=0) - 1
    local = ijk - lo
    mask = np.zeros(tuple(local.max(axis=0) + 2), dtype=bool)
    mask[tuple(local.T)] = True
    shift = np.eye(4)
    shift[:3, 3] = lo
    return mask, local, np.asarray(affine, dtype=float) @ shift


def _smooth_volume_structures(volume_structures, data, affine, sigma, *, connectivity, bandwidth=None, **options):
    """Every volume structure in one voxel domain cut into labels (one label per structure:
    a block-diagonal operator, one solve, nothing crosses between touching structures).

    Returns ``{name: (values (grayordinates, maps), SmoothingInfo, grayordinates smoothed)}``.
    """
    if not volume_structures:
        return {}
    ijk = [np.asarray(sub.voxel, dtype=np.int64) for _, _, sub in volume_structures]
    mask, local, box_affine = _voxel_box(np.concatenate(ijk), affine)
    labels = np.zeros(mask.shape, dtype=np.int32)
    volume = np.zeros(mask.shape + (data.shape[0],))
    start, finite = 0, []
    for k, ((_, slc, _), vox) in enumerate(zip(volume_structures, ijk), start=1):
        where = tuple(local[start : start + len(vox)].T)
        if np.any(labels[where]):
            raise InputDataError("two volume structures of the CIFTI file share a voxel")
        # non-finite grayordinates (nan='exclude'; 'error' refused them already) are not in the domain
        finite.append(np.isfinite(data[:, slc]).all(axis=0))
        labels[where] = np.where(finite[-1], k, 0)
        volume[where] = data[:, slc].T
        start += len(vox)
    n_bad = int(np.count_nonzero(mask & (labels == 0)))
    if n_bad:
        logger.warning("nan='exclude': %d NaN/Inf voxels of the volume structures left out of the domain", n_bad)
    mask = labels > 0
    domain = Domain.from_mask(mask, affine=box_affine, connectivity=connectivity, labels=labels)
    if bandwidth is not None:  # a FWHM calibrated to the voxel grid (a conductivity on anisotropic voxels)
        domain, bw = domain_bandwidth(domain, **bandwidth)
        sigma = bw.sigma
    smoothed, info = heat_kernel_smooth(domain.from_volume(volume), domain, sigma, return_info=True, **options)
    volume[mask] = domain.to_mask_values(smoothed)
    out, start = {}, 0
    for (name, _, _), vox, ok in zip(volume_structures, ijk, finite):
        out[name] = (volume[tuple(local[start : start + len(vox)].T)], info, int(np.count_nonzero(ok)))
        start += len(vox)
    logger.info("%d volume structures smoothed in one voxel domain of %d labels (%d voxels)",
                len(volume_structures), len(volume_structures), domain.n_points)
    return out


def smooth_cifti(img, surfaces=None, sigma=None, *, fwhm=None, unsmoothed=(), method: str = "auto",
                 bc: str = "neumann", lumped=None, tol: float = 1e-6, n_eigs=None, laplacian: str = DEFAULT_LAPLACIAN,
                 connectivity: int = 6, nan: str = "error", return_info: bool = False,
                 fwhm_convention: str = "effective", allow_truncation: bool = False):
    """Heat-kernel smoothing of a dense CIFTI-2 image, each brain structure on its own domain.

    Parameters
    ----------
    img : nibabel.cifti2.Cifti2Image
        Dense scalar or series data (``.dscalar.nii``, ``.dtseries.nii``:
        maps x grayordinates, see :func:`hksmooth.io.cifti.load_cifti`), finite in
        every structure that is smoothed.
    surfaces : dict, optional
        Structure name -> mesh, for every surface structure of the file:
        a :class:`~hksmooth.SurfaceDomain` or a ``(vertices, faces)`` pair
        with as many vertices as the file's surface (``'left'`` / ``'right'``
        stand for CORTEX_LEFT / CORTEX_RIGHT; see
        :func:`cifti_structure_name`).  Each surface is smoothed on the
        vertices the file has (:func:`hksmooth.smooth_surface` with that
        ROI): the medial wall, absent from the file, is outside the domain
        and its border is a boundary (insulated under Neumann conditions).
    sigma : float, optional
        Bandwidth, diffusion time in mm^2 (the mesh units and the volume
        affine's units squared).
    fwhm : float, optional
        Bandwidth as a full width at half maximum: on the volume structures
        the effective FWHM calibrated to their voxel grid (``fwhm_convention``,
        as in :func:`hksmooth.smooth_image`), on the surfaces the continuum
        law ``4 sqrt(sigma ln 2)``.
    fwhm_convention : {'effective', 'continuum'}
        What ``fwhm`` means on the volume structures.
    unsmoothed : iterable of str
        Structures copied unchanged (a surface without a mesh must be listed
        here, else it is an error).
    method, bc, lumped, tol, n_eigs, allow_truncation
        As in :func:`hksmooth.heat_kernel_smooth`, for every structure.
    laplacian : {'robust', 'cotan', 'belkin'}
        Operators of the surfaces given as ``(vertices, faces)`` (default
        ``'robust'``, the monotone intrinsic-Delaunay pair; see
        :meth:`hksmooth.Domain.from_mesh`).
    connectivity : {6, 18, 26}
        Voxel neighbours of the volume structures.
    nan : {'error', 'exclude'}
        NaN or Inf in a smoothed structure: an error, or (``'exclude'``) the
        grayordinates non-finite in any map are left out of their structure's
        domain (holes with the boundary condition, as
        ``smooth_image(nan='exclude')`` and ``smooth_surface(nan='exclude')``)
        and stay as they are in the output.
    return_info : bool
        Also return one :class:`StructureSmoothing` per structure.

    Returns
    -------
    nibabel.cifti2.Cifti2Image
        float32 data; the same header (axes: maps and brain models) and the
        NIfTI header's intent.
    infos : tuple of StructureSmoothing
        Only with ``return_info=True``, in the file's order of structures.

    Notes
    -----
    Each volume structure is its own piece of one voxel graph cut into labels
    (:meth:`hksmooth.Domain.from_mask` with ``labels``: a Neumann or Dirichlet
    boundary around each structure), so values never pass from one structure
    into a touching one; all of them are smoothed by one solve.
    """
    from nibabel import cifti2

    sigma = resolve_sigma(sigma, fwhm)
    if not isinstance(img, cifti2.Cifti2Image):
        raise InputDataError(f"img must be a nibabel Cifti2Image, got {type(img).__name__}")
    models = img.header.get_axis(1)
    if not isinstance(models, cifti2.BrainModelAxis):
        raise InputDataError("the CIFTI image has no brain-model axis along its columns (a dense file is needed)")
    given = {}
    for key, mesh in (surfaces or {}).items():
        name = cifti_structure_name(key)
        if name in given:
            raise InputDataError(f"two meshes for {name}")
        given[name] = mesh
    skip = {cifti_structure_name(s) for s in unsmoothed}
    structures = list(models.iter_structures())
    names = {name for name, _, _ in structures}
    for name in sorted((set(given) | skip) - names):
        raise InputDataError(f"{name} is not a structure of this CIFTI file (it has {', '.join(sorted(names))})")
    surface_names = [name for name, _, sub in structures if sub.surface_mask.all()]
    for name in surface_names:
        if name not in given and name not in skip:
            raise InputDataError(
                f"no mesh for the surface structure {name}: give its surface, or leave it unsmoothed"
            )
    for name in given:
        if name not in surface_names:
            raise InputDataError(f"{name} is a volume structure: it is smoothed in its voxels, not on a mesh")
    data = np.asarray(img.get_fdata(dtype=np.float64))  # (maps, grayordinates)
    # every check before any work: domains, then finiteness of what is smoothed
    domains = {name: _surface_domain(name, given[name], int(models.nvertices[name]), laplacian) for name in given}
    check_nan(nan)
    for name, slc, _ in structures:
        if nan == "error" and name not in skip and not np.isfinite(data[:, slc]).all():
            bad = int(np.flatnonzero(~np.isfinite(data[:, slc]).all(axis=0))[0])
            raise InputDataError(
                f"{name}: NaN or Inf values (first: grayordinate {bad} of the structure); leave them out of the "
                "domain with nan='exclude' (command line: --nan exclude)"
            )
    out = data.copy()
    volume_smoothed = _smooth_volume_structures(
        [(name, slc, sub) for name, slc, sub in structures if name not in skip and name not in surface_names],
        data, models.affine, sigma, method=method, bc=bc, lumped=lumped, tol=tol, n_eigs=n_eigs,
        connectivity=connectivity, allow_truncation=allow_truncation, bandwidth={"sigma": sigma} if fwhm is None
        else {"fwhm": fwhm, "convention": check_fwhm_convention(fwhm_convention)},
    )
    infos = []
    for name, slc, sub in structures:
        n_cols = slc.stop - slc.start if slc.stop is not None else len(models) - slc.start
        values = data[:, slc].T  # (grayordinates of the structure, maps)
        if name in skip:
            logger.info("%s: %d grayordinates left unsmoothed", name, n_cols)
            infos.append(StructureSmoothing(name, "surface" if name in surface_names else "volume", n_cols, 0, None))
            continue
        if name in domains:
            vertex = np.asarray(sub.vertex, dtype=np.int64)
            domain = domains[name]
            full = np.zeros((domain.n_points, values.shape[1]))
            full[vertex] = values
            result, sinfo = smooth_surface(full, domain, sigma, roi=vertex, nan=nan, method=method, bc=bc,
                                           lumped=lumped, tol=tol, n_eigs=n_eigs, return_info=True,
                                           allow_truncation=allow_truncation)
            out[:, slc] = result[vertex].T
            infos.append(StructureSmoothing(name, "surface", n_cols, sinfo.n_smoothed, sinfo.smoothing))
        else:
            smoothed, info, n_ok = volume_smoothed[name]  # n_ok: nan='exclude' left the rest out
            out[:, slc] = smoothed.T
            infos.append(StructureSmoothing(name, "volume", n_cols, n_ok, info))
        logger.info("%s: %d grayordinates smoothed (%s)", name, infos[-1].n_smoothed, infos[-1].info.method)
    result = cifti_like(img, out)
    return (result, tuple(infos)) if return_info else result
