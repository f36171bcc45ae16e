"""``method='auto'``: its rules on top of the cost estimates, and the exact method's low-mode switch.

The estimates themselves are calibrated by ``benchmarks/bench_auto.py``
(timings are not tests); here the decisions taken from given estimates:
spectral only on a clear win and within the memory rule, ties and
both-infeasible to exact, never a method the memory budget refuses, and the
exact method's switch to the low modes only where they are estimated cheaper.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import hksmooth as hk
from hksmooth import smoothing
from hksmooth.solvers import exact as exact_module


@pytest.fixture(scope="module")
def sphere(icosphere):
    return hk.Domain.from_mesh(*icosphere(1.0, 3))


def _with_costs(monkeypatch, **given):
    real = smoothing.estimate_method_costs

    def costs(*args, **kwargs):
        c = dict(real(*args, **kwargs))
        c.update(given)
        return c

    monkeypatch.setattr(smoothing, "estimate_method_costs", costs)


@pytest.mark.parametrize("spectral, exact, want", [
    (1.0, 10.0, "spectral"),  # a clear win
    (9.0, 10.0, "exact"),  # within the margin: a tie goes to exact
    (10.0, 10.0, "exact"),
    (math.inf, math.inf, "exact"),  # both infeasible: never spectral
    (math.inf, 1.0, "exact"),
])
def test_spectral_needs_a_clear_win(sphere, monkeypatch, spectral, exact, want):
    _with_costs(monkeypatch, spectral_s=spectral, exact_s=exact, spectral_bytes=10**6, exact_bytes=10**6)
    assert smoothing.choose_method(sphere, 0.1)[0] == want


def test_spectral_needs_its_memory_within_reach(sphere, monkeypatch):
    big = 4 * smoothing.AUTO_MEMORY_FLOOR
    _with_costs(monkeypatch, spectral_s=1.0, exact_s=10.0, spectral_bytes=big, exact_bytes=big // 8)
    method, reason = smoothing.choose_method(sphere, 0.1)
    assert method == "exact" and "memory" in reason
    _with_costs(monkeypatch, spectral_s=1.0, exact_s=10.0, spectral_bytes=big, exact_bytes=big // 3)
    assert smoothing.choose_method(sphere, 0.1)[0] == "spectral"
    # below the floor the ratio does not matter
    _with_costs(monkeypatch, spectral_s=1.0, exact_s=10.0, spectral_bytes=10**6, exact_bytes=10**3)
    assert smoothing.choose_method(sphere, 0.1)[0] == "spectral"
    # a cached basis is read, not solved: the memory rule does not apply
    _with_costs(monkeypatch, spectral_s=0.0, exact_s=10.0, spectral_bytes=big, exact_bytes=1, cached=True)
    assert smoothing.choose_method(sphere, 0.1)[0] == "spectral"


def test_auto_never_chooses_what_the_memory_budget_refuses(sphere, monkeypatch):
    """The issue's failure: auto chose spectral and the budget then refused it (exit 2)."""
    monkeypatch.setenv("HKSMOOTH_MEMORY_BUDGET", "1K")
    for sigma in (1e-3, 0.05, 1.0, 50.0):
        method, _ = smoothing.choose_method(sphere, sigma)
        assert method == "exact"
        out = hk.heat_kernel_smooth(np.ones(sphere.n_points), sphere, sigma)  # runs, no MemoryBudgetError
        np.testing.assert_allclose(out, 1.0, atol=1e-5)


def test_the_exact_method_takes_the_low_modes_only_where_cheaper(icosphere, monkeypatch):
    """Above LOWMODE_MIN_DEGREE the exact method compares the Chebyshev steps with an eigen-solve."""
    sphere = hk.Domain.from_mesh(*icosphere(1.0, 5))  # 10,242 vertices: a sparse eigen-solve
    sigma = 1e3  # degree ~ sqrt(sigma lambda_max): thousands, while 6 modes survive
    deg = int(exact_module.ExactHeatSmoother(sphere).degree(sigma, 1e-6)[0][0])
    assert deg > exact_module.LOWMODE_MIN_DEGREE
    path, seconds = exact_module.exact_path(sphere, deg, sigma, 1e-6)
    assert path == "lowmodes"  # a few modes cost less than thousands of steps
    x = np.random.default_rng(0).standard_normal(sphere.n_points)
    out, info = hk.heat_kernel_smooth(x, sphere, sigma, method="exact", return_info=True)
    assert info.method == "exact-lowmodes"
    mean = (sphere.point_masses @ x) / sphere.measure
    np.testing.assert_allclose(out, mean, atol=1e-6 * np.abs(x).max())
    # with steps cheap enough, the Chebyshev path is kept at the same degree
    monkeypatch.setattr(type(sphere), "exact_step_seconds", lambda self, lumped=None: 1e-15)
    assert exact_module.exact_path(sphere, deg, sigma, 1e-6)[0] == "chebyshev"
    # below the threshold the low modes are never considered
    assert exact_module.exact_path(sphere, exact_module.LOWMODE_MIN_DEGREE, sigma, 1e-6)[0] == "chebyshev"
