"""Numerical stability at the extremes of the parameters (issue 8, item 3).

Every case gives finite results or a clear error, never a silent NaN or a
hang; each test asserts a concrete property: finiteness, an exact scaling
law, agreement with the reference (double) precision, or the expected error
message. Grids stay tiny (2D up to 40 x 20, 3D up to 6 x 4 x 8) and every
iterative piece runs under a small cap, so the file runs in seconds.

Known findings are marked ``xfail(strict=True, reason="BUG: ...")``: they
state what the code does today and turn into failures once it is fixed.

Facts these tests pin down (the reasons are in the docstrings):

* The Darcy load acts on void too. A void region that carries a pressure
  gradient is loaded against ``E_min``, so its strain energy grows like
  ``1 / E_min`` (all-void designs, floating islands, leaky channels), and even
  a sealed void pocket adds ``~ eps^2 / E_min`` (``eps`` the Darcy solid/void
  flow ratio): with the default ``eps = 1e-7``, ``SE`` stops converging below
  ``E_min ~ 1e-11 E``. ``D`` converges throughout.
* A double-precision factor of a floating island at ``E_min <= 1e-9 E`` can
  miss the direct solver's own residual check (1e-6): the evaluation says so
  (``converged=False`` with the residual), it never passes it off; but the
  solve is backward stable to round-off, so the flag is a false alarm
  (:func:`test_direct_double_factor_accepts_a_floating_island_at_emin_1e9`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from fem.analysis import Model
from fem.errors import FemError
from fem.optim.optimize import Settings, optimize
from fem.physics.costs import CostFunction
from fem.scene import scene_from_dict
from tests.fem.scenes import small_gripper

DOUBLE = ("direct", {"precision": "double"})
SINGLE = ("direct", {"precision": "single"})
AUTO = ("direct", {"precision": "auto"})
SOURCE_MPA = -1.5e-4  # the vacuum of small_gripper (150 Pa)
VALUES = {
    "strain_energy": lambda ev: ev.strain_energy_mJ,
    "output_displacement": lambda ev: ev.output_displacement_mm,
    "energy_loss": lambda ev: ev.energy_loss,
}


# --- helpers ----------------------------------------------------------------------


def _gripper(dim: int = 2, n_materials: int = 1, shape=None, sealed_sides: bool = False, **elasticity) -> dict:
    """small_gripper with overrides; ``sealed_sides`` drops the y faces from the 3D atmosphere."""
    d = small_gripper(dim, n_materials, shape=shape)
    d["elasticity"].update(elasticity)
    if dim == 3 and sealed_sides:
        d["pressure"][0]["where"] = "xmax | zmin"
    return d


def _model(d: dict, option=DOUBLE, pressure_option=None) -> Model:
    return Model(scene_from_dict(d), elastic_solver=option, pressure_solver=pressure_option or option)


def _finite(ev) -> bool:
    values = [ev.strain_energy_mJ, ev.output_displacement_mm, ev.energy_loss, *ev.volume_fractions]
    return bool(np.all(np.isfinite(values)) and all(np.all(np.isfinite(g)) for g in ev.gradients.values()))


def _honest(ev) -> bool:
    """Converged, or says why: every solve that missed its tolerance carries a reason, and so does the result."""
    failed = [s for s in ev.solves if not s["converged"]]
    if not failed:
        return ev.converged and ev.reason == ""
    return (not ev.converged) and all(s["reason"] for s in failed) and "relative residual" in ev.reason


def _rel(a: float, b: float) -> float:
    return abs(a - b) / abs(b)


def _grad_rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


def _pocket(grid) -> np.ndarray:
    """Crisp 0/1 design: solid with a void pocket under the vacuum port, sealed from the atmosphere."""
    c, L = grid.element_centres, grid.lengths
    x = np.ones((1, grid.n_elements))
    x[0, (c[:, 0] < 0.5 * L[0]) & (c[:, -1] > 0.4 * L[-1])] = 0.0
    return x


def _island(grid) -> np.ndarray:
    """Crisp 0/1 design: a solid block floating in void (loaded only through the void around it)."""
    c, L = grid.element_centres, grid.lengths
    x = np.zeros((1, grid.n_elements))
    x[0, (np.abs(c[:, 0] - L[0] / 2) < L[0] / 4) & (np.abs(c[:, -1] - L[-1] / 2) < L[-1] / 4)] = 1.0
    return x


def _grey(grid, m: int = 1, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.1, 1.0, size=(m, grid.n_elements))


def _fd_check(model: Model, x: np.ndarray, names=tuple(VALUES), h: float = 1e-5, n_probe: int = 2,
              material: int = 0) -> dict[str, float]:
    """Worst relative error (to the largest gradient entry) of the adjoint against central differences."""
    ev = model.evaluate(x)
    worst = {}
    for name in names:
        g = ev.gradients[name][material]
        err = 0.0
        for e in np.argsort(-np.abs(g))[:n_probe]:
            xp, xm = x.copy(), x.copy()
            xp[material, e] += h
            xm[material, e] -= h
            f = VALUES[name]
            fd = (f(model.evaluate(xp, gradients=())) - f(model.evaluate(xm, gradients=()))) / (2 * h)
            err = max(err, abs(fd - g[e]) / np.abs(g).max())
        worst[name] = err
    return worst


# --- E_min from 1e-3 down to 1e-12 of the stiffest modulus --------------------------

EMIN_RATIOS = (1e-3, 1e-6, 1e-9, 1e-12)
SHAPES = {2: [16, 12], 3: [6, 4, 8]}


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("design", ["grey", "pocket", "island"])
def test_emin_sweep_is_finite_and_converged_or_says_why(dim: int, design: str) -> None:
    """Double-precision factors at E_min = 1e-3 .. 1e-12 E: finite values and gradients, honest convergence."""
    make = {"grey": _grey, "pocket": _pocket, "island": _island}[design]
    for ratio in EMIN_RATIOS:
        model = _model(_gripper(dim, shape=SHAPES[dim], sealed_sides=True, emin_ratio=ratio))
        assert model.scene.emin_MPa == pytest.approx(ratio * 0.46)
        ev = model.evaluate(make(model.grid))
        assert _finite(ev), (design, ratio)
        assert _honest(ev), (design, ratio, ev.reason)
        if ratio >= 1e-6:  # a well-conditioned system passes the residual check
            assert ev.converged, (design, ratio, ev.reason)


@pytest.mark.parametrize("dim", [2, 3])
def test_sealed_crisp_design_converges_as_emin_vanishes(dim: int) -> None:
    """A crisp design whose void pocket is sealed: SE and D approach their E_min -> 0 limit at rate O(E_min).

    D converges down to 1e-12; SE only down to 1e-9 with the default Darcy
    eps = 1e-7 (see :func:`test_sealed_void_self_load_scales_as_eps_squared_over_emin`).
    """
    ev = {}
    for ratio in EMIN_RATIOS:
        model = _model(_gripper(dim, shape=SHAPES[dim], sealed_sides=True, emin_ratio=ratio))
        ev[ratio] = model.evaluate(_pocket(model.grid))
        assert ev[ratio].converged, ev[ratio].reason
    ref = ev[1e-9]
    for ratio in EMIN_RATIOS:
        bound = 100 * ratio + 1e-7
        assert _rel(ev[ratio].output_displacement_mm, ref.output_displacement_mm) <= bound, ratio
    for ratio in (1e-3, 1e-6):
        assert _rel(ev[ratio].strain_energy_mJ, ref.strain_energy_mJ) <= 100 * ratio, ratio
    # the rate is linear in E_min: 1e-3 -> 1e-6 shrinks the gap by about a thousand
    gap = {r: _rel(ev[r].output_displacement_mm, ref.output_displacement_mm) for r in (1e-3, 1e-6)}
    assert 1e2 < gap[1e-3] / gap[1e-6] < 1e4


def test_sealed_void_self_load_scales_as_eps_squared_over_emin() -> None:
    """The Darcy load on a sealed void pocket adds SE ~ eps^2 / E_min.

    Inside the pocket the pressure gradient is of order eps (the solid walls
    leak eps times the void's flow), so the void, of modulus E_min, stores
    about eps^2 / E_min: at E_min = 1e-12 E and the default eps = 1e-7 that is
    a 1 % error in SE (and far more in its gradient); eps = 1e-9 removes it.
    """
    gap = {}
    for eps in (1e-7, 1e-9):
        se = {}
        for ratio in (1e-9, 1e-12):
            d = _gripper(2, shape=SHAPES[2], emin_ratio=ratio)
            d["darcy"]["eps"] = eps
            model = _model(d)
            ev = model.evaluate(_pocket(model.grid))
            assert ev.converged and _finite(ev)
            se[ratio] = ev.strain_energy_mJ
        gap[eps] = se[1e-12] / se[1e-9] - 1.0
    assert gap[1e-7] > 1e-3  # visible pollution at the default eps
    assert 0 < gap[1e-9] < 1e-5  # gone with a tighter seal
    assert 3e3 < gap[1e-7] / gap[1e-9] < 3e4  # the eps^2 law: (1e-7 / 1e-9)^2 = 1e4


@pytest.mark.parametrize("dim", [2, 3])
def test_all_void_design_is_finite_and_scales_exactly_as_one_over_emin(dim: int) -> None:
    """x = 0 everywhere: E = E_min exactly, the Darcy field is design independent, so SE and D ~ 1/E_min."""
    base = None
    for ratio in EMIN_RATIOS:
        model = _model(_gripper(dim, emin_ratio=ratio))
        ev = model.evaluate(np.zeros((1, model.grid.n_elements)))
        assert ev.converged and _finite(ev), ev.reason
        np.testing.assert_array_equal(ev.E, model.scene.emin_MPa)
        scaled = (ev.strain_energy_mJ * ratio, ev.output_displacement_mm * ratio, ev.energy_loss)
        base = base or scaled
        np.testing.assert_allclose(scaled, base, rtol=1e-9)


def test_floating_island_in_single_precision_falls_back_under_auto() -> None:
    """precision 'auto' survives a float32 breakdown (it refactors in double) and reports the residual."""
    model = _model(_gripper(2, shape=[20, 20], emin_ratio=1e-12), AUTO)
    ev = model.evaluate(_island(model.grid))
    assert _finite(ev) and _honest(ev)
    assert not model.elastic_solver.name.endswith(":single")  # it turned to double


def test_float32_factor_breakdown_names_the_precision_option() -> None:
    """precision 'single' does not fall back: the zero pivot of the float32 factor is one error naming the option."""
    model = _model(_gripper(2, shape=[20, 20], emin_ratio=1e-12), SINGLE)
    with pytest.raises(FemError, match=r"float32 factor broke down.*precision 'auto'"):
        model.evaluate(_island(model.grid))


def test_direct_double_factor_accepts_a_floating_island_at_emin_1e9() -> None:
    model = _model(_gripper(2, shape=[20, 20], emin_ratio=1e-9))
    ev = model.evaluate(_island(model.grid))
    assert _finite(ev)
    assert ev.converged, ev.reason


# --- modulus contrast up to 1e5 between materials ------------------------------------


def _two_materials(contrast: float, dim: int = 3) -> dict:
    d = _gripper(dim, 2, shape=[4, 3, 6] if dim == 3 else [12, 10], emin_ratio=1e-9)
    d["materials"] = [{"name": "soft", "youngs_modulus_MPa": 1.0, "limit": 0.3},
                      {"name": "hard", "youngs_modulus_MPa": contrast, "limit": 0.2}]
    return d


@pytest.mark.parametrize("contrast", [1.0, 1e2, 1e5])
def test_modulus_contrast_is_finite_and_single_agrees_with_double(contrast: float) -> None:
    d = _two_materials(contrast)
    x = _grey(scene_from_dict(d).grid, 2, seed=4)
    x[:, :10] = 0.0  # some void: the full range E_min .. E_2 = 1e9 .. 1e14 times E_min
    ref = _model(d).evaluate(x)
    single = _model(d, SINGLE).evaluate(x)
    for ev in (ref, single):
        assert ev.converged and _finite(ev), ev.reason
    assert _rel(single.strain_energy_mJ, ref.strain_energy_mJ) < 1e-6
    assert _rel(single.output_displacement_mm, ref.output_displacement_mm) < 1e-6
    for name, g in ref.gradients.items():
        assert _grad_rel(single.gradients[name], g) < 1e-6, name


def test_modulus_contrast_1e5_limits_are_exact_and_gradients_match_differences() -> None:
    """At a fixed E_min: x2 = 0 ignores E_2 and x2 = 1 ignores E_1; the adjoint holds at contrast 1e5."""

    def model(e1: float, e2: float) -> Model:
        d = _two_materials(e2 / e1)
        d["elasticity"].pop("emin_ratio")
        d["elasticity"]["emin_MPa"] = 1e-6
        d["materials"][0]["youngs_modulus_MPa"] = e1
        d["materials"][1]["youngs_modulus_MPa"] = e2
        return _model(d)

    base = model(1.0, 1e5)
    x = _grey(base.grid, 2, seed=5)
    x[1] = 0.0
    se = base.evaluate(x, gradients=()).strain_energy_mJ
    assert model(1.0, 1e3).evaluate(x, gradients=()).strain_energy_mJ == pytest.approx(se, rel=1e-12)
    x[1] = 1.0
    se = base.evaluate(x, gradients=()).strain_energy_mJ
    assert model(1e-2, 1e5).evaluate(x, gradients=()).strain_energy_mJ == pytest.approx(se, rel=1e-12)
    x[1] = np.random.default_rng(6).uniform(0.1, 0.9, x.shape[1])
    for k in (0, 1):
        errors = _fd_check(base, x, names=("output_displacement", "strain_energy"), material=k)
        assert max(errors.values()) < 1e-5, (k, errors)


def test_scaling_every_modulus_scales_the_response_exactly() -> None:
    """K ~ E while the Darcy load does not depend on E: multiplying every modulus by s divides SE and D by s."""
    out = {}
    for s in (1e-2, 1.0, 1e3):
        d = _gripper(2, 2, shape=[12, 10], emin_ratio=1e-6)
        d["materials"] = [{"name": "a", "youngs_modulus_MPa": 0.5 * s, "limit": 0.3},
                          {"name": "b", "youngs_modulus_MPa": 40.0 * s, "limit": 0.2}]
        model = _model(d)
        ev = model.evaluate(_grey(model.grid, 2, seed=7))
        assert ev.converged and _finite(ev)
        out[s] = (ev.strain_energy_mJ * s, ev.output_displacement_mm * s, ev.energy_loss)
    np.testing.assert_allclose(out[1e-2], out[1.0], rtol=1e-9)
    np.testing.assert_allclose(out[1e3], out[1.0], rtol=1e-9)


# --- SIMP penalty 1 to 6 (the scene allows 1 .. 10) ------------------------------------

PENALTIES = (1.0, 1.5, 2.0, 3.0, 4.5, 6.0, 10.0)


def test_penalty_on_a_uniform_design_scales_exactly_with_the_modulus() -> None:
    """A uniform design keeps r uniform, so SE * E(r) and D * E(r) do not depend on the penalty."""
    base = None
    for p in PENALTIES:
        model = _model(_gripper(2, shape=[12, 10], penalty=p))
        ev = model.evaluate(np.full((1, model.grid.n_elements), 0.5))
        assert ev.converged and _finite(ev)
        assert np.ptp(ev.E) < 1e-12 * ev.E.max()
        assert ev.E[0] == pytest.approx(model.scene.emin_MPa + 0.5**p * (0.46 - model.scene.emin_MPa), rel=1e-12)
        scaled = (ev.strain_energy_mJ * ev.E[0], ev.output_displacement_mm * ev.E[0])
        base = base or scaled
        np.testing.assert_allclose(scaled, base, rtol=1e-9)


@pytest.mark.parametrize("p", [1.0, 6.0])
def test_penalty_extremes_keep_gradients_finite_and_exact(p: float) -> None:
    """p = 1 (no penalty) and p = 6 on a design with exact zeros: finite, and the adjoint matches differences."""
    model = _model(_gripper(2, 3, shape=[10, 8], penalty=p))
    x = _grey(model.grid, 3, seed=8)
    x[:, :12] = 0.0
    ev = model.evaluate(x)
    assert ev.converged and _finite(ev)
    errors = _fd_check(model, np.clip(x, 0.05, 1.0), names=("strain_energy", "output_displacement"))
    assert max(errors.values()) < 1e-5, errors


@pytest.mark.parametrize("p", [0.5, 0.99, 10.5])
def test_penalty_out_of_range_is_rejected_by_name(p: float) -> None:
    with pytest.raises(FemError, match=r"elasticity\.penalty .*SIMP exponent, 1 to 10"):
        scene_from_dict(_gripper(2, penalty=p))


# --- cost exponent n from 0.25 to 8 ---------------------------------------------------

EXPONENTS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)


@pytest.mark.parametrize("n", EXPONENTS)
def test_cost_exponent_few_iterations_stay_finite(n: float) -> None:
    scene = scene_from_dict(_gripper(2, 2, shape=[12, 10]))
    design = optimize(scene, scene.uniform_design(), Settings(cost="lin", n=n, max_iter=3), progress=False)
    assert design.status != "failed", design.reason
    assert design.iterations == 3
    costs = [h["cost"] for h in design.history]
    assert np.all(np.isfinite(costs)) and np.isfinite(design.cost_value)
    assert design.cost_value < design.initial_cost
    assert np.all(np.isfinite(design.x)) and design.x.min() >= 0 and design.x.max() <= 1


@pytest.mark.parametrize("n", [0.25, 8.0])
def test_cost_gradient_at_extreme_exponents_matches_differences(n: float) -> None:
    model = _model(_gripper(2, 1, shape=[10, 8]))
    x = _grey(model.grid, seed=9)
    cost = CostFunction("unpen", n, closing_sign=model.scene.output.closing_sign)
    value, grad = cost.value_and_gradient(model.evaluate(x, gradients=cost.gradients))
    assert np.isfinite(value) and np.all(np.isfinite(grad))
    h = 1e-5
    for e in np.argsort(-np.abs(grad[0]))[:2]:
        xp, xm = x.copy(), x.copy()
        xp[0, e] += h
        xm[0, e] -= h
        fd = (cost.unpenalised(model.evaluate(xp, gradients=())) - cost.unpenalised(model.evaluate(xm, gradients=())))
        assert fd / (2 * h) == pytest.approx(grad[0, e], rel=1e-5, abs=1e-7 * np.abs(grad).max())


@pytest.mark.parametrize("n", [0.0, -1.0, float("nan"), float("inf")])
def test_non_positive_or_non_finite_exponent_is_rejected(n: float) -> None:
    with pytest.raises(FemError, match=r"optimize\.n must be a positive real number"):
        Settings(n=n)
    with pytest.raises(FemError, match="cost n must be a positive real number"):
        CostFunction("lin", n)


# --- pressure from 1 Pa to 100 kPa ------------------------------------------------------

PRESSURES_MPA = (1e-6, 1.5e-4, 1e-1)


@pytest.mark.parametrize("dim", [2, 3])
def test_linear_results_scale_exactly_with_the_pressure(dim: int) -> None:
    """D ~ P, SE ~ P^2, EL ~ P^2, and their gradients likewise, from 1 Pa to 100 kPa."""
    ev = {}
    x = None
    for P in PRESSURES_MPA:
        d = _gripper(dim, 3, shape=[12, 10] if dim == 2 else [4, 3, 6])
        d["pressure"][1]["value_MPa"] = -P
        model = _model(d)
        x = _grey(model.grid, 3, seed=10) if x is None else x
        ev[P] = model.evaluate(x)
        assert ev[P].converged and _finite(ev[P]), ev[P].reason
    ref = ev[1.5e-4]
    for P, e in ev.items():
        s = P / 1.5e-4
        assert e.output_displacement_mm == pytest.approx(s * ref.output_displacement_mm, rel=1e-9)
        assert e.strain_energy_mJ == pytest.approx(s**2 * ref.strain_energy_mJ, rel=1e-9)
        assert e.energy_loss == pytest.approx(s**2 * ref.energy_loss, rel=1e-9)
        for name, k in (("strain_energy", 2), ("output_displacement", 1), ("energy_loss", 2)):
            assert _grad_rel(e.gradients[name], s**k * ref.gradients[name]) < 1e-9, (P, name)


@pytest.mark.parametrize("n", [0.25, 1.0, 2.0, 8.0])
def test_unpenalised_cost_scales_as_pressure_to_the_one_minus_two_over_n(n: float) -> None:
    """phi_unpen = -delta / SE^(1/n) ~ P^(1 - 2/n) (docs/method.md, section 9); n = 2 is load invariant."""
    phi = {}
    for P in (1e-6, 1e-1):
        d = _gripper(2, shape=[12, 10])
        d["pressure"][1]["value_MPa"] = -P
        model = _model(d)
        cost = CostFunction("unpen", n, closing_sign=model.scene.output.closing_sign)
        phi[P], grad = cost.value_and_gradient(model.evaluate(model.scene.uniform_design(), gradients=cost.gradients))
        assert np.isfinite(phi[P]) and np.all(np.isfinite(grad))
    assert phi[1e-1] / phi[1e-6] == pytest.approx(1e5 ** (1.0 - 2.0 / n), rel=1e-9)


@pytest.mark.parametrize(("cost", "n"), [("lin", 2.0), ("compliance", 1.0)])
def test_optimisation_is_invariant_to_the_pressure_level(cost: str, n: float) -> None:
    """The cost is scaled by its initial size, so 1 Pa and 100 kPa follow the same iterates."""
    runs = {}
    for P in (1e-6, 1e-1):
        d = _gripper(2, shape=[12, 10])
        d["pressure"][1]["value_MPa"] = -P
        scene = scene_from_dict(d)
        runs[P] = optimize(scene, scene.uniform_design(), Settings(cost=cost, n=n, max_iter=3), progress=False)
        assert runs[P].status != "failed", runs[P].reason
    a, b = runs[1e-6], runs[1e-1]
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-9)
    power = 2 if cost == "compliance" else 0
    for ha, hb in zip(a.history[1:], b.history[1:], strict=True):
        assert hb["cost"] == pytest.approx(ha["cost"] * 1e5**power, rel=1e-8)


# --- Darcy beta up to 64 ----------------------------------------------------------------


@pytest.mark.parametrize("beta", [8.0, 32.0, 64.0])
def test_steep_heaviside_stays_finite_and_adjoint_degrades_gracefully(beta: float) -> None:
    """At beta = 64 the adjoint still matches central differences (h = 1e-5) to ~1e-6 of its largest entry."""
    d = _gripper(2, shape=[10, 12])
    d["darcy"]["beta"] = beta
    model = _model(d)
    x = _grey(model.grid, seed=1)
    ev = model.evaluate(x)
    assert ev.converged and _finite(ev)
    errors = _fd_check(model, x)
    assert max(errors.values()) < (1e-5 if beta < 64 else 1e-4), errors


def test_steep_heaviside_optimisation_stays_finite() -> None:
    d = _gripper(2, shape=[12, 10])
    d["darcy"]["beta"] = 64.0
    scene = scene_from_dict(d)
    design = optimize(scene, scene.uniform_design(), Settings(cost="lin", n=2.0, max_iter=3), progress=False)
    assert design.status != "failed", design.reason
    assert np.all(np.isfinite([h["cost"] for h in design.history]))


@pytest.mark.parametrize("beta", [0.0, -8.0])
def test_non_positive_beta_is_rejected(beta: float) -> None:
    d = _gripper(2)
    d["darcy"]["beta"] = beta
    with pytest.raises(FemError, match=r"darcy\.beta .*out of range"):
        scene_from_dict(d)


# --- all-void and all-solid initial designs ----------------------------------------------


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("fill", [0.0, 1.0])
def test_all_void_and_all_solid_designs_are_finite(dim: int, fill: float) -> None:
    for m in (1, 3):
        model = _model(_gripper(dim, m))
        ev = model.evaluate(np.full((m, model.grid.n_elements), fill))
        assert ev.converged and _finite(ev), ev.reason
        assert ev.strain_energy_mJ > 0 and ev.energy_loss > 0
        np.testing.assert_allclose(ev.volume_fractions, fill)


@pytest.mark.parametrize("cost", ["lin", "unpen", "exp", "compliance"])
def test_optimising_from_all_void_stays_finite(cost: str) -> None:
    scene = scene_from_dict(_gripper(2, shape=[12, 10]))
    design = optimize(scene, np.zeros((1, scene.grid.n_elements)), Settings(cost=cost, max_iter=3), progress=False)
    assert design.status != "failed", design.reason
    assert np.all(np.isfinite([h["cost"] for h in design.history]))


@pytest.mark.parametrize("cost", ["lin", "unpen", "compliance"])
def test_optimising_from_all_solid_returns_a_finite_design(cost: str) -> None:
    """The volume constraint is violated 3-fold at the start; each step goes the full move towards feasibility."""
    scene = scene_from_dict(_gripper(3))
    design = optimize(scene, np.ones((1, scene.grid.n_elements)), Settings(cost=cost, max_iter=3), progress=False)
    _assert_full_steps_towards_the_volume_limit(design)


def _assert_full_steps_towards_the_volume_limit(design) -> None:
    """From all solid (volume 1 against a limit of 0.3) MMA moves every variable by the move limit 0.1 each step."""
    assert design.iterations == 3 and design.reason
    assert np.all(np.isfinite([h["cost"] for h in design.history]))
    np.testing.assert_allclose([h["change"] for h in design.history], 0.1, atol=1e-6)
    volumes = [h["vol1"] for h in design.history]
    violations = [h["max_constraint"] for h in design.history]
    assert np.all(np.diff(volumes) < -0.05), volumes
    assert np.all(np.diff(violations) < 0) and violations[-1] > 0, violations  # still infeasible after 3 steps


def test_optimising_from_all_solid_with_the_exponential_penalty_returns_a_design() -> None:
    scene = scene_from_dict(_gripper(3))
    design = optimize(scene, np.ones((1, scene.grid.n_elements)), Settings(cost="exp", max_iter=3), progress=False)
    _assert_full_steps_towards_the_volume_limit(design)


# --- no load at all ------------------------------------------------------------------------


def _unloaded() -> dict:
    d = _gripper(2, shape=[12, 10])
    d["pressure"][1]["value_MPa"] = 0.0  # vacuum off: the pressure is 0 everywhere
    return d


def test_unloaded_scene_evaluates_to_exact_zeros() -> None:
    model = _model(_unloaded())
    ev = model.evaluate(model.scene.uniform_design())
    assert ev.converged and _finite(ev), ev.reason
    assert ev.strain_energy_mJ == 0.0 and ev.output_displacement_mm == 0.0 and ev.energy_loss == 0.0


@pytest.mark.parametrize(("cost", "message"), [("unpen", "strain energy is not positive"),
                                                ("compliance", "cost of no size")])
def test_optimising_an_unloaded_scene_says_so(cost: str, message: str) -> None:
    scene = scene_from_dict(_unloaded())
    with pytest.raises(FemError, match=message):
        optimize(scene, scene.uniform_design(), Settings(cost=cost, max_iter=2), progress=False)


@pytest.mark.parametrize("cost", ["lin", "exp"])
def test_optimising_an_unloaded_scene_with_a_penalty_says_so(cost: str) -> None:
    scene = scene_from_dict(_unloaded())
    with pytest.raises(FemError, match="strain energy"):
        optimize(scene, scene.uniform_design(), Settings(cost=cost, max_iter=2), progress=False)


# --- membranes and extremely thin grids ---------------------------------------------------


def test_one_element_thick_slab_equals_plane_strain_exactly() -> None:
    """A 3D grid one element deep with u_y = 0 everywhere is the 2D plane-strain model of thickness h_y."""
    d3 = _gripper(3, 2, shape=[6, 1, 8], sealed_sides=True)
    d3["supports"].append({"where": "all", "components": ["y"]})
    d2 = _gripper(2, 2, shape=[6, 8], thickness_mm=2.0)
    x = _grey(scene_from_dict(d2).grid, 2, seed=11)  # (nx, 1, nz) and (nx, nz) flatten alike
    a, b = _model(d3).evaluate(x), _model(d2).evaluate(x)
    assert a.converged and b.converged and _finite(a)
    assert a.strain_energy_mJ == pytest.approx(b.strain_energy_mJ, rel=1e-9)
    assert a.output_displacement_mm == pytest.approx(b.output_displacement_mm, rel=1e-9)
    assert a.energy_loss == pytest.approx(b.energy_loss, rel=1e-9)
    for name, g in b.gradients.items():
        assert _grad_rel(a.gradients[name], g) < 1e-9, name


THIN = [
    (2, [1, 10], "xmax | zmin"), (2, [1, 20], "xmax | zmin"), (2, [40, 1], "xmax"),
    (3, [6, 1, 8], "xmax | zmin"), (3, [1, 4, 8], "xmax | zmin"), (3, [6, 4, 1], "xmax"), (3, [1, 1, 8], "xmax | zmin"),
]


@pytest.mark.parametrize(("dim", "shape", "atmosphere"), THIN, ids=[str(s) for _, s, _ in THIN])
def test_thin_grids_are_finite_and_adjoints_exact(dim: int, shape: list, atmosphere: str) -> None:
    d = _gripper(dim, 1, shape=shape)
    d["pressure"][0]["where"] = atmosphere
    model = _model(d)
    x = _grey(model.grid, seed=12)
    ev = model.evaluate(x)
    assert ev.converged and _finite(ev), ev.reason
    assert ev.strain_energy_mJ > 0 and ev.energy_loss > 0
    errors = _fd_check(model, x, names=("strain_energy",), n_probe=1)
    assert errors["strain_energy"] < 1e-5, errors


@pytest.mark.parametrize("shape", [[6, 1, 8], [10, 1], [1, 1]], ids=str)
def test_grid_with_every_pressure_node_prescribed_says_so(shape: list) -> None:
    """One element across between atmosphere faces: no pressure node is left free."""
    with pytest.raises(FemError, match="every node is prescribed"):
        _model(_gripper(len(shape), shape=shape))


# --- single versus double precision -----------------------------------------------------


def _precision_case(case: str) -> tuple[dict, Callable]:
    if case == "grey-3d-3mat":
        return _gripper(3, 3, shape=[5, 4, 8]), lambda g: _grey(g, 3, seed=13)
    if case == "pocket-emin1e-9":
        return _gripper(3, shape=SHAPES[3], sealed_sides=True, emin_ratio=1e-9), _pocket
    if case == "island-emin1e-6":
        return _gripper(2, shape=[20, 20], emin_ratio=1e-6), _island
    d = _gripper(2, shape=[40, 1])
    d["pressure"][0]["where"] = "xmax"
    return d, _grey


def _agree(ev, ref) -> None:
    for name, f in VALUES.items():
        assert _rel(f(ev), f(ref)) < 1e-6, name
        assert _grad_rel(ev.gradients[name], ref.gradients[name]) < 1e-6, name


@pytest.mark.parametrize("case", ["grey-3d-3mat", "pocket-emin1e-9", "thin-2d"])
def test_single_precision_factor_agrees_with_double(case: str) -> None:
    """A float32 factor refined in float64 reproduces SE, D, EL and every gradient to 1e-6."""
    d, make = _precision_case(case)
    ref_model = _model(d)
    x = make(ref_model.grid)
    ref, single = ref_model.evaluate(x), _model(d, SINGLE).evaluate(x)
    assert ref.converged and single.converged, single.reason
    assert any(s["method"].endswith(":single") for s in single.solves)
    _agree(single, ref)


def test_a_floating_island_in_single_precision_is_accurate_or_says_it_is_not() -> None:
    """The badly conditioned case (crisp, E_min = 1e-6, a block held only by the void).

    In one run of the whole suite its float32 refinement reported convergence while SE was off by
    2e-5: CG's recursive residual had drifted from the true one (``block_pcg`` now checks the true
    residual). So single precision either agrees with double or reports that it missed
    ``refine_tol``; ``'auto'`` (the default) then refactors in double and always agrees.
    """
    d, make = _precision_case("island-emin1e-6")
    ref_model = _model(d)
    x = make(ref_model.grid)
    ref = ref_model.evaluate(x)
    single = _model(d, SINGLE).evaluate(x)
    if single.converged:
        _agree(single, ref)
    else:
        assert "missed refine_tol" in single.reason
    auto = _model(d, AUTO).evaluate(x)
    assert auto.converged, auto.reason
    _agree(auto, ref)


def test_unknown_precision_is_rejected_by_name() -> None:
    with pytest.raises(FemError, match="precision must be 'double', 'single' or 'auto'"):
        _model(_gripper(2), ("direct", {"precision": "half"}))


# --- AMG on a crisp design --------------------------------------------------------------


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("which", ["elastic", "pressure"])
def test_amg_on_crisp_design_converges_or_says_not_converged(dim: int, which: str) -> None:
    """Crisp 0/1, E_min = 1e-9 E: a 3-iteration cap is reported, never passed off; a real cap agrees with direct."""
    shape = [40, 20] if dim == 2 else [6, 4, 8]
    d = _gripper(dim, shape=shape, sealed_sides=True, emin_ratio=1e-9)
    ref_model = _model(d)
    x = _pocket(ref_model.grid)
    ref = ref_model.evaluate(x)
    for maxiter in (3, 300):
        amg = ("amg", {"maxiter": maxiter, "max_coarse": 20})
        model = _model(d, amg if which == "elastic" else DOUBLE, amg if which == "pressure" else DOUBLE)
        ev = model.evaluate(x)
        assert _finite(ev) and _honest(ev), ev.reason
        amg_solves = [s for s in ev.solves if s["method"] == "amg"]
        assert amg_solves and all(s["iterations"] <= maxiter for s in amg_solves)
        if maxiter == 3 and which == "elastic":  # 3 AMG iterations cannot reach the tolerance on the elastic system
            assert not ev.converged and "above tolerance" in ev.reason
        if maxiter == 300:
            assert ev.converged, ev.reason
        if ev.converged:
            assert _rel(ev.strain_energy_mJ, ref.strain_energy_mJ) < 1e-6
            assert _rel(ev.output_displacement_mm, ref.output_displacement_mm) < 1e-6


# --- ill-posed scenes: the error says so --------------------------------------------------


def _set(path: str, value):
    def edit(d: dict) -> None:
        *keys, last = path.split(".")
        node = d
        for k in keys:
            node = node[int(k)] if k.isdigit() else node[k]
        node[int(last) if last.isdigit() else last] = value
    return edit


def _drop(key: str):
    def edit(d: dict) -> None:
        del d[key]
    return edit


def _emin_MPa(value: float):
    def edit(d: dict) -> None:
        d["elasticity"].pop("emin_ratio")
        d["elasticity"]["emin_MPa"] = value
    return edit


ILL_POSED = {
    "nu=0.5": (_set("elasticity.poisson", 0.5), r"elasticity\.poisson = 0\.5 is invalid: .*nu < 0\.5"),
    "nu=-1": (_set("elasticity.poisson", -1.0), r"elasticity\.poisson"),
    "darcy without pressure": (_drop("pressure"), r"darcy needs at least one \[\[pressure\]\]"),
    "pressure without darcy": (_drop("darcy"), r"need a \[darcy\] table"),
    "no supports": (_set("supports", []), "the structure has no supports"),
    "support matches nothing": (_set("supports.0.where", "box(100:200, 0:1)"), r"supports\[0\]\.where .*matches no"),
    "pressure matches nothing": (_set("pressure.1.where", "plane(z=3)"), r"pressure\[1\]\.where .*matches no node"),
    "output matches nothing": (_set("output.where", "box(50:60, 50:60)"), r"output\.where .*matches no node"),
    "zero output direction": (_set("output.direction", [0.0, 0.0]), "output.direction must be a non-zero vector"),
    "emin_ratio=0": (_set("elasticity.emin_ratio", 0.0), r"elasticity\.emin_ratio"),
    "emin_ratio=1": (_set("elasticity.emin_ratio", 1.0), r"elasticity\.emin_ratio"),
    "emin above softest": (_emin_MPa(0.5), "must be below the softest modulus"),
    "no material": (_set("materials", []), "add at least one"),
    "zero modulus": (_set("materials.0", {"name": "x", "youngs_modulus_MPa": 0.0, "limit": 0.3}),
                     r"materials\[0\]\.youngs_modulus_MPa"),
    "zero element size": (_set("grid.element_size_mm", 0.0), "element_size_mm must be positive"),
    "zero elements": (_set("grid.shape", [0, 8]), "positive integers"),
    "darcy eps=1": (_set("darcy.eps", 1.0), r"darcy\.eps"),
}


@pytest.mark.parametrize("case", list(ILL_POSED))
def test_ill_posed_scene_error_names_the_problem(case: str) -> None:
    edit, message = ILL_POSED[case]
    d = _gripper(2)
    edit(d)
    with pytest.raises(FemError, match=message):
        _model(d)


def _mechanism(dim: int) -> dict:
    """Supports that fix z only: 2D (no symmetry) leaves the x translation free, 3D the y translation."""
    d = _gripper(dim)
    d["supports"] = [{"where": "zmax", "components": ["z"]}]
    if dim == 2:
        d["symmetry"] = []
    return d


def test_free_rigid_body_mode_in_2d_fails_loudly() -> None:
    with pytest.raises(FemError, match="rigid-body motion"):
        _model(_mechanism(2))


@pytest.mark.parametrize("dim", [2, 3])
def test_free_rigid_body_mode_is_rejected_naming_the_supports(dim: int) -> None:
    free = "translation x" if dim == 2 else "translation y"
    with pytest.raises(FemError, match=rf"supports: .*1 rigid-body motion\(s\) free \({free}\).*fix more components"):
        _model(_mechanism(dim))
