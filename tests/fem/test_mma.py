"""MMA (own and NLopt's) on problems with known optima, checkpointing, cost and errors."""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.optimize import minimize as scipy_minimize

from fem.errors import FemError
from fem.optim.mma import MMA
from fem.optim.mma_subproblem import Subproblem, _InteriorPoint, solve_subproblem
from fem.optim.nlopt_mma import NloptCCSA, _Evaluations
from fem.optim.optimizers import METHODS, minimize
from fem.optim.problems import compliance_like

# --- the test problems of docs/peer-checks.md, section 3 ----------------------------------------
SPHERE_CENTRES = np.array([[5.0, 2.0, 1.0], [3.0, 4.0, 3.0]])
CANTILEVER_W = np.array([61.0, 37.0, 19.0, 7.0, 1.0])


def two_spheres(x):
    """min |x|^2 s.t. x inside two spheres of radius 3; 0 <= x <= 5."""
    diff = x - SPHERE_CENTRES
    return x @ x, 2.0 * x, np.sum(diff**2, axis=1) - 9.0, 2.0 * diff


def cantilever(x):
    """Svanberg's 5-segment cantilever: min weight s.t. tip deflection <= 1; 1 <= x <= 10."""
    return 0.0624 * x.sum(), np.full(5, 0.0624), np.array([np.sum(CANTILEVER_W / x**3) - 1.0]), \
        (-3.0 * CANTILEVER_W / x**4)[None, :]


PROBLEMS = {
    "two_spheres": (two_spheres, np.array([4.0, 3.0, 2.0]), 0.0, 5.0, 8.7702,
                    np.array([2.0175, 1.7800, 1.2375])),
    "cantilever": (cantilever, np.full(5, 5.0), 1.0, 10.0, 1.3400,
                   np.array([6.016, 5.309, 4.494, 3.502, 2.153])),
}


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", list(PROBLEMS))
def test_known_optimum_is_reached(name, method):
    evaluate, x0, lo, hi, f_star, x_star = PROBLEMS[name]
    res = minimize(evaluate, x0, lo, hi, method=method, max_iter=200)
    assert res.status == "converged", res.reason
    assert res.f0 == pytest.approx(f_star, rel=1e-3)
    np.testing.assert_allclose(res.x, x_star, atol=1e-2)
    assert res.max_constraint <= 1e-6
    assert res.method == method
    assert res.n_evaluations >= res.iterations + 1 >= 2


def run_mma(evaluate, x, mma, steps):
    iterates = []
    for _ in range(steps):
        x = mma.step(x, *evaluate(x))
        iterates.append(x)
    return iterates


def test_ask_tell_iterates_respect_box_and_move_limit():
    evaluate, x0, lo, hi, *_ = PROBLEMS["cantilever"]
    mma = MMA(5, 1, lo, hi, move=0.1)
    x = x0
    for _ in range(15):
        xnew = mma.step(x, *evaluate(x))
        assert np.all(xnew >= lo) and np.all(xnew <= hi)
        assert np.max(np.abs(xnew - x)) <= 0.1 * (hi - lo) * (1 + 1e-12)
        x = xnew
    assert mma.iteration == 15
    assert mma.last_solution.residual_max < 1e-6


def test_state_dict_resume_is_bit_identical(tmp_path):
    evaluate, x0, lo, hi, *_ = PROBLEMS["two_spheres"]
    reference = run_mma(evaluate, x0, MMA(3, 2, lo, hi), 12)

    first = MMA(3, 2, lo, hi)
    head = run_mma(evaluate, x0, first, 5)
    np.savez(tmp_path / "mma.npz", **first.state_dict())
    with np.load(tmp_path / "mma.npz") as saved:
        resumed = MMA(3, 2, lo, hi)
        resumed.load_state_dict(dict(saved))
    assert resumed.iteration == 5
    tail = run_mma(evaluate, head[-1], resumed, 7)
    for a, b in zip(reference, head + tail, strict=True):
        assert np.array_equal(a, b)
    # The saved state matters: a fresh optimiser continuing from x5 takes another path.
    fresh = run_mma(evaluate, head[-1], MMA(3, 2, lo, hi), 1)
    assert not np.array_equal(fresh[0], reference[5])


def test_minimize_continues_a_run_restored_from_its_state(tmp_path):
    """The one MMA loop (MMA.minimize, also behind optimizers.minimize and the design loop) resumes exactly."""
    evaluate, x0, lo, hi, *_ = PROBLEMS["two_spheres"]
    whole = MMA(3, 2, lo, hi, xtol=0.0).minimize(evaluate, x0, max_iter=12)
    first = MMA(3, 2, lo, hi, xtol=0.0)
    head = first.minimize(evaluate, x0, max_iter=5)
    np.savez(tmp_path / "mma.npz", **first.state_dict())
    resumed = MMA(3, 2, lo, hi, xtol=0.0)
    with np.load(tmp_path / "mma.npz") as saved:
        resumed.load_state_dict(dict(saved))
    tail = resumed.minimize(evaluate, head.x, max_iter=7)
    assert head.status == tail.status == whole.status == "max_iter"
    assert resumed.iteration == whole.iterations == 12
    assert np.array_equal(tail.x, whole.x) and tail.f0 == whole.f0
    # the restored state matters: a fresh optimiser continuing from x5 ends elsewhere
    fresh = MMA(3, 2, lo, hi, xtol=0.0).minimize(evaluate, head.x, max_iter=7)
    assert not np.array_equal(fresh.x, whole.x)


def test_state_dict_is_plain_arrays_and_ints():
    mma = MMA(4, 1, 0.0, 1.0)
    state = mma.state_dict()
    assert isinstance(state["iteration"], int)
    assert all(isinstance(state[k], np.ndarray) and state[k].shape == (4,) for k in state if k != "iteration")
    state["low"][:] = 7.0  # a copy: the optimiser is unaffected
    assert np.all(np.isnan(mma.state_dict()["low"]))


# --- the subproblem solver ----------------------------------------------------------------
def random_subproblem(n, m, seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.3, 0.7, n)
    low, upp = x - 0.5, x + 0.5
    alpha, beta = np.maximum(0.0, x - 0.2), np.minimum(1.0, x + 0.2)
    p0, q0 = rng.uniform(0.01, 1.0, n) * 0.25, rng.uniform(0.01, 1.0, n) * 0.25
    P, Q = rng.uniform(0.0, 1.0, (m, n)) * 0.25, rng.uniform(0.0, 1.0, (m, n)) * 0.25
    x_feasible = rng.uniform(alpha, beta)
    b = P @ (1 / (upp - x_feasible)) + Q @ (1 / (x_feasible - low)) + 0.01  # feasible, some active
    return Subproblem(low, upp, alpha, beta, p0, q0, P, Q, b, 1.0, np.zeros(m), np.full(m, 1000.0),
                      np.ones(m))


@pytest.mark.parametrize(("n", "m"), [(8, 2), (2, 5)])  # the m x m and the n x n reduced systems
def test_subproblem_matches_scipy(n, m):
    sp = random_subproblem(n, m, seed=n + m)
    sol = solve_subproblem(sp, epsimin=1e-10)

    def objective(x):
        return np.sum(sp.p0 / (sp.upp - x) + sp.q0 / (x - sp.low))

    def slack(x):
        return sp.b - (sp.P @ (1 / (sp.upp - x)) + sp.Q @ (1 / (x - sp.low)))

    ref = scipy_minimize(objective, 0.5 * (sp.alpha + sp.beta), method="SLSQP",
                         bounds=list(zip(sp.alpha, sp.beta, strict=True)),
                         constraints=[{"type": "ineq", "fun": slack}], options={"ftol": 1e-14, "maxiter": 500})
    assert ref.success
    assert np.max(sol.y) < 1e-6 and sol.z < 1e-6  # the subproblem is feasible: no artificial variables
    assert np.min(slack(sol.x)) > -1e-7
    assert objective(sol.x) == pytest.approx(objective(ref.x), rel=1e-7)
    np.testing.assert_allclose(sol.x, ref.x, atol=1e-5)
    assert sol.residual_max < 1e-9
    assert np.max(sol.lam) > 1e-2  # a constraint is active, so the test exercises the multipliers


@pytest.mark.parametrize(("n", "m"), [(40, 3), (2, 5)])  # the m x m and the n x n reduced systems
@pytest.mark.parametrize("eps", [1.0, 1e-3])
def test_newton_direction_solves_the_linearised_kkt_system(n, m, eps):
    # The exact Newton direction d of F(w) = 0 has dF/dt (w + t d) = -F(w) in every component.
    ip = _InteriorPoint(random_subproblem(n, m, seed=3))
    ip.start()
    ip.evaluate(ip.cur, eps)
    ip.try_step(0.5 * ip.direction(eps), eps)  # move off the starting point to a generic one
    ip.accept()
    ip.direction(eps)

    def residual_blocks(pt):
        return [pt.rex.copy(), pt.rexsi.copy(), pt.reeta.copy(), pt.rsmall.copy()]

    r0 = residual_blocks(ip.cur)
    t = 1e-5
    ip.try_step(t, eps)
    r_plus = residual_blocks(ip.trial)
    ip.try_step(-t, eps)
    r_minus = residual_blocks(ip.trial)
    for r, rp, rm in zip(r0, r_plus, r_minus, strict=True):
        derivative = (rp - rm) / (2 * t)
        assert np.max(np.abs(derivative + r)) <= 1e-8 * max(1.0, np.max(np.abs(r)))


def compliance_like_step(n, repeats=3):
    """One MMA step on the compliance-like problem (:func:`fem.optim.problems.compliance_like`).

    min mean(w / (1e-3 + x^3)) s.t. three weighted means of x below bounds, 0 <= x <= 1: the
    scaling of density-based topology optimisation (functions O(1), sensitivities O(1/n)).
    Returns the best time of ``repeats`` runs in seconds and the Newton steps taken.
    """
    x, values = compliance_like(n)
    best = np.inf
    for _ in range(repeats):
        mma = MMA(n, 3, 0.0, 1.0)
        start = time.perf_counter()
        xnew = mma.step(x, *values)
        best = min(best, time.perf_counter() - start)
    sol = mma.last_solution
    assert sol.residual_max < 1e-6 and np.max(sol.y) < 1e-6  # solved, constraints met without y
    assert sol.lam[0] > 1.0  # the volume constraint is active
    assert np.all(np.abs(xnew - x) <= 0.2 + 1e-12)
    return best, sol.newton_iterations


def test_step_at_1e5_variables_solves_the_subproblem():
    # the speed of this step is measured in experiments/bench/mma_geometry.py, not here
    _, newton = compliance_like_step(100_000, repeats=1)
    assert newton < 200


@pytest.mark.parametrize(("n", "m", "size"), [(50, 3, 4), (2, 4, 3)])
def test_newton_system_is_reduced(monkeypatch, n, m, size):
    sizes = []
    solve = np.linalg.solve

    def recording_solve(K, rhs):
        sizes.append(K.shape)
        return solve(K, rhs)

    monkeypatch.setattr(np.linalg, "solve", recording_solve)
    solve_subproblem(random_subproblem(n, m, seed=1))
    assert sizes and set(sizes) == {(size, size)}  # (m+1) x (m+1), or (n+1) x (n+1) when n < m


# --- function interface: stopping, callback, caching --------------------------------------
def box_quadratic(target):
    def evaluate(x):
        return float(np.sum((x - target) ** 2)), 2.0 * (x - target), np.zeros(0), np.zeros((0, x.size))

    return evaluate


@pytest.mark.parametrize("method", METHODS)
def test_unconstrained_problem_with_optimum_on_the_box(method):
    target = np.array([-0.5, 1.5, -2.0, 1.2])
    res = minimize(box_quadratic(target), np.full(4, 0.5), 0.0, 1.0, method=method, max_iter=100)
    assert res.status == "converged"
    np.testing.assert_allclose(res.x, np.clip(target, 0.0, 1.0), atol=1e-4)
    assert res.fval.shape == (0,)


@pytest.mark.parametrize("method", ["nlopt_mma", "nlopt_ccsaq"])
def test_nlopt_reaches_an_interior_optimum(method):
    # Plain MMA ends in a 2-cycle of about 0.01 box widths here (its asymptotes cannot come
    # closer); the conservative variants converge.
    target = np.array([-0.5, 0.3, 0.7, 1.5])
    res = minimize(box_quadratic(target), np.full(4, 0.5), 0.0, 1.0, method=method, max_iter=200,
                   options={"xtol": 1e-7})
    np.testing.assert_allclose(res.x, np.clip(target, 0.0, 1.0), atol=1e-4)


@pytest.mark.parametrize("method", METHODS)
def test_max_iter_stops(method):
    evaluate, x0, lo, hi, *_ = PROBLEMS["cantilever"]
    res = minimize(evaluate, x0, lo, hi, method=method, max_iter=3)
    assert res.status == "max_iter"
    assert res.iterations == 3
    assert res.n_evaluations == 4


@pytest.mark.parametrize("method", METHODS)
def test_callback_stops_and_sees_every_iteration(method):
    evaluate, x0, lo, hi, *_ = PROBLEMS["two_spheres"]
    seen = []

    def callback(it, x, f0, fval):
        seen.append((it, f0))
        return it == 4

    res = minimize(evaluate, x0, lo, hi, method=method, max_iter=50, callback=callback)
    assert res.status == "stopped"
    assert [it for it, _ in seen] == [1, 2, 3, 4]
    assert res.iterations == 4 and res.n_evaluations == 5


@pytest.mark.parametrize("method", ["nlopt_mma", "nlopt_ccsaq"])
def test_nlopt_evaluates_each_point_once(method):
    evaluate, x0, lo, hi, *_ = PROBLEMS["two_spheres"]
    points = []

    def counted(x):
        points.append(x.copy())
        return evaluate(x)

    res = minimize(counted, x0, lo, hi, method=method, max_iter=200)
    assert res.n_evaluations == len(points)
    assert len({p.tobytes() for p in points}) == len(points)  # objective and constraints share a call


def test_nlopt_passes_inner_options():
    opt = NloptCCSA(3, 2, 0.0, 5.0, inner_maxeval=7, dual_ftol_rel=1e-9)
    built = opt._build(_Evaluations(two_spheres, 2, 0.0, None), max_iter=10)
    assert built.get_param("inner_maxeval", -1) == 7
    assert built.get_param("dual_ftol_rel", -1) == 1e-9
    assert built.get_maxeval() == 11


@pytest.mark.parametrize("method", METHODS)
def test_errors_of_evaluate_propagate_unchanged(method):
    evaluate, x0, lo, hi, *_ = PROBLEMS["two_spheres"]
    calls = []

    def failing(x):
        calls.append(1)
        if len(calls) == 3:
            raise KeyError("boom")
        return evaluate(x)

    with pytest.raises(KeyError, match="boom"):
        minimize(failing, x0, lo, hi, method=method, max_iter=50)


# --- errors a user can make -----------------------------------------------------------------
@pytest.mark.parametrize("move", [0.0, -0.1, 1.5, float("nan"), "big"])
def test_bad_move_limit(move):
    with pytest.raises(FemError, match="move"):
        MMA(3, 1, 0.0, 1.0, move=move)


def test_move_limit_of_whole_box_is_allowed():
    assert MMA(3, 1, 0.0, 1.0, move=1.0).move == 1.0


@pytest.mark.parametrize(
    ("field", "args"),
    [
        ("x", (np.zeros(4), 0.0, np.zeros(3), np.zeros(2), np.zeros((2, 3)))),
        ("df0dx", (np.zeros(3), 0.0, np.zeros(4), np.zeros(2), np.zeros((2, 3)))),
        ("fval", (np.zeros(3), 0.0, np.zeros(3), np.zeros(1), np.zeros((2, 3)))),
        ("dfdx", (np.zeros(3), 0.0, np.zeros(3), np.zeros(2), np.zeros((3, 2)))),
    ],
)
def test_bad_shapes_in_step(field, args):
    with pytest.raises(FemError, match=rf"^{field} must have shape"):
        MMA(3, 2, 0.0, 1.0).step(*args)


def test_bad_bounds_and_state():
    with pytest.raises(FemError, match="xmax must exceed xmin"):
        MMA(2, 1, [0.0, 1.0], [1.0, 1.0])
    with pytest.raises(FemError, match="xmin"):
        MMA(2, 1, [0.0, 0.0, 0.0], 1.0)
    with pytest.raises(FemError, match=r"x must lie inside"):
        MMA(2, 1, 0.0, 1.0).step(np.array([0.5, 1.5]), 0.0, np.zeros(2), np.zeros(1), np.zeros((1, 2)))
    mma = MMA(2, 1, 0.0, 1.0)
    state = mma.state_dict()
    del state["low"]
    with pytest.raises(FemError, match=r"missing \['low'\]"):
        mma.load_state_dict(state)
    state = MMA(3, 1, 0.0, 1.0).state_dict()
    with pytest.raises(FemError, match=r"'xold1' must have shape \(2,\)"):
        mma.load_state_dict(state)


def test_minimize_rejects_unknown_options_and_values():
    evaluate, x0, lo, hi, *_ = PROBLEMS["two_spheres"]
    with pytest.raises(FemError, match=r"unknown option\(s\) \['mvoe'\].*valid options: \['xtol', 'move'"):
        minimize(evaluate, x0, lo, hi, max_iter=5, options={"mvoe": 0.1})
    with pytest.raises(FemError, match=r"unknown option\(s\) \['move'\].*'inner_maxeval', 'dual_ftol_rel'"):
        minimize(evaluate, x0, lo, hi, method="nlopt_mma", max_iter=5, options={"move": 0.1})
    with pytest.raises(FemError, match="inner_maxeval must be an integer >= 0"):
        minimize(evaluate, x0, lo, hi, method="nlopt_ccsaq", max_iter=5, options={"inner_maxeval": -1})
    with pytest.raises(FemError, match=r"dual_ftol_rel must be a finite number in \(0, 1\)"):
        minimize(evaluate, x0, lo, hi, method="nlopt_mma", max_iter=5, options={"dual_ftol_rel": 0.0})
    with pytest.raises(FemError, match="move"):
        minimize(evaluate, x0, lo, hi, max_iter=5, options={"move": 2.0})
    with pytest.raises(FemError, match=r"method must be one of \['mma', 'nlopt_mma', 'nlopt_ccsaq'\]"):
        minimize(evaluate, x0, lo, hi, method="slsqp", max_iter=5)
    with pytest.raises(FemError, match="max_iter must be an integer >= 1"):
        minimize(evaluate, x0, lo, hi, max_iter=0)
    with pytest.raises(FemError, match="x0 must lie inside"):
        minimize(evaluate, np.array([6.0, 3.0, 2.0]), lo, hi, max_iter=5)


@pytest.mark.parametrize("method", METHODS)
def test_minimize_checks_evaluate_shapes(method):
    def bad(x):
        f0, df0, fval, dfdx = two_spheres(x)
        return f0, df0, fval, dfdx.T

    with pytest.raises(FemError, match=r"evaluate dfdx must have shape \(2, 3\), got \(3, 2\)"):
        minimize(bad, np.array([4.0, 3.0, 2.0]), 0.0, 5.0, method=method, max_iter=5)
