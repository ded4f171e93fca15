"""One contract every optimiser behind :func:`fem.optim.optimizers.minimize` passes, in the manner of ``ModelContract``.

The methods are discovered from the code (:data:`fem.optim.optimizers.METHODS`, which must list every optimiser
the optimisation loop offers, :data:`fem.optim.optimize.OPTIMIZERS`), so a new method runs the whole contract:

* on a convex quadratic with one active linear constraint and both bounds active somewhere, the method
  reaches the known optimum (from a feasible and from an infeasible start) and says ``converged``;
* every point it evaluates lies in the box ``[xmin, xmax]``, also for bounds that differ per variable;
* a move limit is either honoured (no evaluated point moves further than ``move * (xmax - xmin)``) or
  refused as an unknown option, never silently ignored;
* it reports its status: ``max_iter`` after exactly ``max_iter`` iterations, ``stopped`` when the callback
  asks, ``converged`` with a reason; the result's ``f0`` and ``fval`` are those of its ``x`` and
  ``n_evaluations`` counts the calls of ``evaluate``.
"""

from __future__ import annotations

import numpy as np
import pytest

from fem.errors import FemError
from fem.optim.optimize import OPTIMIZERS
from fem.optim.optimizers import METHODS, STATUSES, OptimizeResult, minimize

#: min sum (x - T)^2 s.t. sum x <= V, 0 <= x <= 1: x = clip(T - mu, 0, 1) with sum x = V, which for
#: mu = 1/3 keeps x_0 at its upper bound, x_4 and x_5 at the lower one and x_1..x_3 inside.
T = np.array([1.4, 1.2, 0.7, 0.5, 0.3, -0.4])
V = 2.4
X_STAR = np.array([1.0, 1.2 - 1 / 3, 0.7 - 1 / 3, 0.5 - 1 / 3, 0.0, 0.0])
F_STAR = float(np.sum((X_STAR - T) ** 2))


def kkt_optimum(xmin: np.ndarray, xmax: np.ndarray) -> np.ndarray:
    """The optimum of the quadratic in another box: ``clip(T - mu, xmin, xmax)`` summing to V (bisection on mu)."""
    lo, hi = 0.0, 10.0
    for _ in range(200):
        mu = 0.5 * (lo + hi)
        lo, hi = (mu, hi) if np.clip(T - mu, xmin, xmax).sum() > V else (lo, mu)
    return np.clip(T - 0.5 * (lo + hi), xmin, xmax)

STARTS = {"feasible": np.full(6, 0.2), "on-the-constraint": np.full(6, 0.4), "infeasible": np.full(6, 0.5)}

class Recorder:
    """The quadratic as ``evaluate``, recording every point it is called at."""

    def __init__(self) -> None:
        self.points: list[np.ndarray] = []

    def __call__(self, x: np.ndarray) -> tuple:
        self.points.append(np.array(x, dtype=float))
        return quadratic(x)


def quadratic(x: np.ndarray) -> tuple:
    return float(np.sum((x - T) ** 2)), 2.0 * (x - T), np.array([x.sum() - V]), np.ones((1, x.size))


@pytest.fixture(params=METHODS)
def method(request) -> str:
    if request.param.startswith("nlopt"):
        pytest.importorskip("nlopt")
    return request.param


def test_the_contract_covers_every_optimiser_the_loop_offers():
    assert set(OPTIMIZERS) == set(METHODS) and len(METHODS) >= 3


@pytest.mark.parametrize("start", list(STARTS))
def test_reaches_the_known_optimum_of_a_convex_quadratic_with_a_linear_constraint(method, start):
    evaluate = Recorder()
    res = minimize(evaluate, STARTS[start], 0.0, 1.0, method=method, max_iter=300)
    assert isinstance(res, OptimizeResult) and res.method == method
    assert res.status == "converged" and res.reason, (res.status, res.reason)
    assert np.abs(res.x - X_STAR).max() <= 1e-3, res.x
    assert res.max_constraint <= 1e-6
    assert -1e-6 <= res.f0 - F_STAR <= 1e-5
    assert res.f0 < quadratic(STARTS[start])[0]  # it decreased


def test_every_evaluated_point_lies_in_the_box(method):
    xmin = np.array([0.0, 0.1, -0.5, 0.2, 0.05, -1.0])
    xmax = np.array([0.9, 1.0, 0.5, 0.6, 1.0, 0.3])
    x0 = 0.5 * (xmin + xmax)
    evaluate = Recorder()
    res = minimize(evaluate, x0, xmin, xmax, method=method, max_iter=60)
    points = np.array(evaluate.points)
    assert len(points) == res.n_evaluations >= 2
    assert np.all(points >= xmin) and np.all(points <= xmax)
    assert np.all(res.x >= xmin) and np.all(res.x <= xmax)
    np.testing.assert_allclose(kkt_optimum(np.zeros(6), np.ones(6)), X_STAR, atol=1e-12)
    # in this box x_0, x_1 end at their upper bounds and x_5 inside
    best = kkt_optimum(xmin, xmax)
    assert best[0] == xmax[0] and best[1] == xmax[1] and xmin[5] < best[5] < xmax[5]
    assert np.abs(res.x - best).max() <= 1e-3, (res.x, best)


def test_a_move_limit_is_honoured_or_refused_never_ignored(method):
    evaluate = Recorder()
    move = 0.05
    try:
        res = minimize(evaluate, STARTS["feasible"], 0.0, 1.0, method=method, max_iter=30,
                       options={"move": move})
    except FemError as exc:
        assert "unknown option(s) ['move']" in str(exc) and method != "mma"  # our MMA has one
        return
    steps = np.abs(np.diff(np.array(evaluate.points), axis=0)).max(axis=1)
    assert len(steps) == res.iterations and steps.max() <= move * (1.0 - 0.0) + 1e-12, steps.max()
    assert steps.max() >= 0.9 * move  # the limit bites on this problem (x_0 must travel 0.8)


def test_stops_at_max_iter_and_says_so(method):
    evaluate = Recorder()
    res = minimize(evaluate, STARTS["feasible"], 0.0, 1.0, method=method, max_iter=3, options={"xtol": 0.0})
    assert res.status == "max_iter" and "max_iter" in res.reason
    assert res.iterations == 3 and res.n_evaluations == len(evaluate.points) == 4


def test_stops_when_the_callback_asks_and_says_so(method):
    seen: list[int] = []

    def callback(iteration, x, f0, fval):
        seen.append(iteration)
        assert f0 == pytest.approx(quadratic(x)[0]) and fval.shape == (1,)
        return iteration == 2

    evaluate = Recorder()
    res = minimize(evaluate, STARTS["feasible"], 0.0, 1.0, method=method, max_iter=50, callback=callback)
    assert res.status == "stopped" and "callback" in res.reason
    assert seen == [1, 2] and res.iterations == 2 and res.n_evaluations == len(evaluate.points) == 3


def test_the_result_is_consistent_with_its_point(method):
    evaluate = Recorder()
    res = minimize(evaluate, STARTS["feasible"], 0.0, 1.0, method=method, max_iter=300)
    assert res.status in STATUSES
    assert res.n_evaluations == len(evaluate.points) and res.iterations == res.n_evaluations - 1
    f0, _, fval, _ = quadratic(res.x)
    assert res.f0 == f0 and np.array_equal(res.fval, fval)
    assert any(np.array_equal(res.x, p) for p in evaluate.points)  # a point it evaluated, not an extrapolation


def test_a_start_outside_the_box_and_unknown_options_are_refused(method):
    with pytest.raises(FemError, match="x0 must lie inside"):
        minimize(quadratic, np.full(6, 1.5), 0.0, 1.0, method=method, max_iter=5)
    with pytest.raises(FemError, match=r"unknown option\(s\) \['bogus'\]"):
        minimize(quadratic, STARTS["feasible"], 0.0, 1.0, method=method, max_iter=5, options={"bogus": 1})
