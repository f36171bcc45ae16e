"""Write the small, deterministic NIfTI samples used by the hksmooth examples.

Files written (all gzip-compressed NIfTI-1, each well under 1 MB, qform and
sform code 1 "scanner", units mm, spacing on the affine's diagonal):

``lshape.nii.gz``, ``lshape_mask.nii.gz``
    2D image, shape (128, 128), of the L-shaped domain ``[-1, 1]^2`` minus the
    quadrant ``x > 0, y < 0``.  Axis 0 is ``x``, axis 1 is ``y``; voxel ``i``
    has centre ``(i + 0.5) h - 1`` with ``h = 2 / 128 = 0.015625``, so the
    affine is ``diag(h, h, h, 1)`` with origin ``(-1 + h/2, -1 + h/2, 0)``.
    The image holds a smooth signal (two Gaussian bumps, one in each arm of
    the L, on a constant 0.5) plus Gaussian noise (sd 0.25) inside the domain
    and exactly 0 outside, so that the default domain "finite and nonzero
    voxels" is the L-shape.  The mask is uint8 0/1.

``vessels.nii.gz``, ``vessels_mask.nii.gz``
    3D image, shape (96, 96, 96), 1 mm isotropic, origin at the centre of the
    volume: a synthetic vessel "tree" of exactly 7 disconnected pieces, each
    a small branching tree of capsules (tubes of radius 1.7 to 3 voxels)
    confined to its own cell of a 2 x 2 x 2 partition of the volume.  The
    pieces are checked with ``scipy.ndimage.label`` under 6- and
    26-connectivity (7 pieces each, one per tree).  The image holds the
    normalised coordinate ``(i + j + k) / (3 (n - 1))`` plus Gaussian noise
    (sd 0.1) inside and exactly 0 outside.  The mask is uint8 0/1.

Everything is drawn from ``numpy.random.default_rng(SEED)``, and nibabel writes
gzip headers without a timestamp or file name, so running the script again
reproduces byte-identical files.

Usage::

    python examples/make_sample_data.py                 # regenerates examples/data/
    python examples/make_sample_data.py --out /tmp/d    # another directory
    python examples/make_sample_data.py --force         # replace files that differ

Files identical to the generated samples (header, affine and data) are left
as they are, so the plain call succeeds on the shipped samples; a file that
differs is refused (exit 2) unless ``--force`` is given.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tempfile
from pathlib import Path

import nibabel as nib
import numpy as np
from scipy import ndimage

SEED = 20240611

#: L-shape grid
LSHAPE_N = 128
LSHAPE_H = 2.0 / LSHAPE_N

#: vessel grid
VESSELS_N = 96
VESSELS_PIECES = 7

DEFAULT_OUT = Path(__file__).resolve().parent / "data"

FILENAMES = ("lshape.nii.gz", "lshape_mask.nii.gz", "vessels.nii.gz", "vessels_mask.nii.gz")


# --------------------------------------------------------------------- L-shape
def lshape_centres(n: int = LSHAPE_N):
    """Voxel-centre coordinates ``(i + 0.5) h - 1`` of the ``n x n`` grid on ``[-1, 1]``."""
    h = 2.0 / n
    c = (np.arange(n) + 0.5) * h - 1.0
    return np.meshgrid(c, c, indexing="ij")  # x varies along axis 0, y along axis 1


def lshape_mask(n: int = LSHAPE_N) -> np.ndarray:
    """Boolean mask of ``[-1, 1]^2`` minus the quadrant ``x > 0, y < 0``."""
    x, y = lshape_centres(n)
    return ~((x > 0) & (y < 0))


def make_lshape(rng: np.random.Generator):
    """L-shape image (float32, 0 outside) and mask (uint8), with their affine."""
    n, h = LSHAPE_N, LSHAPE_H
    x, y = lshape_centres(n)
    mask = lshape_mask(n)
    signal = (
        0.5
        + np.exp(-((x + 0.5) ** 2 + (y + 0.5) ** 2) / 0.08)
        + np.exp(-((x - 0.5) ** 2 + (y - 0.5) ** 2) / 0.08)
    )
    noise = rng.normal(0.0, 0.25, size=(n, n))
    data = np.where(mask, signal + noise, 0.0).astype(np.float32)
    if np.any(data[mask] == 0) or not np.all(np.isfinite(data)):
        raise AssertionError("an L-shape voxel inside the domain is exactly 0 or not finite")
    affine = np.diag([h, h, h, 1.0])
    affine[:2, 3] = -1.0 + 0.5 * h  # centre of voxel 0 is (-1 + h/2, -1 + h/2)
    return data, mask.astype(np.uint8), affine


# --------------------------------------------------------------------- vessels
def draw_capsule(mask: np.ndarray, p: np.ndarray, q: np.ndarray, radius: float) -> None:
    """Set the voxels within ``radius`` of the segment ``p q`` (voxel units) in place."""
    lo = np.maximum(np.floor(np.minimum(p, q) - radius).astype(int), 0)
    hi = np.minimum(np.ceil(np.maximum(p, q) + radius).astype(int) + 1, mask.shape)
    grids = np.meshgrid(*(np.arange(a, b) for a, b in zip(lo, hi)), indexing="ij")
    pts = np.stack(grids, axis=-1).astype(float)
    d = q - p
    t = np.clip(((pts - p) @ d) / float(d @ d), 0.0, 1.0)
    dist2 = np.sum((pts - (p + t[..., None] * d)) ** 2, axis=-1)
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    mask[box] |= dist2 <= radius**2


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def random_tree(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, depth: int):
    """Segments ``(p, q, radius)`` of a branching tree inside the box ``[lo, hi]``.

    Every capsule (endpoint +- radius) stays inside the box, so trees drawn in
    boxes two voxels apart never touch.  Children start at their parent's end.
    """

    def inside(p, r):
        return bool(np.all(p - r >= lo) and np.all(p + r <= hi))

    for _ in range(1000):  # rejection sampling of a whole tree
        centre = 0.5 * (lo + hi)
        trunk_dir = _unit(rng)
        trunk_len = rng.uniform(14.0, 20.0)
        r0 = rng.uniform(2.5, 3.0)
        p = centre - 0.5 * trunk_len * trunk_dir + rng.uniform(-2, 2, size=3)
        q = p + trunk_len * trunk_dir
        segments = [(p, q, r0)]
        frontier = [(q, trunk_dir, r0, trunk_len)]
        for _level in range(depth):
            nxt = []
            for start, direction, radius, length in frontier:
                for _child in range(2):
                    child_dir = direction + 0.9 * _unit(rng)
                    child_dir /= np.linalg.norm(child_dir)
                    child_len = length * rng.uniform(0.55, 0.75)
                    child_r = max(1.7, radius * 0.75)
                    end = start + child_len * child_dir
                    segments.append((start, end, child_r))
                    nxt.append((end, child_dir, child_r, child_len))
            frontier = nxt
        if all(inside(a, r) and inside(b, r) for a, b, r in segments):
            return segments
    raise RuntimeError("could not fit a random tree in its box")  # pragma: no cover


def make_vessels(rng: np.random.Generator):
    """Vessel image (float32, 0 outside), mask (uint8) and affine of 7 separate trees."""
    n = VESSELS_N
    half = n // 2
    cells = [np.array(c) for c in np.ndindex(2, 2, 2)][:VESSELS_PIECES]
    depths = [1, 2, 1, 2, 2, 1, 2]
    mask = np.zeros((n, n, n), dtype=bool)
    trees = []
    for cell, depth in zip(cells, depths):
        lo = cell * half + 1.0  # one voxel from the cell's low face
        hi = (cell + 1) * half - 3.0  # so neighbouring trees are >= 2 voxels apart
        tree = np.zeros_like(mask)
        for p, q, r in random_tree(rng, lo, hi, depth):
            draw_capsule(tree, p, q, r)
        trees.append(tree)
        if np.any(mask & tree):
            raise AssertionError("two vessel trees overlap")
        mask |= tree

    # exactly 7 pieces, one per tree, whatever the connectivity
    for name, structure in (
        ("6-connectivity", ndimage.generate_binary_structure(3, 1)),
        ("26-connectivity", ndimage.generate_binary_structure(3, 3)),
    ):
        labels, count = ndimage.label(mask, structure=structure)
        if count != VESSELS_PIECES:
            raise AssertionError(f"vessels: {count} pieces under {name}, expected {VESSELS_PIECES}")
        for t, tree in enumerate(trees):
            ids = np.unique(labels[tree])
            if ids.size != 1:
                raise AssertionError(f"vessels: tree {t} is split into {ids.size} pieces under {name}")

    i, j, k = np.indices(mask.shape)
    coord = (i + j + k) / (3.0 * (n - 1))
    noise = rng.normal(0.0, 0.1, size=mask.shape)
    data = np.where(mask, coord + noise, 0.0).astype(np.float32)
    if np.any(data[mask] == 0) or not np.all(np.isfinite(data)):
        raise AssertionError("a vessel voxel is exactly 0 or not finite")
    affine = np.eye(4)
    affine[:3, 3] = -0.5 * (n - 1)  # world origin at the centre of the volume (mm)
    return data, mask.astype(np.uint8), affine


# ---------------------------------------------------------------------- output
def nifti(data: np.ndarray, affine: np.ndarray, description: str) -> nib.Nifti1Image:
    img = nib.Nifti1Image(data, affine)
    hdr = img.header
    hdr.set_data_dtype(data.dtype)
    hdr.set_xyzt_units(xyz="mm")
    hdr["descrip"] = description.encode()[:79]
    img.set_qform(affine, code=1)
    img.set_sform(affine, code=1)
    return img


def write_atomic(img: nib.Nifti1Image, path: Path) -> None:
    """Write to a temporary file in the same directory, check it, move it into place."""
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".nii.gz", dir=path.parent)
    os.close(fd)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600 files
        img.to_filename(tmp)
        back = nib.load(tmp)
        expected = np.asanyarray(img.dataobj)
        got = np.asanyarray(back.dataobj)
        if got.dtype != expected.dtype or not np.array_equal(got, expected):
            raise AssertionError(f"{path}: data read back differ from data written")
        if not np.allclose(back.affine, img.affine) or int(back.header["sform_code"]) != 1:
            raise AssertionError(f"{path}: affine or sform code read back differ")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def build_samples():
    """All sample images, as ``{filename: Nifti1Image}``, from one seeded generator."""
    rng = np.random.default_rng(SEED)
    l_data, l_mask, l_aff = make_lshape(rng)
    v_data, v_mask, v_aff = make_vessels(rng)
    return {
        "lshape.nii.gz": nifti(l_data, l_aff, "hksmooth sample: L-shape signal + noise, 0 outside"),
        "lshape_mask.nii.gz": nifti(l_mask, l_aff, "hksmooth sample: L-shape mask"),
        "vessels.nii.gz": nifti(v_data, v_aff, "hksmooth sample: 7 vessel trees, coord + noise"),
        "vessels_mask.nii.gz": nifti(v_mask, v_aff, "hksmooth sample: 7 vessel trees mask"),
    }


def same_image(path: Path, img: nib.Nifti1Image) -> bool:
    """True when ``path`` holds exactly ``img``: header, affine, dtype and data."""
    try:
        old = nib.load(str(path))
        return (
            old.header.binaryblock == img.header.binaryblock
            and np.array_equal(old.affine, img.affine)
            and np.asanyarray(old.dataobj).dtype == np.asanyarray(img.dataobj).dtype
            and np.array_equal(np.asanyarray(old.dataobj), np.asanyarray(img.dataobj))
        )
    except Exception:  # unreadable, truncated, not NIfTI: not the same
        return False


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output directory (default {DEFAULT_OUT})")
    parser.add_argument("--force", action="store_true", help="replace existing files that differ from the samples")
    args = parser.parse_args(argv)

    out = args.out
    images = build_samples()  # compute everything before writing anything
    # regenerating the shipped samples is checking them: identical files stay as they are
    unchanged = [name for name in FILENAMES if (out / name).exists() and same_image(out / name, images[name])]
    differ = [out / name for name in FILENAMES if (out / name).exists() and name not in unchanged]
    if differ and not args.force:
        print(
            f"make_sample_data: error: {', '.join(str(p) for p in differ)} differ from the samples this script "
            "makes; use --force to replace them, or --out DIR to write elsewhere",
            file=sys.stderr,
        )
        return 2
    out.mkdir(parents=True, exist_ok=True)

    for name in FILENAMES:
        path = out / name
        img = images[name]
        if name in unchanged:
            print(f"unchanged {path}  (identical to the generated sample)")
            continue
        write_atomic(img, path)
        data = np.asanyarray(img.dataobj)
        digest = hashlib.sha256(path.read_bytes()).hexdigest()[:12]
        print(
            f"wrote {path}  shape {data.shape}  {data.dtype}  spacing {tuple(float(z) for z in img.header.get_zooms())}"
            f"  {int(np.count_nonzero(data))} nonzero voxels  {path.stat().st_size} bytes  sha256 {digest}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
