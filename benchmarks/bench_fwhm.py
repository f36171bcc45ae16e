"""What ``--fwhm F`` gives: the effective FWHM of smoothed white noise, before and after the calibration (issue 22).

Prints, for white noise in a box (one run, one process, fixed seeds):

1. The before/after table: voxels, ``--fwhm``, the effective FWHM per axis of
   ``smooth_image(fwhm=F)`` with ``fwhm_convention='continuum'`` (the mapping
   before the calibration) and ``'effective'`` (the default), and of
   ``nilearn.image.smooth_img(img, F)`` on the same noise.  The smoothness is
   the lag-1 estimate of ``hksmooth.estimate_fwhm`` (AFNI's classic
   ``3dFWHMx``) inside the box less a margin; the column ``classic`` is the
   same estimate by AFNI's formula ``rho = 1 - Var(diff) / (2 Var)`` written
   here in numpy (an independent implementation), for the calibrated output.
2. The deep-interior relative L2 distance to nilearn (2 mm voxels), of the
   smoothed noise (``||hk - nl|| / ||nl||`` on the voxels at least 3 FWHM from
   the faces) and of the kernel itself (a unit impulse at the centre).
3. The stencils at a fixed effective FWHM: the kernel's distance to nilearn's
   sampled Gaussian for 6, 18 and 26 neighbours, and the time of one
   smoothing of the box (the ratio to 6 neighbours, same process; the
   machine may be shared).
4. Surfaces (``--surfaces``): the effective FWHM of ``smooth_surface(fwhm=F)``
   on nilearn's fsaverage5 (left white) and on its linear 1-to-4 subdivision
   (the same piecewise-flat surface, 4x the vertices), for the intrinsic
   Delaunay stiffness with the lumped mass (``robust+lumped``) and the cotan
   stiffness with the consistent mass (``cotan+consistent``); the noise is
   iid per vertex (as per-vertex data) and, in parentheses, continuum white
   noise (variance ``1 / m_i``, what the QC report uses); the last column is
   what a regular triangular lattice of the mesh's rms edge length predicts
   for the lumped mass (a candidate calibration rule, not applied).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_fwhm.py [--n 96] [--surfaces] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import nibabel as nib
import numpy as np

import hksmooth as hk

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from fwhmhelpers import classic_fwhm  # noqa: E402  (AFNI's classic formula, apart from hksmooth's estimator)

LN2 = math.log(2.0)


def box_mask(shape, margin):
    m = np.zeros(shape, bool)
    m[tuple(slice(margin, n - margin) for n in shape)] = True
    return m


def fmt(values):
    return ", ".join(f"{v:.2f}" for v in values)


def volume_table(n, seed, n_vol):
    from nilearn.image import smooth_img

    rows = []
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal((n, n, n, n_vol)).astype(np.float32)
    full = np.ones((n, n, n), bool)
    for spacing, fwhm in (((2.0, 2.0, 2.0), 4.0), ((2.0, 2.0, 2.0), 6.0), ((2.0, 2.0, 2.0), 8.0),
                          ((2.0, 2.0, 3.0), 6.0)):
        img = nib.Nifti1Image(noise, np.diag(list(spacing) + [1.0]))
        margin = int(math.ceil(2 * fwhm / min(spacing)))
        inner = box_mask((n, n, n), margin)
        row = {"voxels": "x".join(f"{h:g}" for h in spacing), "fwhm": fwhm}
        for conv in ("continuum", "effective"):
            out = hk.smooth_image(img, mask=full, fwhm=fwhm, method="exact", fwhm_convention=conv)
            row[conv] = hk.estimate_fwhm(out, mask=inner).fwhm.tolist()
            row[f"sigma_{conv}"] = list(out.hksmooth_report.bandwidth.sigma_xyz)
            if conv == "effective":
                data = np.asarray(out.dataobj, float)
                row["classic"] = classic_fwhm(data, spacing, inner).tolist()
                hk_out = data
        nl = np.asarray(smooth_img(img, fwhm).dataobj, float)
        row["nilearn"] = hk.estimate_fwhm(nib.Nifti1Image(nl.astype(np.float32), img.affine), mask=inner).fwhm.tolist()
        if spacing == (2.0, 2.0, 2.0):
            deep = box_mask((n, n, n), int(math.ceil(3 * fwhm / 2.0)))
            row["l2_noise_effective"] = float(np.linalg.norm((hk_out - nl)[deep]) / np.linalg.norm(nl[deep]))
            cont = np.asarray(hk.smooth_image(img, mask=full, fwhm=fwhm, method="exact",
                                              fwhm_convention="continuum").dataobj, float)
            row["l2_noise_continuum"] = float(np.linalg.norm((cont - nl)[deep]) / np.linalg.norm(nl[deep]))
        rows.append(row)
    return rows


def kernel_distance(fwhm, h, connectivity, convention, n=33):
    from nilearn.image import smooth_img

    delta = np.zeros((n, n, n), np.float32)
    delta[n // 2, n // 2, n // 2] = 1.0
    img = nib.Nifti1Image(delta, np.diag([h, h, h, 1.0]))
    ref = np.asarray(smooth_img(img, fwhm).dataobj, float)
    out = hk.smooth_image(img, mask=np.ones(delta.shape, bool), fwhm=fwhm, method="exact", tol=1e-10,
                          connectivity=connectivity, fwhm_convention=convention)
    k = np.asarray(out.dataobj, float)
    return float(np.linalg.norm(k - ref) / np.linalg.norm(ref)), float(k.min() / k.max())


def stencil_table(n, seed):
    rng = np.random.default_rng(seed)
    img = nib.Nifti1Image(rng.standard_normal((n, n, n)).astype(np.float32), np.diag([2.0, 2.0, 2.0, 1.0]))
    full = np.ones((n, n, n), bool)
    rows = []
    for fwhm in (4.0, 6.0, 8.0):
        base = None
        for conn in (6, 18, 26):
            row = {"fwhm": fwhm, "connectivity": conn}
            for conv in ("continuum", "effective"):
                row[f"l2_kernel_{conv}"], row[f"min_over_max_{conv}"] = kernel_distance(fwhm, 2.0, conn, conv)
            times = []
            for _ in range(2):
                t0 = time.perf_counter()
                hk.smooth_image(img, mask=full, fwhm=fwhm, method="exact", connectivity=conn)
                times.append(time.perf_counter() - t0)
            row["seconds"] = min(times)
            base = row["seconds"] if conn == 6 else base
            row["time_vs_6"] = row["seconds"] / base
            rows.append(row)
    return rows


def hex_lattice_fwhm(sigma, edge, n=256):
    """Effective FWHM on a regular triangular lattice of edge ``edge`` (cotan = intrinsic Delaunay, lumped mass).

    Each vertex has 6 neighbours of weight ``2 / (3 e^2)`` (``cot 60 / area``); the neighbour correlation of
    smoothed white noise is ``int exp(-2 sigma lambda) cos k1 / int exp(-2 sigma lambda)`` over the Brillouin
    zone, ``lambda = (4 / 3 e^2) sum (1 - cos k)`` over the phases ``k1, k2, k2 - k1``.
    """
    k = (np.arange(n) + 0.5) * 2 * np.pi / n - np.pi
    k1, k2 = np.meshgrid(k, k, indexing="ij")
    lam = 4.0 / (3.0 * edge**2) * ((1 - np.cos(k1)) + (1 - np.cos(k2)) + (1 - np.cos(k2 - k1)))
    w = np.exp(-2.0 * sigma * lam)
    rho = float((w * np.cos(k1)).sum() / w.sum())
    return edge * math.sqrt(-2.0 * LN2 / math.log(rho))


def subdivide_linear(v, f):
    """1-to-4 midpoint subdivision: the same piecewise-flat surface with 4x the triangles."""
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(edges, axis=0, return_inverse=True)
    inv = inv.ravel()
    mid = len(v) + inv.reshape(3, -1).T  # midpoints of edges (0,1), (1,2), (2,0)
    v2 = np.vstack([v, 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])])
    a, b, c = f.T
    ab, bc, ca = mid.T
    f2 = np.vstack([np.column_stack([a, ab, ca]), np.column_stack([ab, b, bc]), np.column_stack([ca, bc, c]),
                    np.column_stack([ab, bc, ca])])
    return v2, f2


def surface_table(seed, n_fields):
    from nilearn import datasets

    from hksmooth.io import load_surface

    fs = datasets.fetch_surf_fsaverage("fsaverage5")
    v, f = load_surface(fs["white_left"])
    v, f = np.asarray(v, float), np.asarray(f, np.int64)
    meshes = [("fsaverage5 white (L)", v, f), ("its 1-to-4 subdivision", *subdivide_linear(v, f))]
    rows = []
    for name, verts, faces in meshes:
        edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1),
                          axis=0)
        edge = float(np.sqrt(np.mean(np.sum((verts[edges[:, 0]] - verts[edges[:, 1]]) ** 2, axis=1))))
        for laplacian, lumped in (("robust", True), ("cotan", False)):
            dom = hk.Domain.from_mesh(verts, faces, laplacian=laplacian)
            rng = np.random.default_rng(seed)
            iid = rng.standard_normal((dom.n_points, n_fields))
            white = iid / np.sqrt(dom.point_masses)[:, None]
            for fwhm in (6.0, 10.0):
                est = {}
                for kind, noise in (("iid", iid), ("white", white)):
                    out = hk.smooth_surface(noise, dom, fwhm=fwhm, method="exact", lumped=lumped)
                    est[kind] = float(hk.estimate_smoothness(dom, out, warn=False).fwhm_mean)
                rows.append({"mesh": name, "vertices": dom.n_points, "rms_edge": edge,
                             "operator": f"{laplacian}+{'lumped' if lumped else 'consistent'}", "fwhm": fwhm,
                             "effective_iid": est["iid"], "effective_white": est["white"],
                             "hex_lattice": hex_lattice_fwhm(hk.fwhm_to_sigma(fwhm), edge) if lumped else None})
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=96, help="box size in voxels (default 96, as in the issue)")
    ap.add_argument("--volumes", type=int, default=2, help="white-noise volumes pooled (default 2)")
    ap.add_argument("--seed", type=int, default=20260722)
    ap.add_argument("--surfaces", action="store_true", help="also measure fsaverage5 and its subdivision")
    ap.add_argument("--fields", type=int, default=16, help="noise fields on the surfaces (default 16)")
    ap.add_argument("--json", help="also write the numbers as JSON")
    args = ap.parse_args()
    results = {"box": args.n, "volumes": args.volumes, "seed": args.seed}

    rows = results["table"] = volume_table(args.n, args.seed, args.volumes)
    print(f"White noise in a {args.n}^3 box ({args.volumes} volumes), effective FWHM per axis (mm), lag-1 estimate "
          "inside the box less 2 FWHM:")
    print("| voxels | --fwhm | hksmooth continuum (before) | hksmooth effective (after) | classic formula (after) "
          "| nilearn |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['voxels']} mm | {r['fwhm']:g} | {fmt(r['continuum'])} | {fmt(r['effective'])} | "
              f"{fmt(r['classic'])} | {fmt(r['nilearn'])} |")
    print("\nsigma per axis (mm^2): " + "; ".join(
        f"{r['voxels']} FWHM {r['fwhm']:g}: continuum {fmt(r['sigma_continuum'])}, effective {fmt(r['sigma_effective'])}"
        for r in rows))
    print("\nDeep interior (>= 3 FWHM from the faces), 2 mm voxels: relative L2 to nilearn.image.smooth_img of the "
          "same noise:")
    for r in rows:
        if "l2_noise_effective" in r:
            print(f"  FWHM {r['fwhm']:g}: effective {r['l2_noise_effective']:.3f}, continuum {r['l2_noise_continuum']:.3f}")

    srows = results["stencils"] = stencil_table(args.n, args.seed)
    print("\nStencils at a fixed FWHM, 2 mm voxels: kernel relative L2 to nilearn's sampled Gaussian (min/max of the "
          f"kernel), time of one exact smoothing of the {args.n}^3 box (ratio to 6 neighbours):")
    print("| --fwhm | neighbours | L2 continuum | L2 effective | min/max (effective) | seconds | vs 6 |")
    print("|---|---|---|---|---|---|---|")
    for r in srows:
        print(f"| {r['fwhm']:g} | {r['connectivity']} | {r['l2_kernel_continuum']:.3f} | {r['l2_kernel_effective']:.3f} "
              f"| {r['min_over_max_effective']:.1e} | {r['seconds']:.2f} | {r['time_vs_6']:.2f} |")

    if args.surfaces:
        urows = results["surfaces"] = surface_table(args.seed, args.fields)
        print(f"\nSurfaces: effective FWHM of smooth_surface(fwhm=F) ({args.fields} noise fields, lag-1 over the edges); "
              "iid per-vertex noise (continuum white noise, variance 1/m_i):")
        print("| mesh | vertices | rms edge (mm) | operator | --fwhm | effective FWHM (mm) | ratio "
              "| triangular lattice of the rms edge |")
        print("|---|---|---|---|---|---|---|---|")
        for r in urows:
            hexl = "" if r["hex_lattice"] is None else f"{r['hex_lattice']:.2f}"
            print(f"| {r['mesh']} | {r['vertices']} | {r['rms_edge']:.2f} | {r['operator']} | {r['fwhm']:g} | "
                  f"{r['effective_iid']:.2f} ({r['effective_white']:.2f}) | {r['effective_iid'] / r['fwhm']:.2f} "
                  f"({r['effective_white'] / r['fwhm']:.2f}) | {hexl} |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
