"""``hksmooth glm``: general linear model contrast of heat-kernel smoothed images or surface data.

``hksmooth glm --subjects S1.nii.gz S2.nii.gz ... --design design.tsv
--contrast "group - control" --mask MASK (--sigma S | --fwhm F) -o OUT_PREFIX``
reads a design table (a header row naming the regressors, one row per
subject in the order of ``--subjects``; numeric columns only, an intercept
added when no combination of the columns is constant), smooths every subject
with one operator, fits the model at every point and writes the t-map of the
contrast with uncorrected, FWER (Freedman-Lane permutations, maximum
statistic) and FDR p-values, as ``hksmooth ttest`` does (``--surface`` for
per-vertex data, ``--tfce`` for threshold-free cluster enhancement).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path


from .main import EXIT_OK, UsageError, register_subcommand
from .subjects import (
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

__all__ = ["build", "run"]


def build(p):
    p.description = (
        "General linear model of heat-kernel smoothed images inside a mask (or per-vertex data on a surface): "
        "the t-map of a contrast with Freedman-Lane permutation FWER (maximum statistic) and Benjamini-Hochberg "
        "FDR. Writes OUT_PREFIX_t, _p (uncorrected), _pfwer and _pfdr maps, with --tfce also _tfce and "
        "_pfwer_tfce: all of them or none."
    )
    p.epilog = (
        "The design is a tab-separated table: a header row naming the regressors, then one row per subject in "
        "the order of --subjects; numbers only (code a categorical variable as 0/1 indicator columns). An "
        "intercept column is added unless a combination of the columns is constant (--no-intercept: never). "
        "The contrast is an expression over the column names: 'group - control', 'age', '0.5*a + 0.5*b - c'. "
        "Example: hksmooth glm --subjects s1.nii.gz s2.nii.gz s3.nii.gz s4.nii.gz s5.nii.gz s6.nii.gz "
        "--design design.tsv --contrast 'patient - control' --mask mask.nii.gz --fwhm 6 --n-perm 4999 "
        "-o results/glm"
    )
    p.add_argument("--subjects", nargs="+", required=True, metavar="FILE",
                   help="one data file per subject, in the order of the design's rows")
    p.add_argument("--design", required=True, metavar="TSV",
                   help="design table: header row of regressor names, one row per subject")
    p.add_argument("--contrast", required=True, metavar="EXPR",
                   help="contrast over the design's column names, e.g. 'group - control', 'age', '0.5*a + 0.5*b - c'")
    p.add_argument("--no-intercept", action="store_true",
                   help="do not add an intercept column when no combination of the columns is constant")
    add_domain_arguments(p)
    add_permutation_arguments(
        p,
        n_perm_help="random Freedman-Lane permutations of the residuals of the model without the contrast "
        "(default 1000); when the N subjects have at most N_PERM + 1 orderings (N!), all are enumerated instead",
    )


def run(args) -> int:
    from hksmooth.analysis.design import load_design
    from hksmooth.analysis.inference import check_design, permutation_test, plan_permutations
    from hksmooth.bandwidth import resolve_sigma

    t_start = time.perf_counter()
    log = logging.getLogger("hksmooth")
    paths = [Path(p) for p in args.subjects]
    check_distinct("glm", args, paths + [Path(args.design)])
    design = load_design(args.design, intercept=False if args.no_intercept else "auto")
    if design.n_subjects != len(paths):
        raise UsageError(
            f"hksmooth glm: the design {args.design} has {design.n_subjects} rows and --subjects "
            f"{len(paths)} files; give one row per subject, in the order of the files"
        )
    c = design.contrast(args.contrast)
    X = design.matrix
    # the design is checked (rank, estimable contrast) and the test sized before any image is read
    check_design(X, c, n_subjects=len(paths))
    plan_permutations(args.n_perm, n_subjects=len(paths))
    sigma = resolve_sigma(args.sigma, args.fwhm)
    names = map_names(args)
    outputs = output_paths("glm", args.output, args.suffix, Path(args.mask) if args.mask else None, names)

    # ---- read and check everything before writing anything
    subjects = load_subjects("glm", args, [("subject", p) for p in paths], outputs,
                             {k: v[1] for k, v in names.items()})
    domain = subjects.domain
    log.info("%d subjects, design %s, %d %s, sigma %g", len(paths), ", ".join(design.columns), domain.n_points,
             subjects.unit, sigma)

    # ---- smooth, fit, permute
    smoothed, method, sigma = smooth_subjects(args, subjects, sigma)  # sigma as calibrated to the grid
    t0 = time.perf_counter()
    with permutation_client(args) as client:
        result = permutation_test(
            smoothed.T, X, c, n_perm=args.n_perm, seed=args.seed, tail=args.tail, alpha=args.alpha,
            client=client, tfce=tfce_from_args(args, domain),
        )
    log.info("permutation test: %.2f s", time.perf_counter() - t0)

    terms = " ".join(f"{w:+g}*{n}" for w, n in zip(c, design.columns) if w != 0)
    write_maps(args, subjects, outputs, names, result, test=f"GLM contrast {terms}, {args.tail}", sigma=sigma,
               method=method, design=",".join(design.columns), contrast=",".join(f"{w:g}" for w in c))

    print(
        f"GLM: {len(paths)} subjects, columns {', '.join(design.columns)}"
        + (" (intercept added: no combination of the design's columns is constant)" if design.intercept_added else "")
    )
    print(
        f"contrast {args.contrast!r} = {terms} ({args.tail}): df {result.df}, {domain.n_points} {subjects.unit}, "
        f"sigma {sigma:.6g} ({method})"
    )
    print_summary(args, result, subjects, outputs=outputs, what="Freedman-Lane permutations",
                  sampled_exact=f"orderings of {len(paths)} subjects ({len(paths)}!)")
    log.info("done in %.2f s", time.perf_counter() - t_start)
    return EXIT_OK


register_subcommand("glm", build, run)
