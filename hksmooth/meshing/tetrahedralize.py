"""Tetrahedral meshes of binary masks: marching cubes, then pytetwild in a child process.

Arrays in, arrays out: this module knows no Domain (the tet domain class
builds on it).

Pipeline (:func:`tetrahedralize_mask`):

1. The mask is split into its 26-connected pieces; each piece is cropped,
   padded by one voxel and meshed on its own.  fTetWild meshes the whole
   bounding box of its input before filtering, so meshing the pieces of a
   sparse mask (a vessel tree) separately is an order of magnitude faster
   than meshing them together, and it keeps the pieces apart.
2. ``skimage.measure.marching_cubes`` extracts the boundary at level 0.5 in
   voxel-index coordinates; the surface is smoothed lightly (10 steps of
   Taubin lambda/mu smoothing, each vertex kept within a quarter voxel of
   its marching-cubes position; skipped for a piece whose volume it would
   change by more than 10%) and mapped to world coordinates with the image
   affine (spacing, rotation and shear included).
3. ``pytetwild.tetrahedralize`` fills each surface: ``edge_length`` (physical
   units) is passed as ``edge_length_abs`` and ``envelope`` (physical units,
   the largest distance of the mesh boundary from the surface) as
   ``epsilon = envelope / bounding-box diagonal``; both are capped on small
   pieces (half and an eighth of the piece's smallest extent).  pytetwild
   runs in a child process (:func:`_run_isolated`): fTetWild can abort the
   process on some thin inputs, which then becomes a :class:`DomainError`
   after one retry with a thinner envelope.
4. Every tet is oriented positively (pytetwild's default ordering has
   negative signed volumes), unreferenced vertices are dropped, and the mesh
   is checked: no inverted or zero-volume tet, every piece keeps the volume
   of its surface (25%), at least one interior vertex.  The dihedral-angle
   range is reported (:class:`~hksmooth.tetfem.TetQuality`).

Meshing is the slow step, so meshes are cached on disk (:func:`resolve_cache_dir`),
keyed by a SHA-256 hash of the mask, the affine and the meshing options.
pytetwild is not deterministic from run to run: two meshes of one mask differ
in their vertex and tet counts, never in their invariants (volume, spectrum,
orientation, quality).

Transfer between the image grid and the mesh: :mod:`hksmooth.meshing.transfer`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..fem import tetfem
from ..io.cache import CACHE_ENV, cache_path, content_key, read_entry, resolve_cache_dir, write_entry
from ..errors import DomainError, InputDataError

__all__ = [
    "MeshingOptions",
    "TetMesh",
    "resolve_cache_dir",
    "check_mask",
    "check_affine",
    "meshing_options",
    "mask_surface",
    "tetrahedralize_mask",
    "CACHE_ENV",
]

logger = logging.getLogger(__name__)

#: bump when the meshing pipeline changes what it produces
CACHE_FORMAT = 1
#: default target edge length, in units of the mean voxel size
DEFAULT_EDGE_FACTOR = 1.5
#: default envelope, in units of the smallest voxel size
DEFAULT_ENVELOPE_FACTOR = 0.25
#: largest move of a surface vertex by the smoothing, in voxels per axis
SMOOTH_MAX_SHIFT = 0.25
#: smoothing that changes a piece's volume more than this is not applied
SMOOTH_VOLUME_RTOL = 0.1
#: in-process pytetwild runs one at a time (it changes the working directory)
_LOCK = threading.Lock()
#: a piece's mesh may differ from its surface's enclosed volume by this much
VOLUME_RTOL = 0.25


# ------------------------------------------------------------------ options
@dataclass(frozen=True)
class MeshingOptions:
    """Controls of the mask-to-tets pipeline (all lengths physical).

    Attributes
    ----------
    edge_length : float
        Target tet edge length (length).  Pieces smaller than twice it are
        meshed with half their smallest extent instead.
    envelope : float
        Largest distance of the mesh boundary from the marching-cubes surface
        (length).
    smooth_iterations : int
        Constrained Taubin smoothing steps of the surface before meshing
        (0: none; see :func:`mask_surface`).
    stop_energy : float
        pytetwild's AMIPS energy at which optimisation stops (lower: better
        tets, slower).
    optimize : bool
        Let pytetwild improve the tets.
    """

    edge_length: float
    envelope: float
    smooth_iterations: int = 10
    stop_energy: float = 10.0
    optimize: bool = True

    def key(self) -> dict:
        return {
            "edge_length": float(self.edge_length),
            "envelope": float(self.envelope),
            "smooth_iterations": int(self.smooth_iterations),
            "stop_energy": float(self.stop_energy),
            "optimize": bool(self.optimize),
        }


@dataclass(frozen=True, eq=False)
class TetMesh:
    """A checked, positively oriented tet mesh of a mask.

    Attributes
    ----------
    vertices : ndarray, shape (n, 3)
        World coordinates (the affine's units).
    tets : ndarray of int64, shape (m, 4)
    pieces : ndarray of int, shape (m,)
        Mask piece (26-connected component, 0-based) of every tet.
    surface_volume : float
        Volume enclosed by the marching-cubes surfaces (length^3).
    quality : TetQuality
    options : MeshingOptions
    from_cache : bool
    seconds : float
        Meshing (or cache-reading) time.
    """

    vertices: np.ndarray
    tets: np.ndarray
    pieces: np.ndarray
    surface_volume: float
    quality: tetfem.TetQuality
    options: MeshingOptions
    from_cache: bool = False
    seconds: float = 0.0


# ------------------------------------------------------------------- cache
def _pytetwild_version() -> str:
    try:
        from importlib.metadata import version

        return version("pytetwild")
    except Exception:  # pragma: no cover - metadata missing
        return "unknown"


def _cache_key(mask: np.ndarray, affine: np.ndarray, options: MeshingOptions) -> str:
    meta = {"format": CACHE_FORMAT, "pytetwild": _pytetwild_version(), "shape": list(mask.shape), **options.key()}
    return content_key(
        meta, np.ascontiguousarray(affine, dtype="<f8"), np.packbits(np.ascontiguousarray(mask, dtype=bool))
    )


def _cache_path(directory: Path, key: str) -> Path:
    return cache_path(directory, "tetra", key)


def _cache_read(path: Path, key: str):
    z = read_entry(path, key, "mesh cache")
    if z is None:
        return None
    try:
        vertices = np.asarray(z["vertices"], dtype=float)
        tets = np.asarray(z["tets"], dtype=np.int64)
        pieces = np.asarray(z["pieces"], dtype=np.int64)
        surface_volume = float(z["surface_volume"])
        if vertices.ndim != 2 or vertices.shape[1] != 3 or tets.ndim != 2 or tets.shape[1] != 4 or len(pieces) != len(tets):
            raise ValueError("bad array shapes")
    except Exception as exc:
        logger.warning("ignoring unreadable mesh cache file %s (%s); meshing again", path, exc)
        return None
    return vertices, tets, pieces, surface_volume


def _cache_write(path: Path, key: str, mesh: "TetMesh"):
    write_entry(
        path,
        key,
        "mesh cache",
        vertices=mesh.vertices,
        tets=mesh.tets,
        pieces=mesh.pieces,
        surface_volume=np.array(mesh.surface_volume),
    )


# ------------------------------------------------------------------ inputs
def check_mask(mask) -> np.ndarray:
    m = np.asarray(mask)
    if m.dtype != bool:
        if not np.issubdtype(m.dtype, np.number) or m.dtype.kind == "c":
            raise DomainError(f"mask must be boolean or 0/1 numbers, got dtype {m.dtype}")
        values = np.unique(m)
        if not np.all(np.isin(values, (0, 1))):
            raise DomainError(
                "mask is not binary: it holds values other than 0 and 1; threshold it first"
            )
        m = m.astype(bool)
    if m.ndim != 3 or min(m.shape) < 1:
        raise DomainError(f"a tetrahedral domain needs a 3D mask, got shape {m.shape}")
    if m.shape[2] == 1:
        raise DomainError(
            f"a tetrahedral domain needs a 3D mask, got a single slice {m.shape}; use the voxel domain"
        )
    if not m.any():
        raise DomainError("the mask is empty: no voxel is inside the domain")
    return m


def check_affine(affine, spacing) -> np.ndarray:
    if affine is not None:
        A = np.asarray(affine, dtype=float)
        if A.shape != (4, 4) or not np.all(np.isfinite(A)):
            raise DomainError(f"affine must be a finite 4x4 matrix, got shape {A.shape}")
        if spacing is not None:
            raise DomainError("give affine or spacing, not both (the affine holds the spacing)")
    else:
        A = np.eye(4)
        if spacing is not None:
            s = np.asarray(spacing, dtype=float).ravel()
            if s.size == 1:
                s = np.repeat(s, 3)
            if s.size != 3 or not np.all(np.isfinite(s)) or np.any(s <= 0):
                raise DomainError(f"spacing must be 3 positive numbers, got {s.tolist()}")
            A[:3, :3] = np.diag(s)
    if abs(np.linalg.det(A[:3, :3])) <= 1e-12 * max(np.abs(A[:3, :3]).max(), 1e-300) ** 3:
        raise DomainError("the affine is singular: voxels have zero volume")
    return A


def _positive(name, value):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputDataError(f"{name} must be a positive number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise InputDataError(f"{name} must be a positive finite number, got {value!r}")
    return v


def meshing_options(
    affine, *, edge_length=None, envelope=None, smooth_iterations=10, stop_energy=10.0, optimize=True
) -> MeshingOptions:
    """Resolve defaults against the voxel size of ``affine``.

    ``edge_length`` defaults to 1.5 times the mean voxel size, ``envelope`` to
    a quarter of the smallest voxel size.
    """
    spacing = np.linalg.norm(np.asarray(affine, dtype=float)[:3, :3], axis=0)
    if edge_length is None:
        edge_length = DEFAULT_EDGE_FACTOR * float(spacing.mean())
    if envelope is None:
        envelope = DEFAULT_ENVELOPE_FACTOR * float(spacing.min())
    if isinstance(smooth_iterations, bool) or int(smooth_iterations) != smooth_iterations or smooth_iterations < 0:
        raise InputDataError(f"smooth_iterations must be a non-negative integer, got {smooth_iterations!r}")
    return MeshingOptions(
        edge_length=_positive("edge_length", edge_length),
        envelope=_positive("envelope", envelope),
        smooth_iterations=int(smooth_iterations),
        stop_energy=_positive("stop_energy", stop_energy),
        optimize=bool(optimize),
    )


# ---------------------------------------------------------------- surfaces
def _taubin(vertices, faces, iterations, lam=0.5, mu=-0.53, max_shift=SMOOTH_MAX_SHIFT):
    """Constrained Taubin lambda/mu smoothing of a marching-cubes surface (voxel-index coordinates).

    Uniform weights; every vertex stays within ``max_shift`` voxels (per axis)
    of its marching-cubes position, so the surface keeps separating the
    mask's voxel centres from the outside ones and thin structures (a
    one-voxel vessel) cannot collapse.
    """
    n = len(vertices)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    W = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)).tocsr()
    W.data[:] = 1.0
    P = sp.diags(1.0 / np.asarray(W.sum(axis=1)).ravel()) @ W
    v = vertices.copy()
    lo, hi = vertices - max_shift, vertices + max_shift
    for _ in range(iterations):
        v = v + lam * (P @ v - v)
        v = v + mu * (P @ v - v)
        np.clip(v, lo, hi, out=v)
    return v


def _enclosed_volume(vertices, faces) -> float:
    x = vertices[faces]
    return float(np.einsum("ij,ij->i", x[:, 0], np.cross(x[:, 1], x[:, 2])).sum() / 6.0)


def mask_surface(mask, affine=None, *, smooth_iterations: int = 0):
    """Closed boundary surface of a mask by marching cubes, in world coordinates.

    Parameters
    ----------
    mask : ndarray of bool, 3D
    affine : ndarray (4, 4), optional
        Voxel-to-world transform (default: identity).
    smooth_iterations : int
        Constrained Taubin smoothing steps (every vertex stays within a
        quarter voxel of its marching-cubes position).  Where smoothing would
        change the enclosed volume by more than 10% (structures one or two
        voxels thick) the unsmoothed surface is returned.

    Returns
    -------
    vertices : ndarray, shape (n, 3)
        World coordinates.
    faces : ndarray of int64, shape (f, 3)
        Oriented outwards (positive enclosed volume).
    """
    from skimage.measure import marching_cubes

    m = np.asarray(mask, dtype=bool)
    A = np.eye(4) if affine is None else np.asarray(affine, dtype=float)
    padded = np.pad(m, 1).astype(np.float32)
    verts, faces, _, _ = marching_cubes(padded, level=0.5, allow_degenerate=False)
    verts = verts.astype(float) - 1.0  # back to the mask's voxel indices
    faces = faces.astype(np.int64)
    if smooth_iterations:
        smoothed = _taubin(verts, faces, smooth_iterations)
        before, after = _enclosed_volume(verts, faces), _enclosed_volume(smoothed, faces)
        if abs(after - before) <= SMOOTH_VOLUME_RTOL * abs(before):
            verts = smoothed
        else:
            logger.debug("surface smoothing would change the volume by %.0f%%: not smoothed", 100 * (after / before - 1))
    world = verts @ A[:3, :3].T + A[:3, 3]
    if _enclosed_volume(world, faces) < 0:
        faces = faces[:, ::-1].copy()
    return world, faces


# ----------------------------------------------------------------- meshing
def _import_pytetwild():
    try:
        import pytetwild
    except ImportError:  # pragma: no cover - a declared dependency
        raise ImportError("tetrahedral domains need pytetwild: pip install pytetwild") from None
    return pytetwild


@contextlib.contextmanager
def _working_directory(path):
    old = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(old)


def _checked_output(V, T, what):
    V = np.asarray(V, dtype=float)
    T = np.asarray(T, dtype=np.int64)
    if T.ndim != 2 or T.shape[1] != 4 or V.ndim != 2 or V.shape[1] != 3:
        raise DomainError(f"pytetwild returned arrays of unexpected shapes {V.shape}, {T.shape} for {what}")
    return V, T


def _run_in_process(jobs, options, num_threads):
    """pytetwild in this process, one job after the other.

    fTetWild writes ``__tracked_surface.stl`` into the working directory, so
    it runs in a private temporary one (process-wide: hence the lock).
    """
    pytetwild = _import_pytetwild()
    results = []
    with _LOCK, tempfile.TemporaryDirectory(prefix="hksmooth-tetwild-") as tmp, _working_directory(tmp):
        for job in jobs:
            try:
                V, T = pytetwild.tetrahedralize(
                    np.ascontiguousarray(job.vertices, dtype=np.float64),
                    np.ascontiguousarray(job.faces, dtype=np.int32),
                    edge_length_abs=float(job.edge_length),
                    epsilon=float(job.epsilon),
                    optimize=options.optimize,
                    stop_energy=options.stop_energy,
                    num_threads=int(num_threads),
                    quiet=True,
                )
            except Exception as exc:
                raise DomainError(
                    f"pytetwild failed to tetrahedralize {job.what} ({type(exc).__name__}: {exc})"
                ) from None
            results.append(_checked_output(V, T, job.what))
    return results


#: the isolated worker script (run by path, so the package is not imported)
WORKER = Path(__file__).with_name("worker.py")


def _worker_command(jobdir) -> list:
    return [sys.executable, str(WORKER), str(jobdir)]


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"killed by signal {signal.Signals(-code).name}"
        except ValueError:  # pragma: no cover
            return f"killed by signal {-code}"
    return f"exit status {code}"


def _run_isolated(jobs, options, num_threads, timeout):
    """pytetwild in a child process, so that an fTetWild crash cannot take this one down.

    A job that crashes the worker is retried once with a quarter of its
    envelope (the usual trigger is an envelope thick compared with a thin
    feature); a second crash is a :class:`DomainError`.
    """
    results = [None] * len(jobs)
    eps_override = {}
    with tempfile.TemporaryDirectory(prefix="hksmooth-tetwild-") as tmp:
        d = Path(tmp)
        arrays = {"n": np.array(len(jobs))}
        for k, job in enumerate(jobs):
            arrays[f"v{k}"] = np.ascontiguousarray(job.vertices, dtype=np.float64)
            arrays[f"f{k}"] = np.ascontiguousarray(job.faces, dtype=np.int32)
            arrays[f"edge{k}"] = np.array(float(job.edge_length))
            arrays[f"eps{k}"] = np.array(float(job.epsilon))
        with open(d / "jobs.npz", "wb") as fh:
            np.savez(fh, **arrays)
        start = 0
        while start < len(jobs):
            with open(d / "options.json", "w") as fh:
                json.dump(
                    {
                        "start": start,
                        "eps": {str(k): v for k, v in eps_override.items()},
                        "optimize": bool(options.optimize),
                        "stop_energy": float(options.stop_energy),
                        "num_threads": int(num_threads),
                    },
                    fh,
                )
            try:
                proc = subprocess.run(
                    _worker_command(d), cwd=d, capture_output=True, text=True, timeout=timeout, check=False
                )
            except OSError as exc:
                raise DomainError(
                    f"cannot start the pytetwild worker process ({exc}); use isolate=False to run "
                    "pytetwild in this process"
                ) from None
            except subprocess.TimeoutExpired:
                raise DomainError(
                    f"pytetwild did not finish within {timeout:g} s (at {jobs[start].what}); "
                    "use a larger edge_length, a larger timeout or the voxel domain"
                ) from None
            if proc.stderr.strip():
                logger.debug("pytetwild worker stderr: %s", proc.stderr.strip()[-2000:])
            k = start
            while k < len(jobs) and (d / f"result{k}.npz").exists():
                with np.load(d / f"result{k}.npz") as z:
                    results[k] = _checked_output(z["V"], z["T"], jobs[k].what)
                k += 1
            if k == len(jobs):
                break
            error = d / f"error{k}.txt"
            if error.exists():
                raise DomainError(f"pytetwild failed to tetrahedralize {jobs[k].what} ({error.read_text().strip()})")
            last = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else ""
            how = _describe_exit(proc.returncode) + (f": {last}" if last else "")
            if k in eps_override:
                raise DomainError(
                    f"pytetwild crashed on {jobs[k].what} ({how}), also with a thinner envelope; "
                    "use another edge_length or the voxel domain"
                )
            eps_override[k] = jobs[k].epsilon / 4.0
            logger.warning("pytetwild crashed on %s (%s); retrying with a thinner envelope", jobs[k].what, how)
            start = k
    return results


@dataclass(frozen=True)
class _Job:
    vertices: np.ndarray
    faces: np.ndarray
    edge_length: float
    epsilon: float
    what: str


def _mesh_pieces(m, A, options, num_threads, isolate=True, timeout=None):
    from scipy import ndimage

    labels, n_pieces = ndimage.label(m, structure=np.ones((3, 3, 3), dtype=bool))
    slices = ndimage.find_objects(labels)
    jobs, volumes, sizes = [], [], []
    for k, sl in enumerate(slices):
        sub = labels[sl] == k + 1
        origin = np.array([s.start for s in sl], dtype=float)
        Ak = A.copy()
        Ak[:3, 3] = A[:3, 3] + A[:3, :3] @ origin
        sv, sf = mask_surface(sub, Ak, smooth_iterations=options.smooth_iterations)
        if len(sf) == 0:  # pragma: no cover - a non-empty piece always has a surface
            raise DomainError(f"mask piece {k + 1} has no boundary surface")
        # small pieces: an edge length above half the piece's smallest extent
        # makes fTetWild slow (seconds for a single voxel) and does not
        # resolve the piece; an envelope thick compared with the piece can
        # make it crash
        extent = float((sv.max(axis=0) - sv.min(axis=0)).min())
        edge = min(options.edge_length, 0.5 * extent)
        envelope = min(options.envelope, 0.125 * extent)
        if edge < options.edge_length or envelope < options.envelope:
            logger.debug("piece %d is small (extent %.3g): edge length %.3g, envelope %.3g", k + 1, extent, edge, envelope)
        diag = float(np.linalg.norm(sv.max(axis=0) - sv.min(axis=0)))
        what = (
            f"mask piece {k + 1} of {n_pieces} ({int(sub.sum())} voxels near voxel "
            f"{tuple(int(s.start) for s in sl)})"
        )
        jobs.append(_Job(sv, sf, edge, envelope / diag, what))
        volumes.append(_enclosed_volume(sv, sf))
        sizes.append(int(sub.sum()))
    t0 = time.perf_counter()
    logger.info(
        "tetrahedralizing %d piece(s), %d voxels, with pytetwild (the slow step: several seconds "
        "per piece; the result is cached)...", len(jobs), sum(sizes), extra={"progress": True},
    )
    if isolate:
        results = _run_isolated(jobs, options, num_threads, timeout)
    else:
        results = _run_in_process(jobs, options, num_threads)
    logger.debug("pytetwild: %d pieces in %.2f s (%s)", len(jobs), time.perf_counter() - t0,
                 "separate process" if isolate else "in process")
    all_v, all_t, all_p = [], [], []
    offset = 0
    for k, ((V, T), job, vol_k) in enumerate(zip(results, jobs, volumes)):
        if len(T) == 0:
            raise DomainError(
                f"{job.what} is too thin to mesh: pytetwild returned no tetrahedra; "
                "use a smaller edge_length or the voxel domain"
            )
        used = np.unique(T)
        remap = np.full(len(V), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        V, T = V[used], remap[T]
        T = tetfem.orient_tets(V, T)
        mesh_vol = float(np.abs(tetfem.signed_volumes(V, T)).sum())
        if abs(mesh_vol - vol_k) > VOLUME_RTOL * vol_k:
            raise DomainError(
                f"{job.what} is too thin to mesh: the tets hold volume {mesh_vol:.4g}, the surface "
                f"encloses {vol_k:.4g}; use a smaller edge_length or the voxel domain"
            )
        all_v.append(V)
        all_t.append(T + offset)
        all_p.append(np.full(len(T), k, dtype=np.int64))
        offset += len(V)
    return np.vstack(all_v), np.vstack(all_t), np.concatenate(all_p), float(sum(volumes)), labels


def _check_mesh(vertices, tets, pieces):
    """Quality checks of a merged, oriented mesh; returns its TetQuality."""
    try:
        v, t = tetfem.validate_tets(vertices, tets)
    except DomainError as exc:
        raise DomainError(f"the tet mesh failed its quality check: {exc}") from None
    boundary = tetfem.boundary_vertices(len(v), t)
    if boundary.all():
        raise DomainError(
            "the mask is too thin to mesh at this edge length: every vertex of the tet mesh lies on "
            "its boundary (the mesh is one tet thick); use a smaller edge_length or the voxel domain"
        )
    interior_tets = ~boundary[t].all(axis=1)
    thin = np.setdiff1d(np.unique(pieces), np.unique(pieces[interior_tets]))
    if thin.size:
        logger.warning(
            "%d of %d mask pieces are one tet thick (no interior vertex, e.g. piece %d): "
            "Dirichlet eigenfunctions vanish on them",
            thin.size,
            int(pieces.max()) + 1,
            int(thin[0]) + 1,
        )
    return tetfem.tet_quality(v, t)


def tetrahedralize_mask(
    mask,
    *,
    affine=None,
    spacing=None,
    edge_length=None,
    envelope=None,
    smooth_iterations: int = 10,
    stop_energy: float = 10.0,
    optimize: bool = True,
    num_threads: int = 0,
    isolate: bool = True,
    timeout: float | None = None,
    cache: bool = True,
    cache_dir=None,
) -> TetMesh:
    """Tet mesh of a binary mask: marching cubes, then pytetwild, per piece.

    Parameters
    ----------
    mask : array_like of bool, 3D
    affine : ndarray (4, 4), optional
        Voxel-to-world transform; vertices are world coordinates.
    spacing : sequence of 3 float, optional
        Voxel size when no affine is given (default 1).
    edge_length : float, optional
        Target tet edge length (physical units); default 1.5 mean voxel sizes.
    envelope : float, optional
        Largest distance of the mesh boundary from the marching-cubes surface
        (physical units); default a quarter of the smallest voxel size.
    smooth_iterations : int
        Taubin smoothing steps of the surface (0: none; the default 10
        removes most of the marching-cubes terracing of a binary mask without
        shrinking it).
    stop_energy : float
        pytetwild's optimisation target.
    optimize : bool
    num_threads : int
        pytetwild threads (0: all cores).  Not part of the cache key.
    isolate : bool
        Run pytetwild in a child process (default), so that an fTetWild crash
        (it can abort on some thin inputs) becomes a :class:`DomainError`
        instead of ending this process; a crashed piece is retried once with
        a thinner envelope.  ``False`` runs it in this process (no start-up
        cost of about 0.4 s).
    timeout : float, optional
        Seconds allowed for pytetwild (``isolate=True`` only).
    cache : bool
        Read and write the on-disk cache.
    cache_dir : str or Path, optional
        See :func:`resolve_cache_dir`.

    Returns
    -------
    TetMesh

    Raises
    ------
    DomainError
        Empty or non-3D mask, a piece too thin to mesh, pytetwild failure, a
        mesh that fails its quality check.  Nothing is written to the cache
        in that case.
    """
    t0 = time.perf_counter()
    m = check_mask(mask)
    A = check_affine(affine, spacing)
    opts = meshing_options(
        A,
        edge_length=edge_length,
        envelope=envelope,
        smooth_iterations=smooth_iterations,
        stop_energy=stop_energy,
        optimize=optimize,
    )
    key = _cache_key(m, A, opts)
    path = _cache_path(resolve_cache_dir(cache_dir), key) if cache else None
    if path is not None:
        hit = _cache_read(path, key)
        if hit is not None:
            vertices, tets, pieces, surface_volume = hit
            quality = _check_mesh(vertices, tets, pieces)
            dt = time.perf_counter() - t0
            logger.info("tet mesh read from cache %s: %d vertices, %d tets (%.3f s)", path, len(vertices), len(tets), dt)
            return TetMesh(vertices, tets, pieces, surface_volume, quality, opts, True, dt)
    if timeout is not None:
        timeout = _positive("timeout", timeout)
    vertices, tets, pieces, surface_volume, _ = _mesh_pieces(m, A, opts, num_threads, isolate=bool(isolate), timeout=timeout)
    quality = _check_mesh(vertices, tets, pieces)
    dt = time.perf_counter() - t0
    logger.info(
        "tet mesh: %d pieces, %d vertices, %d tets, volume %.6g (surface %.6g), edge length %.4g, "
        "dihedral angles %.2f-%.2f deg, meshed in %.2f s",
        int(pieces.max()) + 1,
        quality.n_vertices,
        quality.n_tets,
        quality.volume,
        surface_volume,
        opts.edge_length,
        quality.min_dihedral_deg,
        quality.max_dihedral_deg,
        dt,
    )
    if quality.min_dihedral_deg < 1.0:
        logger.warning("the tet mesh has a sliver: minimum dihedral angle %.3g deg", quality.min_dihedral_deg)
    mesh = TetMesh(vertices, tets, pieces, surface_volume, quality, opts, False, dt)
    if path is not None:
        _cache_write(path, key, mesh)
    return mesh
