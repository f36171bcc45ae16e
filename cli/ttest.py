"""``hksmooth ttest``: two-sample or paired t-test of heat-kernel smoothed images or surface data.

``hksmooth ttest --a A1.nii.gz A2.nii.gz ... --b B1.nii.gz ... --mask MASK
(--sigma S | --fwhm F) [--n-perm N] -o OUT_PREFIX`` smooths every subject
inside the mask with one operator, computes the pooled two-sample t-map
(A minus B), and writes ``OUT_PREFIX_t``, ``_p`` (uncorrected, parametric),
``_pfwer`` (permutation max-statistic, family-wise error) and ``_pfdr``
(Benjamini-Hochberg) maps as float32 NIfTI (NaN outside the mask).

``--paired``: ``--a`` and ``--b`` are the same subjects in the same order
(two conditions); the t-map is the one-sample t of the differences A - B and
the permutations flip the signs of the differences (all ``2**N`` flips when
that is at most ``--n-perm + 1``: the exact test).

With ``--surface MESH`` instead of ``--mask`` the subjects are per-vertex
data files of that mesh (GIfTI func/shape, FreeSurfer morphometry, .mgh,
.npy, .csv/.txt, VTK point data) and the maps are per-vertex files
(default ``.func.gii``; ``--suffix`` picks another format).

``--tfce`` adds threshold-free cluster enhancement (``_tfce`` and
``_pfwer_tfce``, FWER from the maximum TFCE score of each permutation).

``--scheduler tcp://host:port`` (a running Dask cluster) or ``--workers N``
(a local one) spreads the permutations over the workers; with a fixed
``--seed`` the maps are identical to the single-process run.

The reading, smoothing and writing are those of ``hksmooth glm``
(:mod:`.subjects`).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path


from .main import EXIT_OK, UsageError, register_subcommand
from .subjects import (
    MAP_NAMES,
    add_domain_arguments,
    add_permutation_arguments,
    check_distinct,
    load_subjects,
    map_names,
    output_paths,
    permutation_client,
    print_summary,
    write_maps,
    smooth_subjects,
    tfce_from_args,
)

__all__ = ["build", "run", "MAP_NAMES"]


def build(p):
    p.description = (
        "Two-sample (or, with --paired, paired) t-test of heat-kernel smoothed images inside a mask, with "
        "family-wise error correction by the permutation distribution of the maximum statistic and "
        "Benjamini-Hochberg FDR. Writes OUT_PREFIX_t, _p (uncorrected), _pfwer and _pfdr maps (NaN outside the "
        "mask), with --tfce also _tfce and _pfwer_tfce: all of them or, if the run fails or is interrupted, none."
    )
    p.epilog = (
        "Examples: hksmooth ttest --a a1.nii.gz a2.nii.gz a3.nii.gz --b b1.nii.gz b2.nii.gz b3.nii.gz "
        "--mask mask.nii.gz --fwhm 6 --n-perm 999 -o results/group; "
        "hksmooth ttest --paired --a s1_post.nii.gz s2_post.nii.gz s3_post.nii.gz --b s1_pre.nii.gz "
        "s2_pre.nii.gz s3_pre.nii.gz --mask mask.nii.gz --fwhm 6 --tfce -o results/post_pre; "
        "hksmooth ttest --surface lh.white --a s1.thickness s2.thickness --b s3.thickness s4.thickness "
        "--fwhm 10 -o results/thick"
    )
    p.add_argument("--a", nargs="+", required=True, metavar="FILE", help="subjects of group A (at least 2)")
    p.add_argument("--b", nargs="+", required=True, metavar="FILE", help="subjects of group B (at least 2)")
    p.add_argument(
        "--paired", action="store_true",
        help="paired test: --a and --b are the same subjects in the same order (equal counts); t of the "
        "differences A - B, permutations by sign flips",
    )
    add_domain_arguments(p)
    add_permutation_arguments(
        p,
        n_perm_help="random permutations (default 1000); when the subjects can be split into the two groups in at "
        "most N_PERM + 1 ways (70 for 4 + 4 subjects), or with --paired have at most N_PERM + 1 sign flips (2^N), "
        "all of them are enumerated instead: an exact test",
    )


def _check_groups(args):
    groups = {"A": [Path(p) for p in args.a], "B": [Path(p) for p in args.b]}
    for name, paths in groups.items():
        if len(paths) < 2:
            raise UsageError(
                f"hksmooth ttest: group {name} has {len(paths)} subject; at least 2 per group are needed "
                f"for a {'paired' if args.paired else 'two-sample'} t-test"
            )
    if args.paired and len(groups["A"]) != len(groups["B"]):
        raise UsageError(
            f"hksmooth ttest: --paired needs the same subjects in --a and --b, in the same order: got "
            f"{len(groups['A'])} and {len(groups['B'])} files"
        )
    check_distinct("ttest", args, groups["A"] + groups["B"])
    return groups


def run(args) -> int:
    from hksmooth.analysis.inference import paired_test, plan_permutations, two_sample_test
    from hksmooth.bandwidth import resolve_sigma

    t_start = time.perf_counter()
    log = logging.getLogger("hksmooth")
    groups = _check_groups(args)
    na, nb = len(groups["A"]), len(groups["B"])
    # the size of the permutation test (and its memory) is known before anything is read
    if args.paired:
        plan_permutations(args.n_perm, n_subjects=na, sign_flips=True)
    else:
        plan_permutations(args.n_perm, n_subjects=na + nb, group_sizes=(na, nb))
    sigma = resolve_sigma(args.sigma, args.fwhm)
    names = map_names(args)
    outputs = output_paths("ttest", args.output, args.suffix, Path(args.mask) if args.mask else None, names)

    # ---- read and check everything before writing anything
    labelled = [(f"group {g}", p) for g in ("A", "B") for p in groups[g]]
    subjects = load_subjects("ttest", args, labelled, outputs, {k: v[1] for k, v in names.items()})
    domain = subjects.domain
    log.info("%d + %d subjects, %d %s (%d pieces), sigma %g", na, nb, domain.n_points, subjects.unit,
             domain.n_components, sigma)

    # ---- smooth every subject with one operator, test
    smoothed, method, sigma = smooth_subjects(args, subjects, sigma)  # sigma as calibrated to the grid
    t0 = time.perf_counter()
    test = paired_test if args.paired else two_sample_test
    with permutation_client(args) as client:
        result = test(
            smoothed[:, :na].T, smoothed[:, na:].T, n_perm=args.n_perm, seed=args.seed, tail=args.tail,
            alpha=args.alpha, client=client, tfce=tfce_from_args(args, domain),
        )
    log.info("permutation test: %.2f s", time.perf_counter() - t0)

    # ---- write
    kind = "paired t, A minus B" if args.paired else "two-sample t, A minus B"
    write_maps(args, subjects, outputs, names, result, test=f"{kind}, {args.tail}", sigma=sigma, method=method,
               n_a=na, n_b=nb)

    if args.paired:
        print(
            f"paired t (A minus B, {args.tail}): {na} subjects, df {result.df}, "
            f"{domain.n_points} {subjects.unit}, sigma {sigma:.6g} ({method})"
        )
        print_summary(args, result, subjects, outputs=outputs, what="sign flips", labellings="sign flips",
                      sampled_exact=f"sign flips of {na} subjects (2^{na})")
    else:
        print(
            f"two-sample t (A minus B, {args.tail}): {na} vs {nb} subjects, df {result.df}, "
            f"{domain.n_points} {subjects.unit}, sigma {sigma:.6g} ({method})"
        )
        print_summary(args, result, subjects, outputs=outputs, what="permutations",
                      sampled_exact=f"ways to split {na} + {nb} subjects into the groups")
    log.info("done in %.2f s", time.perf_counter() - t_start)
    return EXIT_OK


register_subcommand("ttest", build, run)
