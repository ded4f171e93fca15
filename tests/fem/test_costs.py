"""The paper's cost functions (docs/method.md, section 9): values, gradients, automatic parameters, errors.

Gradients are checked against central finite differences of the *full* cost, every term through a fresh
analysis of :class:`fem.analysis.Model` (exact double-precision factors, as in ``tests/fem/scenes.py``).
The last part runs short optimisations of a small 2D gripper and asserts in which direction each cost
parameter moves the result.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from fem.analysis import Model
from fem.errors import FemError
from fem.optim.optimize import Settings, optimize
from fem.physics.costs import DEFAULT_PENALTY_WEIGHT, CostFunction
from fem.scene import scene_from_dict
from tests.fem.scenes import small_gripper

CLOSING = -1.0  # small_gripper closes when its output edge moves towards x = 0


@pytest.fixture(scope="module")
def fd_model() -> Model:
    """A 6 x 8 two-material gripper half (96 variables): every analysis takes milliseconds."""
    return Model(scene_from_dict(small_gripper(2, 2)))


def _value(cost: CostFunction, model: Model, x: np.ndarray) -> float:
    return cost.value_and_gradient(model.evaluate(x, gradients=cost.gradients))[0]


def _resolved(kind: str, n: float, model: Model, x: np.ndarray) -> CostFunction:
    cost = CostFunction(kind, n, closing_sign=CLOSING)
    return cost.resolve(model.evaluate(x, gradients=()), model.energy_loss(np.ones_like(x)))


# --- values and gradients against finite differences -----------------------------------------------------


@pytest.mark.parametrize("n", [0.5, 1.0, 2.5, 4.0])
@pytest.mark.parametrize("kind", ["unpen", "lin", "exp"])
def test_cost_value_and_gradient_match_central_differences(fd_model: Model, kind: str, n: float) -> None:
    rng = np.random.default_rng(int(10 * n) + len(kind))
    model = fd_model
    x = rng.uniform(0.25, 0.85, size=(model.m, model.grid.n_elements))
    cost = _resolved(kind, n, model, x)
    ev = model.evaluate(x, gradients=cost.gradients)
    assert ev.converged, ev.reason
    value, grad = cost.value_and_gradient(ev)
    assert grad.shape == x.shape

    # the value is the formula of docs/method.md, section 9 on the analysis' numbers
    delta = CLOSING * ev.output_displacement_mm
    assert delta > 0, "the test design should close the gripper"
    expected = -delta / ev.strain_energy_mJ ** (1.0 / n)
    if kind == "lin":
        expected += (ev.energy_loss - cost.E_id) / cost.B
    elif kind == "exp":
        expected += cost.A * math.exp((ev.energy_loss - cost.E_id) / cost.B)
    assert value == pytest.approx(expected, rel=1e-12)

    h = 1e-5
    scale = np.abs(grad).max()
    assert scale > 0
    for k in range(model.m):
        probes = np.concatenate([np.argsort(-np.abs(grad[k]))[:3], rng.choice(x.shape[1], 2, replace=False)])
        for e in probes:
            xp, xm = x.copy(), x.copy()
            xp[k, e] += h
            xm[k, e] -= h
            fd = (_value(cost, model, xp) - _value(cost, model, xm)) / (2 * h)
            err = abs(fd - grad[k, e]) / scale
            assert err < 1e-5, f"{kind} n={n} d/dx[{k},{e}]: adjoint {grad[k, e]:.6e} vs FD {fd:.6e} ({err:.1e})"


@pytest.mark.parametrize("kind", ["lin", "exp"])
def test_penalty_term_is_a_visible_part_of_the_gradient(fd_model: Model, kind: str) -> None:
    """The energy-loss term is not negligible, so the finite-difference check above tests it too."""
    rng = np.random.default_rng(5)
    x = rng.uniform(0.25, 0.85, size=(fd_model.m, fd_model.grid.n_elements))
    cost = _resolved(kind, 2.0, fd_model, x)
    ev = fd_model.evaluate(x, gradients=cost.gradients)
    _, full = cost.value_and_gradient(ev)
    _, unpen = CostFunction("unpen", 2.0, closing_sign=CLOSING).value_and_gradient(ev)
    assert np.abs(full - unpen).max() > 1e-2 * np.abs(full).max()


def test_compliance_is_the_strain_energy(fd_model: Model) -> None:
    x = np.full((fd_model.m, fd_model.grid.n_elements), 0.5)
    ev = fd_model.evaluate(x)
    value, grad = CostFunction("compliance").value_and_gradient(ev)
    assert value == ev.strain_energy_mJ
    np.testing.assert_array_equal(grad, ev.gradients["strain_energy"])


# --- the automatic parameters ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def start_runs() -> dict:
    """One MMA step of each penalised cost from the uniform design, parameters left automatic."""
    scene = scene_from_dict(small_gripper(2, 1))
    model = Model(scene)
    x0 = scene.uniform_design()
    runs = {kind: optimize(scene, x0, Settings(cost=kind, n=2.0, max_iter=1), progress=False, model=model)
            for kind in ("lin", "exp")}
    return {"model": model, "x0": x0, "ev0": model.evaluate(x0, gradients=()), **runs}


def test_auto_E_id_is_the_loss_of_the_all_solid_design(start_runs: dict) -> None:
    model, x0 = start_runs["model"], start_runs["x0"]
    sealed = model.energy_loss(np.ones_like(x0))
    for kind in ("lin", "exp"):
        assert start_runs[kind].cost.E_id == pytest.approx(sealed, rel=1e-12)
    # "the least loss the Darcy model allows": below the start and below random designs
    assert sealed < start_runs["ev0"].energy_loss
    rng = np.random.default_rng(0)
    for _ in range(3):
        assert sealed < model.energy_loss(rng.uniform(0, 1, size=x0.shape))


def test_auto_B_of_phi_lin_makes_the_penalty_weigh_w_times_phi_unpen_at_the_start(start_runs: dict) -> None:
    ev0, cost = start_runs["ev0"], start_runs["lin"].cost
    w = cost.penalty_weight
    assert w == DEFAULT_PENALTY_WEIGHT == 1000.0
    phi0 = cost.unpenalised(ev0)
    assert phi0 < 0  # the uniform start closes the gripper a little
    assert (ev0.energy_loss - cost.E_id) / cost.B == pytest.approx(w * abs(phi0), rel=1e-12)
    assert cost.B == pytest.approx((ev0.energy_loss - cost.E_id) / (w * abs(phi0)), rel=1e-12)
    # hence phi_lin starts at (w - 1) |phi_unpen,0|
    assert start_runs["lin"].initial_cost == pytest.approx((w - 1) * abs(phi0), rel=1e-9)


def test_auto_A_B_of_phi_exp_match_the_linear_slope_at_sealing(start_runs: dict) -> None:
    ev0, cost, lin = start_runs["ev0"], start_runs["exp"].cost, start_runs["lin"].cost
    w = cost.penalty_weight
    phi0 = cost.unpenalised(ev0)
    # the documented rule: B = (EL_0 - E_id) / 4, A = w |phi_unpen,0| / 4
    assert cost.B == pytest.approx((ev0.energy_loss - cost.E_id) / 4.0, rel=1e-12)
    assert cost.A == pytest.approx(w * abs(phi0) / 4.0, rel=1e-12)
    # d(penalty)/d(EL) at EL = E_id: A / B for the exponential, 1 / B for the linear penalty
    assert cost.A / cost.B == pytest.approx(1.0 / lin.B, rel=1e-12)
    # at the start the exponential penalty is e^4 / 4 times the linear one, and so is its slope e^4 times
    penalty0 = cost.A * math.exp((ev0.energy_loss - cost.E_id) / cost.B)
    assert penalty0 == pytest.approx(math.exp(4.0) / 4.0 * w * abs(phi0), rel=1e-12)
    assert start_runs["exp"].initial_cost == pytest.approx(penalty0 - abs(phi0), rel=1e-9)


def test_penalty_weight_scales_the_automatic_B(start_runs: dict) -> None:
    ev0, sealed = start_runs["ev0"], start_runs["lin"].cost.E_id
    b = {w: CostFunction("lin", 1.0, closing_sign=CLOSING, penalty_weight=w).resolve(ev0, sealed).B
         for w in (1.0, 10.0, 100.0)}
    assert b[1.0] == pytest.approx(10 * b[10.0], rel=1e-12) == pytest.approx(100 * b[100.0], rel=1e-12)


def test_given_parameters_are_kept_by_resolve(start_runs: dict) -> None:
    cost = CostFunction("exp", 2.0, A=0.3, B=1e-6, E_id=2e-7, closing_sign=CLOSING)
    assert cost.resolve(start_runs["ev0"], 1.0) == cost
    lin = CostFunction("lin", 2.0, B=1e-6, E_id=2e-7, closing_sign=CLOSING)
    assert lin.resolve(start_runs["ev0"], 1.0) == lin
    unpen = CostFunction("unpen", 2.0, closing_sign=CLOSING)
    assert unpen.resolve(start_runs["ev0"], None) == unpen


def test_unresolved_penalty_cannot_be_evaluated(start_runs: dict) -> None:
    ev = start_runs["model"].evaluate(start_runs["x0"])
    with pytest.raises(FemError, match="unresolved"):
        CostFunction("lin", 2.0, closing_sign=CLOSING).value_and_gradient(ev)


# --- bad parameters fail before any solve ----------------------------------------------------------------


@pytest.fixture
def no_solves(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make every linear solve of every Model an error, so a test shows that a check comes first."""

    def refuse(*args, **kwargs):
        raise AssertionError("a linear solve ran before the bad input was rejected")

    monkeypatch.setattr(Model, "_solve", refuse)


@pytest.mark.parametrize("n", [0, 0.0, -1, -1.0, float("nan"), float("inf")])
def test_bad_n_is_rejected(n, no_solves) -> None:
    with pytest.raises(FemError, match="n must be a positive real"):
        CostFunction("lin", n)
    with pytest.raises(FemError, match="optimize.n"):
        Settings(cost="lin", n=n)
    with pytest.raises(FemError, match="optimize.n"):
        Settings.from_dict({"n": n})


@pytest.mark.parametrize("name", ["A", "B"])
@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_A_or_B_fails_before_any_solve(name: str, bad: float, no_solves) -> None:
    with pytest.raises(FemError, match=f"cost {name} must be (positive|a finite number)"):
        CostFunction("exp", 2.0, **{name: bad})
    scene = scene_from_dict(small_gripper(2, 1))
    with pytest.raises(FemError, match=f"cost {name} must be (positive|a finite number)"):
        optimize(scene, scene.uniform_design(), Settings(cost="exp", **{name: bad}), progress=False)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), True])
def test_bad_penalty_weight_fails_naming_it(bad: float, no_solves) -> None:
    message = r"penalty_weight (must be (a positive number|float)|= (nan|inf) is not a finite number)"
    with pytest.raises(FemError, match=message):
        Settings.from_dict({"cost": "lin", "penalty_weight": bad})


@pytest.mark.parametrize("name", ["A", "B", "E_id"])
def test_non_numeric_parameter_is_a_fem_error_before_any_solve(name: str, no_solves) -> None:
    scene = scene_from_dict(small_gripper(2, 1))
    with pytest.raises(FemError, match=name):
        settings = Settings.from_dict({"cost": "exp", name: "auto"})
        optimize(scene, scene.uniform_design(), settings, progress=False)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_bad_E_id_fails_before_any_solve(bad: float, no_solves) -> None:
    scene = scene_from_dict(small_gripper(2, 1))
    with pytest.raises(FemError, match="E_id"):
        optimize(scene, scene.uniform_design(), Settings(cost="lin", E_id=bad), progress=False)


def test_penalty_without_darcy_or_cost_without_output_fails_before_any_solve(no_solves) -> None:
    scene = scene_from_dict(small_gripper(2, 1, darcy=False))
    with pytest.raises(FemError, match="darcy"):
        optimize(scene, scene.uniform_design(), Settings(cost="lin"), progress=False)
    data = small_gripper(2, 1)
    del data["output"]
    scene = scene_from_dict(data)
    with pytest.raises(FemError, match="output"):
        optimize(scene, scene.uniform_design(), Settings(cost="unpen"), progress=False)


# --- how each parameter moves a short optimisation -------------------------------------------------------

_GRIPPER = small_gripper(2, 1, shape=[8, 12])
_ITERATIONS = 12


@functools.cache
def _effect_model() -> Model:
    return Model(scene_from_dict(_GRIPPER))


@functools.cache
def _run(cost: str, n: float = 2.0, **params: float):
    model = _effect_model()
    design = optimize(model.scene, model.scene.uniform_design(),
                      Settings(cost=cost, n=n, max_iter=_ITERATIONS, **params), progress=False, model=model)
    assert design.status == "max_iter", design.reason
    return design


def _el(design) -> float:
    return design.evaluation.energy_loss


def _initial_loss() -> float:
    model = _effect_model()
    return model.evaluate(model.scene.uniform_design(), gradients=()).energy_loss


def test_lin_larger_B_is_a_weaker_penalty_and_leaves_more_energy_loss() -> None:
    auto = _run("lin")
    strong = _run("lin", B=0.01 * auto.cost.B)
    assert _el(auto) > 2.0 * _el(strong)
    assert _el(strong) < 0.2 * _initial_loss()  # the strong penalty seals the design


def test_lin_larger_E_id_with_automatic_B_is_a_stronger_penalty() -> None:
    """With B automatic, B = (EL_0 - E_id) / |phi_0|: an E_id closer to EL_0 shrinks B and the loss."""
    auto = _run("lin")  # E_id = the sealed loss, about 1e-6 of EL_0
    close = _run("lin", E_id=0.99 * _initial_loss())
    assert close.cost.B < 0.05 * auto.cost.B
    assert _el(close) < 0.5 * _el(auto)


def test_exp_larger_A_is_a_stronger_penalty_and_leaves_less_energy_loss() -> None:
    auto = _run("exp")
    strong = _run("exp", A=100.0 * auto.cost.A, B=auto.cost.B)
    assert _el(strong) < 0.5 * _el(auto)


def test_exp_larger_B_is_a_weaker_penalty_and_leaves_more_energy_loss() -> None:
    # weight 1: the penalty and -D/SE start level, the regime where B visibly trades one for the other
    # (with the default weight 1000 the penalty dominates whatever B, and both runs seal alike)
    auto = _run("exp", penalty_weight=1.0)  # B = (EL_0 - E_id) / 4
    steep = _run("exp", B=0.5 * auto.cost.B, penalty_weight=1.0)
    assert steep.cost.A == pytest.approx(auto.cost.A, rel=1e-12)  # A does not depend on B
    assert _el(auto) > 1.3 * _el(steep)


def test_exp_larger_E_id_with_fixed_A_B_is_a_weaker_penalty() -> None:
    """``A exp((EL - E_id) / B)``: raising E_id by 4 B divides the penalty by e^4."""
    auto = _run("exp", penalty_weight=1.0)
    A, B = 100.0 * auto.cost.A, auto.cost.B
    low = _run("exp", A=A, B=B)  # E_id automatic: the sealed loss
    high = _run("exp", A=A, B=B, E_id=low.cost.E_id + 4.0 * B)
    assert _el(high) > 1.2 * _el(low)


def test_larger_n_gives_a_design_with_more_strain_energy_and_closing() -> None:
    """n = 1 rewards transmitting little load (docs/method.md, section 9); n = 4 rewards carrying more."""
    low, high = _run("unpen", n=1.0), _run("unpen", n=4.0)
    se_low, se_high = low.evaluation.strain_energy_mJ, high.evaluation.strain_energy_mJ
    d_low = CLOSING * low.evaluation.output_displacement_mm
    d_high = CLOSING * high.evaluation.output_displacement_mm
    assert se_high > 10.0 * se_low
    assert d_high > 10.0 * d_low > 0


def test_automatic_penalty_is_scaled_at_the_uniform_design_so_every_start_shares_it() -> None:
    scene = scene_from_dict(small_gripper(2, 1))
    rng = np.random.default_rng(3)
    x_u = scene.uniform_design()
    starts = [x_u, np.clip(x_u + rng.uniform(-0.15, 0.15, x_u.shape), 0, 1)]
    runs = [optimize(scene, x0, Settings(cost="lin", max_iter=1), progress=False) for x0 in starts]
    assert runs[0].cost.B == pytest.approx(runs[1].cost.B, rel=1e-12)
    model = Model(scene)
    # ... and it is the uniform design's: B = (EL_u - E_id) / (w |phi_unpen,u|)
    ev_u = model.evaluate(scene.uniform_design(), gradients=())
    cost = runs[1].cost
    assert cost.B == pytest.approx((ev_u.energy_loss - cost.E_id) / (1000.0 * abs(cost.unpenalised(ev_u))), rel=1e-9)
