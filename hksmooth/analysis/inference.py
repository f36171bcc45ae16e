"""Group tests on subjects x points data, with permutation inference.

The two-sample t-map (:func:`two_sample_t`), a general linear model contrast
(:func:`glm_contrast`), family-wise error control by the permutation
distribution of the maximum statistic (:func:`permutation_test`,
:func:`two_sample_test`; Freedman-Lane permutation of the residuals of the
nuisance model, seeded) and the Benjamini-Hochberg false discovery rate
(:func:`fdr_bh`).  Data of a group test are ``(N, n)`` arrays, one row per
subject.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from ..choices import TAILS
from ..errors import InputDataError, MemoryBudgetError
from .tfce import TFCE

__all__ = [
    "TAILS",
    "two_sample_t",
    "glm_contrast",
    "check_design",
    "GLMContrast",
    "permutation_test",
    "two_sample_test",
    "paired_t",
    "paired_test",
    "PermutationResult",
    "PermutationPlan",
    "plan_permutations",
    "NullModel",
    "null_maxima",
    "fdr_bh",
]

logger = logging.getLogger(__name__)

#: bytes of temporaries allowed per block of the permutations
_BLOCK_BYTES = 32 * 1024**2
#: at most this many permutations per block: the unit of work sent to a worker
#: with ``client=`` (the blocks, hence the results, are the same without one)
PERMUTATION_BLOCK = 128
#: A point's residual variance is zero when the residual RMS is below this
#: fraction of the data's RMS there: the fit of identical subjects leaves
#: rounding residuals of at most ~20 eps (measured up to 200 subjects and
#: 5 regressors), and a t of rounding divided by rounding is noise, not
#: evidence (16 identical subjects gave |t| = 9.3, p = 2e-7).
ZERO_VARIANCE_RTOL = 1024 * np.finfo(float).eps


# ------------------------------------------------------------ group tests
def _check_group_data(data, name: str, *, min_rows: int = 1) -> np.ndarray:
    Y = np.asarray(data)
    if Y.dtype.kind not in "biuf":
        raise InputDataError(f"{name} must be numeric, got dtype {Y.dtype}")
    Y = Y.astype(float, copy=False)
    if Y.ndim != 2:
        raise InputDataError(f"{name} must have shape (subjects, points), got {Y.shape}")
    if Y.shape[0] < min_rows:
        raise InputDataError(f"{name} has {Y.shape[0]} subject(s); at least {min_rows} are needed")
    if Y.shape[1] == 0:
        raise InputDataError(f"{name} has no points")
    bad = ~np.isfinite(Y)
    if bad.any():
        subj, point = np.argwhere(bad)[0]
        raise InputDataError(
            f"{name} contains NaN or Inf inside the domain (first: subject {int(subj)}, point {int(point)}); "
            "fix the data or exclude those points from the mask"
        )
    return Y


def two_sample_t(a, b):
    """Pooled-variance two-sample t statistic at every point.

    Parameters
    ----------
    a : array_like, shape (N_a, n)
        Group A, one row per subject (``N_a >= 2``).
    b : array_like, shape (N_b, n)
        Group B (``N_b >= 2``), the same points.

    Returns
    -------
    t : ndarray, shape (n,)
        ``(mean_a - mean_b) / (s_p sqrt(1/N_a + 1/N_b))`` (positive where A is
        larger); 0 where the pooled variance is zero (both groups constant, up
        to rounding: :data:`ZERO_VARIANCE_RTOL`).
    df : int
        ``N_a + N_b - 2``.
    """
    A = _check_group_data(a, "group A", min_rows=2)
    B = _check_group_data(b, "group B", min_rows=2)
    if A.shape[1] != B.shape[1]:
        raise InputDataError(f"groups have different numbers of points: {A.shape[1]} and {B.shape[1]}")
    na, nb = A.shape[0], B.shape[0]
    df = na + nb - 2
    diff = A.mean(axis=0) - B.mean(axis=0)
    ss = ((A - A.mean(axis=0)) ** 2).sum(axis=0) + ((B - B.mean(axis=0)) ** 2).sum(axis=0)
    t, _ = _t_from(diff, ss, df, 1.0 / na + 1.0 / nb, floor=_rss_floor(A, B))
    return t, df


def _check_pairs(a, b):
    A = _check_group_data(a, "condition A", min_rows=2)
    B = _check_group_data(b, "condition B", min_rows=2)
    if A.shape != B.shape:
        raise InputDataError(
            f"paired data need the same subjects and points in both conditions: got shapes {A.shape} and {B.shape}"
        )
    return A, B, A - B


def paired_t(a, b):
    """Paired t statistic at every point: the one-sample t of the differences ``a - b``.

    Parameters
    ----------
    a, b : array_like, shape (N, n)
        Row ``i`` of both is subject ``i`` (``N >= 2``).

    Returns
    -------
    t : ndarray, shape (n,)
        ``mean(d) / (sd(d) / sqrt(N))`` with ``d = a - b`` (``scipy.stats.ttest_rel``);
        0 where the differences are constant (up to the rounding of ``a`` and
        ``b``: :data:`ZERO_VARIANCE_RTOL`).
    df : int
        ``N - 1``.
    """
    A, B, D = _check_pairs(a, b)
    N = D.shape[0]
    mean = D.mean(axis=0)
    t, _ = _t_from(mean, ((D - mean) ** 2).sum(axis=0), N - 1, 1.0 / N, floor=_rss_floor(A, B))
    return t, N - 1


@dataclass(frozen=True)
class GLMContrast:
    """A general linear model fitted at every point, and one t contrast.

    Attributes
    ----------
    t : ndarray, shape (n,)
        ``c.T beta / se``; 0 where the residual variance is 0 (up to rounding:
        :data:`ZERO_VARIANCE_RTOL`).
    df : int
        Residual degrees of freedom ``N - rank(X)``.
    effect : ndarray, shape (n,)
        ``c.T beta`` (data units).
    se : ndarray, shape (n,)
        Standard error of the effect.
    beta : ndarray, shape (p, n)
        Least-squares coefficients.
    """

    t: np.ndarray
    df: int
    effect: np.ndarray
    se: np.ndarray
    beta: np.ndarray


#: the largest coefficient of a contrast must lie in this range: its variance ``c' (X'X)^-1 c`` squares it
CONTRAST_RANGE = (1e-100, 1e100)


def _check_design(design, contrast, n_subjects: int):
    X = np.asarray(design, dtype=float)
    if X.ndim == 1:
        X = X[:, None]
    if X.ndim != 2 or X.shape[0] != n_subjects:
        raise InputDataError(f"design must have shape ({n_subjects}, p), one row per subject, got {np.shape(design)}")
    if not np.all(np.isfinite(X)):
        raise InputDataError("design contains NaN or Inf")
    c = np.asarray(contrast, dtype=float).ravel()
    if c.size != X.shape[1]:
        raise InputDataError(f"contrast has {c.size} entries, the design has {X.shape[1]} columns")
    if not np.all(np.isfinite(c)) or not np.any(c):
        raise InputDataError("contrast must be finite and not all zero")
    scale = float(np.abs(c).max())
    if not CONTRAST_RANGE[0] <= scale <= CONTRAST_RANGE[1]:
        raise InputDataError(
            f"contrast coefficients reach {scale:.3g}: outside [{CONTRAST_RANGE[0]:g}, {CONTRAST_RANGE[1]:g}], "
            "where the effect c'beta and its variance overflow or vanish; divide the contrast by a constant (the "
            "t statistic does not depend on its scale)"
        )
    pinv = np.linalg.pinv(X)
    rank = int(np.linalg.matrix_rank(X))
    df = n_subjects - rank
    if df < 1:
        raise InputDataError(
            f"the design has rank {rank} with {n_subjects} subjects: no residual degrees of freedom; "
            "add subjects or remove regressors"
        )
    # the contrast must be estimable: c in the row space of X
    if np.linalg.norm(c - (X.T @ (pinv.T @ c))) > 1e-8 * np.linalg.norm(c):
        raise InputDataError("the contrast is not estimable with this design (it is not in the row space of X)")
    return X, c, pinv, df


def check_design(design, contrast, *, n_subjects: int) -> int:
    """Check a design and contrast before any data are read; return the residual degrees of freedom.

    Parameters
    ----------
    design : array_like, shape (n_subjects, p)
    contrast : array_like, shape (p,)
    n_subjects : int

    Returns
    -------
    int
        ``N - rank(X)``.

    Raises
    ------
    InputDataError
        A wrong shape, NaN, no residual degrees of freedom, a zero or
        non-estimable contrast.
    """
    return _check_design(design, contrast, int(n_subjects))[3]


def _rss_floor(*data):
    """Per point, the residual sum of squares that is rounding of the data's own size
    (:data:`ZERO_VARIANCE_RTOL`): ``(rtol RMS)^2`` summed over the subjects."""
    return ZERO_VARIANCE_RTOL**2 * sum(np.einsum("ij,ij->j", Y, Y) for Y in data)


def _t_from(effect, rss, df, q, *, floor):
    """``effect / se`` with ``se = sqrt(rss / df q)``; 0 (and ``se`` 0) where ``rss <= floor``."""
    rss = np.maximum(rss, 0.0)
    zero = rss <= floor
    se = np.where(zero, 0.0, np.sqrt(rss / df * q))
    t = np.divide(effect, se, out=np.zeros_like(effect), where=~zero)
    return t, se


def glm_contrast(data, design, contrast) -> GLMContrast:
    """Least-squares GLM ``Y = X beta + e`` at every point, t statistic of ``c.T beta``.

    Parameters
    ----------
    data : array_like, shape (N, n)
        One row per subject.
    design : array_like, shape (N, p)
        Design matrix ``X`` (include an intercept column if wanted).
    contrast : array_like, shape (p,)
        Estimable contrast ``c``.

    Returns
    -------
    GLMContrast
    """
    Y = _check_group_data(data, "data", min_rows=2)
    X, c, pinv, df = _check_design(design, contrast, Y.shape[0])
    beta = pinv @ Y
    resid = Y - X @ beta
    rss = np.einsum("ij,ij->j", resid, resid)
    u = c @ pinv
    effect = u @ Y
    t, se = _t_from(effect, rss, df, float(u @ u), floor=_rss_floor(Y))
    return GLMContrast(t=t, df=df, effect=effect, se=se, beta=beta)


@dataclass(frozen=True)
class PermutationResult:
    """A t-map with uncorrected, FWER- and FDR-corrected p-values.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Observed t statistic.
    df : int
        Residual degrees of freedom.
    p_uncorrected : ndarray, shape (n,)
        Parametric p-value of the t distribution with ``df`` degrees of freedom;
        1 (as is ``p_fwer``) where the residual variance is zero, e.g. identical
        subjects (``t`` is 0 there, up to rounding: :data:`ZERO_VARIANCE_RTOL`).
    p_fwer : ndarray, shape (n,)
        Family-wise error corrected p-value from the permutation distribution
        of the maximum statistic: ``(1 + #{b : max_b >= stat(p)}) / (n_perm + 1)``.
    p_fdr : ndarray, shape (n,)
        Benjamini-Hochberg adjusted ``p_uncorrected``.
    max_null : ndarray, shape (n_perm,)
        Maximum statistic of each random permutation.
    threshold : float
        A point is significant at ``alpha`` FWER (``p_fwer <= alpha``) exactly
        when its statistic (``|t|`` for two-sided) exceeds this value, a
        ``1 - alpha`` quantile of ``max_null``; ``inf`` when ``n_perm`` is too
        small for any point to reach ``alpha``.
    alpha : float
    n_perm : int
        Relabellings in the null distribution, the observed one not counted
        (it is added in the p-values): the random permutations drawn, or with
        ``exact`` all other labellings (``n_labellings - 1``).
    seed : int
        Seed of the random permutations (unused when ``exact``).
    tail : str
        ``'two-sided'``, ``'greater'`` or ``'less'``.
    exact : bool
        True when every distinct labelling was enumerated (there were at most
        ``n_perm + 1`` of them): the p-values are those of the exact
        permutation test, with no Monte Carlo error.
    n_labellings : int or float
        Distinct labellings of the design, the observed one included: the
        number of ways to split the subjects into the two groups for
        :func:`two_sample_test` (``C(N_a + N_b, N_a)``), ``N!`` orderings
        for :func:`permutation_test`; ``math.inf`` beyond ``2**63``.
    p_min : float
        Smallest FWER p-value the test can give, whatever the data: with
        ``exact``, the fraction of labellings that give the observed
        statistic for every data set (the observed labelling, and for a
        two-sided test of equal groups its swap: ``2 / C(2 N_a, N_a)``);
        otherwise ``1 / (n_perm + 1)``.
    tfce : ndarray, shape (n,) or None
        With ``tfce=``: the TFCE of the t-map for the tail (two-sided: the
        signed ``TFCE(t+) - TFCE(t-)``).
    p_fwer_tfce : ndarray, shape (n,) or None
        FWER p-value of the TFCE score (``|tfce|`` for two-sided) from the
        permutation distribution of the maximum TFCE score.
    max_null_tfce : ndarray, shape (n_perm,) or None
        Maximum TFCE score of each permutation.
    threshold_tfce : float
        The TFCE score above which ``p_fwer_tfce <= alpha`` (NaN without TFCE).
    """

    t: np.ndarray
    df: int
    p_uncorrected: np.ndarray
    p_fwer: np.ndarray
    p_fdr: np.ndarray
    max_null: np.ndarray
    threshold: float
    alpha: float
    n_perm: int
    seed: int
    tail: str
    exact: bool = False
    n_labellings: int | float = 0
    p_min: float = math.nan
    tfce: np.ndarray | None = None
    p_fwer_tfce: np.ndarray | None = None
    max_null_tfce: np.ndarray | None = None
    threshold_tfce: float = math.nan

    @property
    def significant(self) -> np.ndarray:
        """Points with ``p_fwer <= alpha``, ``(n,)`` bool."""
        return self.p_fwer <= self.alpha




def _stat(t, tail):
    if tail == "two-sided":
        return np.abs(t)
    return t if tail == "greater" else -t


def _check_perm_args(n_perm, seed, tail, alpha):
    if isinstance(n_perm, (bool, np.bool_)) or not isinstance(n_perm, (int, np.integer)):
        raise InputDataError(f"n_perm must be a positive integer, got {n_perm!r}")
    if n_perm < 1:
        raise InputDataError(f"n_perm must be at least 1, got {n_perm}")
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise InputDataError(f"seed must be an integer, got {seed!r}")
    if tail not in TAILS:
        raise InputDataError(f"tail must be one of {TAILS}, got {tail!r}")
    try:
        alpha = float(alpha)
    except (TypeError, ValueError):
        raise InputDataError(f"alpha must be a number in (0, 1), got {alpha!r}") from None
    if not 0 < alpha < 1:
        raise InputDataError(f"alpha must lie in (0, 1), got {alpha}")
    return int(n_perm), int(seed), alpha


@dataclass(frozen=True)
class PermutationPlan:
    """How a permutation test samples the labellings of its design.

    Attributes
    ----------
    exact : bool
        All distinct labellings are enumerated (there are at most
        ``n_perm + 1``).
    n_labellings : int or float
        Distinct labellings, the observed one included (``math.inf`` when
        there are more than ``2**63``).
    n_null : int
        Labellings in the null distribution besides the observed one:
        ``n_labellings - 1`` when ``exact``, else ``n_perm`` random ones.
    """

    exact: bool
    n_labellings: int | float
    n_null: int

    @property
    def null_bytes(self) -> int:
        """Memory of the null distribution of the maximum statistic (8 bytes a labelling)."""
        return 8 * self.n_null


def plan_permutations(n_perm: int, *, n_subjects: int, group_sizes=None, sign_flips: bool = False,
                      memory_budget=None) -> PermutationPlan:
    """Decide between the exact and the Monte Carlo permutation test, and check the memory.

    Parameters
    ----------
    n_perm : int
        Random permutations asked for (``>= 1``).
    n_subjects : int
        Subjects ``N`` (rows of the data).
    group_sizes : (int, int), optional
        ``(N_a, N_b)`` of a two-group design, whose distinct labellings are
        the ``C(N, N_a)`` splits into the groups; without it the labellings
        are the ``N!`` orderings of the subjects.
    sign_flips : bool
        The labellings are the ``2**N`` sign flips of the subjects (a paired
        or one-sample test, :func:`paired_test`).
    memory_budget : int, optional
        Bytes allowed for the null distribution (default
        :func:`hksmooth.solvers.eigen.default_memory_budget`:
        ``HKSMOOTH_MEMORY_BUDGET`` or 4 GiB).

    Returns
    -------
    PermutationPlan
        Exact when the labellings number at most ``n_perm + 1`` (the observed
        one and ``n_perm`` others): enumerating them costs no more than
        drawing ``n_perm`` at random, and gives exact p-values.

    Raises
    ------
    MemoryBudgetError
        The null distribution would not fit in the budget (checked before
        anything is allocated).
    """
    from ..solvers.eigen import default_memory_budget

    n_perm = int(n_perm)
    N = int(n_subjects)
    if sign_flips:
        log_count = N * math.log(2)
        count = (lambda: 2**N)
    elif group_sizes is None:
        log_count = math.lgamma(N + 1)
        count = (lambda: math.factorial(N))
    else:
        na, nb = (int(k) for k in group_sizes)
        if na < 0 or nb < 0 or na + nb != N:
            raise InputDataError(f"group sizes {na} + {nb} do not add up to {N} subjects")
        log_count = math.lgamma(N + 1) - math.lgamma(na + 1) - math.lgamma(nb + 1)
        count = (lambda: math.comb(N, na))
    # the count itself only when it is not astronomical (N! of 1000 subjects has 2568 digits)
    n_labellings = count() if log_count < 63 * math.log(2) else math.inf
    exact = n_labellings <= n_perm + 1
    plan = PermutationPlan(
        exact=exact,
        n_labellings=n_labellings,
        n_null=int(n_labellings) - 1 if exact else n_perm,
    )
    budget = default_memory_budget() if memory_budget is None else int(memory_budget)
    if plan.null_bytes > budget:
        raise MemoryBudgetError(
            f"{plan.n_null} permutations need {_gib(plan.null_bytes)} for the null distribution of the maximum "
            f"statistic (8 bytes each), more than the memory budget of {_gib(budget)}; use at most "
            f"{budget // 8} permutations (HKSMOOTH_MEMORY_BUDGET raises the budget)"
        )
    return plan


def _gib(n_bytes: int) -> str:
    return f"{n_bytes / 1024**3:.3g} GiB" if n_bytes >= 1024**3 else f"{n_bytes / 1024**2:.3g} MiB"


def _labellings(plan: PermutationPlan, N: int, group_sizes, rng, batch: int, sign_flips: bool = False):
    """Batches ``(b, N)`` of permutations: row ``k`` holds the subject placed at position ``k``.

    Exact: every distinct labelling but the observed (identity) one, in a
    fixed order; for two groups one representative per split (the subjects
    of group A first).  Otherwise ``plan.n_null`` random permutations.
    With ``sign_flips`` the rows are signs (+1 or -1) of the subjects:
    every one of the ``2**N`` but all +1, or ``plan.n_null`` random ones.
    """
    if sign_flips and not plan.exact:
        done = 0
        while done < plan.n_null:
            b = min(batch, plan.n_null - done)
            yield 1.0 - 2.0 * rng.integers(0, 2, size=(b, N))
            done += b
        return
    if not plan.exact:
        done = 0
        while done < plan.n_null:
            b = min(batch, plan.n_null - done)
            yield rng.permuted(np.tile(np.arange(N), (b, 1)), axis=1)
            done += b
        return
    if sign_flips:
        source = itertools.product((1.0, -1.0), repeat=N)
    elif group_sizes is None:
        source = itertools.permutations(range(N))
    else:
        na = int(group_sizes[0])
        everyone = set(range(N))
        source = (tuple(a) + tuple(sorted(everyone.difference(a))) for a in itertools.combinations(range(N), na))
    next(source)  # the identity comes first: the observed labelling
    while True:
        rows = list(itertools.islice(source, batch))
        if not rows:
            return
        yield np.asarray(rows, dtype=float if sign_flips else np.intp)


def _t_pvalue(t, df, tail):
    from scipy import stats

    if tail == "two-sided":
        return np.minimum(1.0, 2.0 * stats.t.sf(np.abs(t), df))
    return stats.t.sf(t if tail == "greater" else -t, df)


def permutation_test(
    data,
    design,
    contrast,
    *,
    n_perm: int = 1000,
    seed: int = 0,
    tail: str = "two-sided",
    alpha: float = 0.05,
    client=None,
    tfce=None,
) -> PermutationResult:
    """GLM contrast t-map with permutation max-statistic FWER and BH FDR.

    Permutations follow Freedman and Lane: the data are split into the fit of
    the nuisance model ``Z = X (I - c c^+)`` and its residuals; the residuals
    are permuted across subjects, added back, and the full model is refitted.
    Without nuisance regressors this is the permutation of the subjects; for a
    two-group design it is the relabelling of the groups (an exact test).
    The maximum over points of the statistic (``|t|`` for two-sided) of each
    permutation gives the null distribution that controls the family-wise
    error over the whole domain, whatever the spatial correlation.

    Parameters
    ----------
    data : array_like, shape (N, n)
        One row per subject (smoothed with one basis or operator).
    design : array_like, shape (N, p)
    contrast : array_like, shape (p,)
    n_perm : int
        Number of random permutations (``>= 1``); the observed labelling is
        added, so p-values are multiples of ``1 / (n_perm + 1)``.  When the
        design has at most ``n_perm + 1`` distinct labellings (``N!``
        orderings here; see :func:`plan_permutations`), all of them are
        enumerated instead: the exact permutation test.
    seed : int
        Seed of ``numpy.random.default_rng`` for the permutations.
    tail : {'two-sided', 'greater', 'less'}
    alpha : float
        Level for :attr:`PermutationResult.threshold` and ``significant``.
    client : distributed.Client, optional
        Spread the permutations over this Dask cluster's workers: the
        residuals are sent to each worker once and each task computes the
        maxima of one block of permutations.  The permutations are drawn
        here, from ``seed``, in the same blocks as without a client, so the
        result is identical to the single-process run.
    tfce : TFCE or Domain, optional
        Also threshold-free cluster enhancement of the t-map (a
        :class:`~hksmooth.analysis.tfce.TFCE`, or a domain for its defaults,
        :meth:`TFCE.from_domain <hksmooth.analysis.tfce.TFCE.from_domain>`)
        with FWER p-values from the permutation distribution of the maximum
        TFCE score (``tfce`` and ``p_fwer_tfce`` of the result).

    Returns
    -------
    PermutationResult
        With ``exact``, ``n_labellings`` and ``p_min``, the smallest FWER
        p-value this design can give.

    Raises
    ------
    MemoryBudgetError
        The null distribution (8 bytes a permutation) would exceed the memory
        budget; checked before anything is allocated.
    """
    n_perm, seed, alpha = _check_perm_args(n_perm, seed, tail, alpha)
    Y = _check_group_data(data, "data", min_rows=2)
    X, c, pinv, df = _check_design(design, contrast, Y.shape[0])
    plan = plan_permutations(n_perm, n_subjects=Y.shape[0])
    return _run_permutations(Y, X, c, pinv, df, plan, seed=seed, tail=tail, alpha=alpha, client=client,
                             tfce=_resolve_tfce(tfce, Y.shape[1]))


def _resolve_tfce(tfce, n_points: int):
    if tfce is None:
        return None
    if not isinstance(tfce, TFCE):
        try:
            tfce = TFCE.from_domain(tfce)
        except AttributeError:
            raise InputDataError(f"tfce must be a TFCE or a Domain, got {type(tfce).__name__}") from None
    if tfce.n_points != n_points:
        raise InputDataError(f"TFCE graph has {tfce.n_points} points, the data have {n_points}")
    return tfce


#: seed of the generic probe data that find the labellings equivalent to the observed one
_PROBE_SEED = 20240917


def _run_permutations(Y, X, c, pinv, df, plan, *, seed, tail, alpha, group_sizes=None, client=None,
                      sign_flips=False, tfce=None, floor=None) -> PermutationResult:
    N, n = Y.shape
    t0 = time.perf_counter()
    floor = _rss_floor(Y) if floor is None else floor  # rounding of the data (see ZERO_VARIANCE_RTOL)
    if plan.exact:
        # Two columns of generic (random) data ride along: a labelling whose
        # statistics equal the observed ones on them gives the observed
        # statistic for every data set (the functions differ elsewhere on a
        # set of measure zero), which bounds the smallest attainable p.
        probes = np.random.default_rng(_PROBE_SEED).standard_normal((N, 2))
        Y = np.hstack([Y, probes])
        floor = np.concatenate([floor, _rss_floor(probes)])
    u = c @ pinv  # effect = u @ Y
    q = float(u @ u)  # c.T (X.T X)^+ c
    Ux, sx, _ = np.linalg.svd(X, full_matrices=False)
    Q = Ux[:, : int(np.sum(sx > 1e-10 * max(1.0, float(sx.max()))))]  # orthonormal basis of col(X)
    Z = X @ (np.eye(X.shape[1]) - np.outer(c, c) / float(c @ c))
    Uz, sz, _ = np.linalg.svd(Z, full_matrices=False)
    rank_z = int(np.sum(sz > 1e-10 * max(1.0, sz.max(initial=0.0))))
    Uz = Uz[:, :rank_z]
    Yz = Uz @ (Uz.T @ Y)  # nuisance fit
    Rz = Y - Yz  # nuisance residuals (permuted)
    base_effect = u @ Yz
    total = np.einsum("ij,ij->j", Rz, Rz)

    resid = Y - Q @ (Q.T @ Y)
    t_all, se_all = _t_from(u @ Y, np.einsum("ij,ij->j", resid, resid), df, q, floor=floor)
    stat_all = _stat(t_all, tail)
    t_obs, stat_obs, stat_probe = t_all[:n], stat_all[:n], stat_all[n:]

    # For a permutation P the refitted data are Yz + P Rz.  Since Yz lies in
    # col(X), the effect is u P Rz + u Yz and the residual sum of squares is
    # ||(I - Q Q.T) P Rz||^2 = ||Rz||^2 - ||Q.T P Rz||^2: one product of the
    # (r + 1) x N matrix [u; Q.T] P with Rz per permutation, O(r N n).
    # A sign flip S (diagonal of +-1) takes the place of P.
    W = np.vstack([u[None, :], Q.T])  # (r + 1, N)
    r1 = W.shape[0]
    n_cols = Y.shape[1]
    n_null = plan.n_null
    model = NullModel(W=W, Rz=Rz, base_effect=base_effect, total=total, df=df, q=q, tail=tail, n_points=n,
                      sign_flips=sign_flips, tfce=tfce, floor=floor)
    rng = np.random.default_rng(seed)
    # the same blocks with or without a client: the result does not depend on where they run
    batch = int(max(1, min(max(n_null, 1), _BLOCK_BYTES // (8 * r1 * n_cols), PERMUTATION_BLOCK)))
    blocks = _labellings(plan, N, group_sizes, rng, batch, sign_flips=sign_flips)
    probe = stat_probe if plan.exact else None
    if client is None:
        parts = [null_maxima(perms, model, probe=probe) for perms in blocks]
    else:
        shared = client.scatter(model, broadcast=True, hash=False)  # the residuals go to each worker once
        futures = [client.submit(null_maxima, perms, shared, probe=probe, pure=False) for perms in blocks]
        parts = client.gather(futures)
        logger.info("permutations in %d blocks on %d Dask worker(s)", len(futures),
                    len(client.scheduler_info().get("workers", {})))
    max_null = np.concatenate([p[0] for p in parts]) if parts else np.empty(0)
    n_equivalent = 1 + sum(p[1] for p in parts)  # the observed labelling and those equivalent to it
    p_fwer, threshold = _max_statistic_p(stat_obs, max_null, alpha)
    p_unc = _t_pvalue(t_obs, df, tail)
    # no residual variance: no evidence either way, whatever the tail (t is 0 there)
    flat = se_all[:n] == 0
    p_unc[flat] = 1.0
    p_fwer[flat] = 1.0
    if flat.any():
        logger.info("%d of %d points have zero residual variance (identical subjects up to rounding): t 0, p 1",
                    int(flat.sum()), n)
    p_fdr = fdr_bh(p_unc)
    p_min = n_equivalent / (n_null + 1.0)
    extra = {}
    if tfce is not None:
        tfce_obs = tfce(t_obs, tail=tail)
        max_tfce = np.concatenate([p[2] for p in parts]) if parts else np.empty(0)
        p_tfce, thr_tfce = _max_statistic_p(np.abs(tfce_obs), max_tfce, alpha)
        extra = dict(tfce=tfce_obs, p_fwer_tfce=p_tfce, max_null_tfce=max_tfce, threshold_tfce=thr_tfce)
        logger.info("TFCE (E %g, H %g): max score %.4g, FWER threshold %.4g, %d significant points",
                    tfce.E, tfce.H, float(np.abs(tfce_obs).max()), thr_tfce, int(np.sum(p_tfce <= alpha)))
    if plan.exact:
        sampled = f"exact, all {plan.n_labellings} {'sign flips' if sign_flips else 'labellings'}"
    else:
        sampled = f"{n_null} random {'sign flips' if sign_flips else 'permutations'} (seed {seed})"
    logger.info(
        "permutation test: %d subjects, %d points, df %d, %s (%s): "
        "max stat %.4g, FWER threshold %.4g at alpha %g, %d significant points, smallest attainable p %.4g, %.3f s",
        N,
        n,
        df,
        sampled,
        tail,
        float(stat_obs.max()),
        threshold,
        alpha,
        int(np.sum(p_fwer <= alpha)),
        p_min,
        time.perf_counter() - t0,
    )
    return PermutationResult(
        t=t_obs,
        df=df,
        p_uncorrected=p_unc,
        p_fwer=p_fwer,
        p_fdr=p_fdr,
        max_null=max_null,
        threshold=threshold,
        alpha=alpha,
        n_perm=n_null,
        seed=seed,
        tail=tail,
        exact=plan.exact,
        n_labellings=plan.n_labellings,
        p_min=p_min,
        **extra,
    )


def _max_statistic_p(stat_obs, max_null, alpha):
    """FWER p-values ``(1 + #{b : max_b >= stat(p)}) / (n_null + 1)`` and the threshold at ``alpha``."""
    n_null = max_null.size
    # ties (a relabelling equivalent to the observed one gives the same
    # statistic up to rounding) count as exceedances
    sorted_null = np.sort(max_null)
    tie = 1e-10 * np.maximum(1.0, np.abs(stat_obs))
    count = n_null - np.searchsorted(sorted_null, stat_obs - tie, side="left")
    p_fwer = (1.0 + count) / (n_null + 1.0)
    # p_fwer <= alpha  <=>  count <= K  <=>  stat > the (K+1)-th largest null maximum
    K = int(math.floor(alpha * (n_null + 1) + 1e-9)) - 1
    threshold = float(sorted_null[n_null - K - 1]) if K >= 0 else math.inf
    return p_fwer, threshold


@dataclass(frozen=True, eq=False)
class NullModel:
    """What each permutation of :func:`permutation_test` needs (sent once to each Dask worker).

    For a permutation ``P`` the refitted data are ``Yz + P Rz``: the effect is
    ``u P Rz + u Yz`` and the residual sum of squares
    ``||Rz||^2 - ||Q.T P Rz||^2``, one product of ``W P = [u; Q.T] P`` with ``Rz``.

    Attributes
    ----------
    W : ndarray, shape (r + 1, N)
        ``[u; Q.T]``: the effect row and an orthonormal basis of the design.
    Rz : ndarray, shape (N, n)
        Residuals of the nuisance model (permuted).
    base_effect : ndarray, shape (n,)
        ``u Yz``.
    total : ndarray, shape (n,)
        ``||Rz||^2`` per point.
    df : int
    q : float
        ``c.T (X.T X)^+ c``.
    tail : str
    n_points : int
        Columns of ``Rz`` that are data; the rest (exact tests) are probe
        columns that find the labellings equivalent to the observed one.
    sign_flips : bool
        The rows given to :func:`null_maxima` are signs of the subjects
        (``P`` is the diagonal sign flip), not permutations.
    tfce : TFCE or None
        Also the maximum TFCE score of every permuted t-map.
    floor : ndarray, shape (n_cols,) or None
        Residual sums of squares at or below this are zero (the rounding of the
        data, :data:`ZERO_VARIANCE_RTOL`): t is 0 there.  None: exactly 0.
    """

    W: np.ndarray
    Rz: np.ndarray
    base_effect: np.ndarray
    total: np.ndarray
    df: int
    q: float
    tail: str
    n_points: int = -1
    sign_flips: bool = False
    tfce: TFCE | None = None
    floor: np.ndarray | None = None


def null_maxima(perms, model: NullModel, *, probe=None):
    """Maximum statistic over the data points of each permutation in a block.

    Parameters
    ----------
    perms : ndarray, shape (b, N)
        One permutation of the subjects per row (integers), or with
        ``model.sign_flips`` one vector of signs (+1 or -1).
    model : NullModel
    probe : ndarray, optional
        The observed statistics of the probe columns (exact tests).

    Returns
    -------
    maxima : ndarray, shape (b,)
    n_equivalent : int
        Permutations of the block whose probe statistics equal ``probe``
        (labellings equivalent to the observed one); 0 without a probe.
    tfce_maxima : ndarray, shape (b,) or None
        Maximum TFCE score (``|TFCE|`` for two-sided) of each permuted t-map
        when ``model.tfce`` is set.
    """
    b, N = perms.shape
    W = model.W
    n_cols = model.Rz.shape[1]
    n = n_cols if model.n_points < 0 else model.n_points
    r1 = W.shape[0]
    if model.sign_flips:
        WP = (W[None, :, :] * np.asarray(perms, dtype=float)[:, None, :]).reshape(b * r1, N)
    else:
        inv = np.argsort(perms, axis=1)
        WP = W[:, inv].transpose(1, 0, 2).reshape(b * r1, N)  # rows of W P, permutation by permutation
    prod = (WP @ model.Rz).reshape(b, r1, n_cols)
    eff = prod[:, 0] + model.base_effect  # (b, n_cols)
    fitted = prod[:, 1:]
    rss = np.maximum(model.total - np.einsum("brj,brj->bj", fitted, fitted), 0.0)
    t_b, _ = _t_from(eff, rss, model.df, model.q, floor=0.0 if model.floor is None else model.floor)
    s_b = _stat(t_b, model.tail)
    n_equivalent = 0
    if probe is not None:
        same = np.abs(s_b[:, n:] - probe) <= 1e-9 * np.maximum(1.0, np.abs(probe))
        n_equivalent = int(np.sum(same.all(axis=1)))
    tfce_max = None
    if model.tfce is not None:
        tfce_max = np.abs(model.tfce(t_b[:, :n], tail=model.tail)).max(axis=1)
    return s_b[:, :n].max(axis=1), n_equivalent, tfce_max


def two_sample_test(a, b, *, n_perm: int = 1000, seed: int = 0, tail: str = "two-sided", alpha: float = 0.05,
                    client=None, tfce=None):
    """Two-sample t-map (A minus B) with permutation FWER and BH FDR p-values.

    The design is the two group indicators with contrast ``(1, -1)``; the t
    statistic equals :func:`two_sample_t` and the permutations relabel the
    subjects (see :func:`permutation_test`).  When there are at most
    ``n_perm + 1`` ways to split the subjects into groups of ``N_a`` and
    ``N_b`` (``C(N_a + N_b, N_a)``: 70 for 4 and 4 subjects), every split is
    enumerated once: the exact test, whose FWER p-values are multiples of
    ``1 / C(N_a + N_b, N_a)`` and at least ``p_min`` of the result.

    Parameters
    ----------
    a : array_like, shape (N_a, n), ``N_a >= 2``
    b : array_like, shape (N_b, n), ``N_b >= 2``
    n_perm, seed, tail, alpha, client, tfce
        As in :func:`permutation_test`.

    Returns
    -------
    PermutationResult
    """
    n_perm, seed, alpha = _check_perm_args(n_perm, seed, tail, alpha)
    A = _check_group_data(a, "group A", min_rows=2)
    B = _check_group_data(b, "group B", min_rows=2)
    if A.shape[1] != B.shape[1]:
        raise InputDataError(f"groups have different numbers of points: {A.shape[1]} and {B.shape[1]}")
    na, nb = A.shape[0], B.shape[0]
    X = np.zeros((na + nb, 2))
    X[:na, 0] = 1.0
    X[na:, 1] = 1.0
    Y = np.vstack([A, B])
    X, c, pinv, df = _check_design(X, [1.0, -1.0], na + nb)
    plan = plan_permutations(n_perm, n_subjects=na + nb, group_sizes=(na, nb))
    return _run_permutations(Y, X, c, pinv, df, plan, seed=seed, tail=tail, alpha=alpha, group_sizes=(na, nb),
                             client=client, tfce=_resolve_tfce(tfce, Y.shape[1]))


def paired_test(a, b, *, n_perm: int = 1000, seed: int = 0, tail: str = "two-sided", alpha: float = 0.05,
                client=None, tfce=None) -> PermutationResult:
    """Paired t-map (A minus B) with sign-flip permutation FWER and BH FDR p-values.

    The statistic is the one-sample t of the differences ``d = a - b``
    (:func:`paired_t`, ``scipy.stats.ttest_rel``), ``df = N - 1``.  Under the
    null hypothesis the differences are symmetric about 0, so the
    permutations flip the sign of each subject's difference.  When
    ``2**N <= n_perm + 1`` every one of the ``2**N`` sign flips is
    enumerated once (the exact test; p-values are multiples of ``2**-N``,
    at least ``2 / 2**N`` two-sided since flipping every sign keeps ``|t|``);
    otherwise ``n_perm`` random flips drawn from ``seed``.  The FWER comes
    from the distribution of the maximum statistic over the domain, as for
    :func:`two_sample_test`.

    Parameters
    ----------
    a, b : array_like, shape (N, n)
        Row ``i`` of both is subject ``i`` in conditions A and B (``N >= 2``).
    n_perm, seed, tail, alpha, client, tfce
        As in :func:`permutation_test`.

    Returns
    -------
    PermutationResult
        ``n_labellings`` is ``2**N``.
    """
    n_perm, seed, alpha = _check_perm_args(n_perm, seed, tail, alpha)
    A, B, D = _check_pairs(a, b)
    N = D.shape[0]
    X, c, pinv, df = _check_design(np.ones((N, 1)), [1.0], N)
    plan = plan_permutations(n_perm, n_subjects=N, sign_flips=True)
    return _run_permutations(D, X, c, pinv, df, plan, seed=seed, tail=tail, alpha=alpha, client=client,
                             sign_flips=True, tfce=_resolve_tfce(tfce, D.shape[1]), floor=_rss_floor(A, B))


def fdr_bh(p_values) -> np.ndarray:
    """Benjamini-Hochberg adjusted p-values (q-values of the step-up procedure).

    ``q_(i) = min_{j >= i} min(1, m p_(j) / j)`` for the sorted p-values; a
    point is an FDR discovery at level ``q`` when ``q_i <= q``.

    Parameters
    ----------
    p_values : array_like, any shape
        Values in ``[0, 1]`` (NaN is not allowed).

    Returns
    -------
    ndarray, shape of ``p_values``
    """
    p = np.asarray(p_values, dtype=float)
    flat = p.ravel()
    if flat.size == 0:
        return p.copy()
    if not np.all(np.isfinite(flat)) or flat.min() < 0 or flat.max() > 1:
        raise InputDataError("p-values must be finite and lie in [0, 1]")
    m = flat.size
    order = np.argsort(flat, kind="mergesort")
    ranked = flat[order] * m / np.arange(1, m + 1)
    adjusted = np.minimum.accumulate(ranked[::-1])[::-1]
    out = np.empty(m)
    out[order] = np.minimum(adjusted, 1.0)
    return out.reshape(p.shape)


