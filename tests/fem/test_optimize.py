"""The optimisation loop (fem.optim.optimize): reference problems, own MMA against NLopt, stopping and failure.

Small grids only: a 20 x 10 plane-stress cantilever, top3d's cantilever at 30 x 2 x 10 and TOPress's
arch at 60 x 30, all with exact double-precision factors.
"""

from __future__ import annotations

import copy
import io
import json
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from fem.analysis import Model
from fem.errors import FemError
from fem.optim.optimize import STATUSES, Settings, optimize
from fem.output.progress import Progress
from fem.output.run_folder import write_run
from fem.scene import scene_from_dict
from fem.solve import make_solver
from tests.fem.scenes import DOUBLE, small_gripper

SCENES = Path(__file__).resolve().parents[2] / "experiments" / "scenes"
EXACT = ["direct", DOUBLE]


def cantilever_2d(nx: int = 20, nz: int = 10, limit: float = 0.4) -> dict:
    """A plane-stress cantilever: clamped at x = 0, 1 N down at the bottom corner of x = L."""
    return {
        "name": "cantilever_2d", "dimension": 2,
        "grid": {"shape": [nx, nz], "element_size_mm": 1.0},
        "elasticity": {"formulation": "plane_stress", "poisson": 0.3, "penalty": 3.0, "emin_MPa": 1e-9,
                       "solver": EXACT},
        "materials": [{"name": "unit", "youngs_modulus_MPa": 1.0, "limit": limit}],
        "filter": {"radius_mm": 1.5},
        "supports": [{"where": "xmin"}],
        "loads": [{"where": "xmax & zmin", "force_N": [0.0, -1.0]}],
    }


def _reference(name: str) -> dict:
    return tomllib.loads((SCENES / f"{name}.toml").read_text())


@pytest.fixture
def no_solves(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every linear solve is an error: what a test then rejects, it rejects before any solve."""

    def refuse(*args, **kwargs):
        raise AssertionError("a linear solve ran before the bad input was rejected")

    monkeypatch.setattr(Model, "_solve", refuse)


# --- own MMA against NLopt --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cantilever_runs() -> dict:
    scene = scene_from_dict(cantilever_2d())
    x0 = scene.uniform_design()
    tight = {"cost": "compliance", "max_iter": 100, "change_tol": 1e-4, "stall_window": 1000}
    return {
        "scene": scene,
        "mma": optimize(scene, x0, Settings(**tight), progress=False),
        "nlopt_mma": optimize(scene, x0, Settings(optimizer="nlopt_mma", **tight), progress=False),
    }


def test_own_mma_and_nlopt_mma_reach_the_same_compliance(cantilever_runs: dict) -> None:
    own, ref = cantilever_runs["mma"], cantilever_runs["nlopt_mma"]
    for d in (own, ref):
        assert d.status in ("converged", "max_iter"), d.reason
        assert d.cost_value < 0.25 * d.initial_cost
        assert d.evaluation.volume_fractions[0] <= 0.4 * (1 + 1e-3)
        assert d.evaluation.volume_fractions[0] >= 0.4 * (1 - 1e-2)  # the limit is active at a compliance optimum
    assert own.initial_cost == ref.initial_cost
    assert abs(own.cost_value - ref.cost_value) < 0.01 * own.cost_value


def test_nlopt_history_and_design_shapes(cantilever_runs: dict) -> None:
    d, scene = cantilever_runs["nlopt_mma"], cantilever_runs["scene"]
    assert d.x.shape == (1, scene.grid.n_elements)
    assert np.all((d.x >= 0) & (d.x <= 1))
    assert d.cost_value == pytest.approx(d.evaluation.strain_energy_mJ, rel=1e-12)
    assert min(h["cost"] for h in d.history) <= d.history[0]["cost"]


@pytest.mark.parametrize("optimizer", ["nlopt_mma", "nlopt_ccsaq"])
def test_nlopt_with_default_settings_does_not_stop_after_one_step(optimizer: str) -> None:
    scene = scene_from_dict(cantilever_2d(40, 20))  # 800 elements
    d = optimize(scene, scene.uniform_design(), Settings(cost="compliance", optimizer=optimizer, max_iter=100),
                 progress=False)
    assert d.iterations > 5, f"{d.status} after {d.iterations} iteration(s): {d.reason}"
    assert d.cost_value < 0.25 * d.initial_cost


# --- reference problems -----------------------------------------------------------------------------------


def test_reduced_top3d_cantilever_converges_to_a_stiff_design_at_its_volume_limit() -> None:
    raw = _reference("top3d_cantilever")
    raw["grid"]["shape"] = [30, 2, 10]  # the -1 N per node now acts on the 3 nodes of the tip edge
    raw["elasticity"]["solver"] = EXACT
    scene = scene_from_dict(raw)
    d = optimize(scene, scene.uniform_design(), Settings(cost="compliance", max_iter=80), progress=False)
    assert d.status == "converged", d.reason
    assert d.cost_value < 0.25 * d.initial_cost
    assert d.cost_value == pytest.approx(d.evaluation.strain_energy_mJ, rel=1e-12)
    assert d.evaluation.volume_fractions[0] == pytest.approx(0.3, rel=1e-3)
    assert len(d.history) == d.iterations
    r = scene.grid.to_field(d.evaluation.r[0])
    # a truss: flanges at the top and bottom of the clamp, material under the load, holes inside
    assert r[0, :, 0].min() > 0.5 and r[0, :, -1].min() > 0.5
    assert r[-1, :, 0].min() > 0.5
    assert (r < 0.1).mean() > 0.3


@pytest.fixture(scope="module")
def arch(tmp_path_factory: pytest.TempPathFactory) -> dict:
    raw = _reference("topress_arch")
    raw["grid"]["shape"] = [60, 30]
    raw["filter"]["radius_mm"] = 1.2
    raw["elasticity"]["solver"] = EXACT
    raw["darcy"]["solver"] = EXACT
    scene = scene_from_dict(raw)
    model = Model(scene)
    settings = Settings(cost="compliance", max_iter=100)
    x0 = scene.uniform_design()
    design = optimize(scene, x0, settings, progress=False, model=model)
    out = write_run(tmp_path_factory.mktemp("arch"), model, design, settings, x0)
    return {"scene": scene, "design": design, "out": out,
            "solid": scene.grid.to_field(design.evaluation.r[0]) > 0.5}


def test_topress_arch_converges_at_its_volume_limit(arch: dict) -> None:
    d = arch["design"]
    assert d.status == "converged", d.reason
    assert d.cost_value < 0.1 * d.initial_cost
    assert d.evaluation.volume_fractions[0] == pytest.approx(0.25, rel=1e-3)
    # the design is nearly black and white
    r = d.evaluation.r[0]
    assert np.mean((r > 0.1) & (r < 0.9)) < 0.25


def test_topress_arch_is_a_curved_band_between_the_bottom_supports(arch: dict) -> None:
    solid = arch["solid"]  # (x, z), z up
    nx, nz = solid.shape
    # both bottom corners (the supports) are solid and one solid component joins them
    labels, _ = ndimage.label(solid)
    assert solid[0, 0] and solid[-1, 0]
    assert labels[0, 0] == labels[-1, 0] != 0
    # void near the bottom middle (the pressurised chamber) and in the top corners
    assert not solid[nx // 2 - 5:nx // 2 + 5, :5].any()
    assert not solid[:5, -5:].any() and not solid[-5:, -5:].any()
    # a band: each column holds one run of solid, lowest at the supports and highest in the middle
    heights = []
    for i in range(nx):
        zs = np.nonzero(solid[i])[0]
        assert zs.size > 0, f"column {i} is void: the band is broken"
        heights.append(zs.mean())
    heights = np.array(heights)
    assert heights[nx // 2] > heights[0] + nz / 3
    assert heights[nx // 2] > heights[nx // 4] > heights[0]
    assert heights[nx // 2] > heights[3 * nx // 4] > heights[-1]
    # the band is thin compared with the domain (material is concentrated, not spread)
    assert np.mean(solid.sum(axis=1)) < 0.5 * nz
    # symmetric about the middle, as the problem is
    assert np.mean(solid != solid[::-1]) < 0.05


def test_topress_arch_is_sealed_per_result_json(arch: dict) -> None:
    result = json.loads((arch["out"] / "result.json").read_text())
    assert result["status"] == "converged"
    sealing = result["sealing"]
    assert sealing["checked"] is True
    assert sealing["sealed"] is True
    assert sealing["leak_paths"] == 0
    assert sealing["vacuum_faces"] == ["zmin"]
    assert sorted(sealing["atmosphere_faces"]) == ["xmax", "xmin", "zmax"]
    assert result["threshold_volumes"]["unit"]["fraction"] == pytest.approx(arch["solid"].mean())


# --- stopping rules and failure ---------------------------------------------------------------------------


def test_a_result_no_better_than_its_start_is_reported_failed() -> None:
    """All solid with a volume limit of 1 is the stiffest design already: MMA cannot improve it."""
    data = cantilever_2d(12, 6, limit=1.0)
    scene = scene_from_dict(data)
    x0 = np.ones((1, scene.grid.n_elements))
    d = optimize(scene, x0, Settings(cost="compliance", max_iter=5), progress=False)
    assert d.status == "failed"
    assert "no better than its start" in d.reason
    assert not d.cost_value < d.initial_cost
    assert d.status in STATUSES


def test_a_step_that_improves_the_cost_ends_at_the_cap_not_failed() -> None:
    scene = scene_from_dict(small_gripper(2, 1))
    d = optimize(scene, scene.uniform_design(), Settings(cost="lin", max_iter=1, move=0.1), progress=False)
    assert d.iterations == 1 and d.cost_value < 0.5 * d.initial_cost  # 3858 -> 1788 on this scene
    assert d.status == "max_iter" and d.reason == "reached the iteration cap of 1"


def test_a_run_that_ends_worse_than_its_start_is_failed_naming_both_costs() -> None:
    """From all solid (volume 1 against 0.3) the volume constraint drives the lin cost from -0.57 to +1.7 in 3 steps."""
    scene = scene_from_dict(small_gripper(2, 1))
    x = np.ones_like(scene.uniform_design())
    d = optimize(scene, x, Settings(cost="lin", max_iter=3, move=0.1), progress=False)
    assert d.iterations == 3 and d.cost_value > d.initial_cost + 1.0
    assert d.status == "failed"
    assert d.reason.startswith(f"no better than its start: cost {d.cost_value:.6g} vs initial {d.initial_cost:.6g}")


def test_stalled_rule_fires_and_is_reported() -> None:
    scene = scene_from_dict(small_gripper(2, 1))
    d = optimize(scene, scene.uniform_design(),
                 Settings(cost="lin", max_iter=20, stall_window=2, stall_rel=1e9, change_tol=1e-9), progress=False)
    assert d.status == "stalled", d.reason
    assert 3 <= d.iterations <= 4  # more than stall_window costs, and a nonzero best before the window
    assert "in 2 iterations" in d.reason
    assert d.cost_value < d.initial_cost


def _history(costs, change=0.05):
    return [{"cost": c, "change": change, "max_constraint": 0.0} for c in costs]


def test_stopping_rules_on_synthetic_histories() -> None:
    from fem.optim.optimize import _stopping_rule

    s = Settings(diverge_window=3, stall_window=100, change_tol=0.01)
    rising = [1.0, 0.5, 0.6, 0.7, 1.1]
    assert _stopping_rule(_history(rising), s, initial_cost=1.0, magnitude=1.0)[0] == "diverged"
    assert _stopping_rule(_history(rising), s, initial_cost=2.0, magnitude=1.0) is None  # still below the start
    assert _stopping_rule(_history([1.0, 0.5, 0.6, 0.7, 1.1, 1.0]), s, initial_cost=1.0, magnitude=1.0) is None
    assert _stopping_rule(_history([1.0, 0.9], change=0.001), s, initial_cost=1.0, magnitude=1.0)[0] == "converged"
    infeasible = [{"cost": 0.9, "change": 0.001, "max_constraint": 0.1}]
    assert _stopping_rule(infeasible, s, initial_cost=1.0, magnitude=1.0) is None  # small steps, volume violated: go on


def test_design_change_rule_reads_the_mean_change_not_the_largest() -> None:
    """Under a move limit of 0.1 a few variables keep moving the whole limit (the largest change stays 0.1) while
    the design as a whole has stopped: the rule must fire on the mean change."""
    from fem.optim.optimize import _stopping_rule

    s = Settings(stall_window=100)
    pinned = [{"cost": 1.0 - 0.1 * k, "change": 0.1, "mean_change": 5e-5, "max_constraint": 0.0} for k in range(3)]
    stop = _stopping_rule(pinned, s, initial_cost=1.0, magnitude=1.0)
    assert stop is not None and stop[0] == "converged" and "mean design change 5.00e-05" in stop[1]
    moving = [{**row, "mean_change": 5e-3} for row in pinned]
    assert _stopping_rule(moving, s, initial_cost=1.0, magnitude=1.0) is None
    off = Settings(stall_window=100, mean_change_tol=0.0)  # the rule off, as before it existed
    assert _stopping_rule(pinned, off, initial_cost=1.0, magnitude=1.0) is None


def test_a_run_whose_design_stops_changing_at_move_0_1_ends_converged() -> None:
    """The cantilever at the default move limit 0.1, the largest-change, settled-cost and stall rules out of reach
    (as they are on the gripper, where the largest change stays at the move limit): the mean-change rule at its
    default ends it, at a step whose largest change still exceeds that tolerance tenfold."""
    scene = scene_from_dict(cantilever_2d(40, 20))
    d = optimize(scene, scene.uniform_design(), Settings(cost="compliance", move=0.1, max_iter=300, change_tol=1e-9,
                                                         cost_tol=1e-15, stall_window=1000), progress=False)
    assert d.status == "converged" and d.reason.startswith("mean design change"), d.reason
    assert d.iterations < 300
    last = d.history[-1]
    assert last["mean_change"] < Settings().mean_change_tol < 0.1 * last["change"]


def _failing_amg(model: Model):
    return make_solver(("amg", {"maxiter": 1, "tol": 1e-14, "max_coarse": 10}), model._modes, "elasticity.solver")


def _fail_solves_from_the_fourth_analysis(monkeypatch: pytest.MonkeyPatch, first: int = 4) -> None:
    """From the 4th (``first``) analysis on, the elastic solver is AMG with one CG iteration: every solve misses
    its tolerance."""
    original = Model.evaluate
    calls = {"n": 0}

    def evaluate(self, x, gradients=("strain_energy", "output_displacement", "energy_loss", "volume")):
        calls["n"] += 1
        if calls["n"] == first:
            self.elastic_solver = _failing_amg(self)
        return original(self, x, gradients)

    monkeypatch.setattr(Model, "evaluate", evaluate)


def test_a_solve_that_misses_its_tolerance_mid_run_fails_the_run(monkeypatch: pytest.MonkeyPatch) -> None:
    """Start, uniform reference and iteration 0 are analysed with an exact factor; then AMG with one CG iteration."""
    scene = scene_from_dict(small_gripper(2, 1))
    model = Model(scene)
    _fail_solves_from_the_fourth_analysis(monkeypatch)
    d = optimize(scene, scene.uniform_design(), Settings(cost="lin", max_iter=20), progress=False, model=model)
    assert d.status == "failed"
    assert d.reason.startswith("iteration 1:")
    assert "above tolerance" in d.reason and "relative residual" in d.reason
    assert d.iterations == 1


def test_a_solve_that_misses_its_tolerance_at_the_start_gives_status_failed() -> None:
    scene = scene_from_dict(small_gripper(2, 1))
    model = Model(scene, elastic_solver=("amg", {"maxiter": 1, "tol": 1e-14, "max_coarse": 10}))
    d = optimize(scene, scene.uniform_design(), Settings(cost="lin", max_iter=5), progress=False, model=model)
    assert d.status == "failed"
    assert "above tolerance" in d.reason


def test_nlopt_solve_failure_mid_run_gives_status_failed(monkeypatch: pytest.MonkeyPatch) -> None:
    scene = scene_from_dict(small_gripper(2, 1))
    model = Model(scene)
    _fail_solves_from_the_fourth_analysis(monkeypatch)
    d = optimize(scene, scene.uniform_design(), Settings(cost="lin", optimizer="nlopt_mma", max_iter=20),
                 progress=False, model=model)
    assert d.status == "failed"
    assert "above tolerance" in d.reason


@pytest.mark.parametrize("bad", [
    {"n": 0.0}, {"n": -1.0}, {"move": 0.0}, {"move": 1.5}, {"move": -0.1}, {"max_iter": 0}, {"max_iter": 2.5},
    {"cost": "energy"}, {"optimizer": "adam"}, {"change_tol": 0.0}, {"checkpoint_every": 0},
])
def test_bad_settings_fail_before_any_solve(bad: dict, no_solves) -> None:
    field = next(iter(bad))
    with pytest.raises(FemError, match=f"optimize.{field}"):
        Settings(**bad)
    with pytest.raises(FemError, match=f"optimize.{field}"):
        Settings.from_dict(bad)


def test_unknown_settings_key_names_it_and_the_valid_keys() -> None:
    with pytest.raises(FemError, match="mvoe") as info:
        Settings.from_dict({"mvoe": 0.1})
    assert "'move'" in str(info.value)


def test_integer_settings_values_are_read_as_floats() -> None:
    s = Settings.from_dict({"n": 2, "move": 1, "B": 3})
    assert s.n == 2.0 and isinstance(s.n, float)
    assert s.move == 1.0 and isinstance(s.B, float)


@pytest.mark.parametrize("make", [
    lambda s: np.full((2, s.grid.n_elements), 0.3),  # two fields for one material
    lambda s: np.full((1, s.grid.n_elements + 1), 0.3),
    lambda s: np.full((1, 7, 6), 0.3),  # the grid transposed
    lambda s: np.full((1, s.grid.n_elements), 1.2),
    lambda s: np.full((1, s.grid.n_elements), -0.1),
    lambda s: np.where(np.arange(s.grid.n_elements) == 3, np.nan, 0.3)[None, :],
])
def test_bad_initial_design_fails_before_any_solve(make, no_solves) -> None:
    scene = scene_from_dict(small_gripper(2, 1))  # grid (6, 8)
    with pytest.raises(FemError, match="initial design"):
        optimize(scene, make(scene), Settings(cost="lin"), progress=False)


def test_grid_shaped_initial_design_is_accepted() -> None:
    scene = scene_from_dict(small_gripper(2, 1))
    x0 = np.full((1, *scene.grid.shape), 0.3)
    d = optimize(scene, x0, Settings(cost="lin", max_iter=2), progress=False)
    assert d.x.shape == (1, scene.grid.n_elements)
    assert d.iterations == 2


# --- checkpoints ------------------------------------------------------------------------------------------


def test_optimize_creates_its_checkpoint_folder(tmp_path: Path) -> None:
    scene = scene_from_dict(small_gripper(2, 1))
    out = tmp_path / "new" / "run"
    d = optimize(scene, scene.uniform_design(), Settings(cost="lin", max_iter=4, checkpoint_every=2),
                 out_dir=out, progress=False)
    assert d.iterations == 4
    assert (out / "checkpoint.npz").is_file()


class _Killed(BaseException):
    """Stands for SIGKILL: not an Exception, so nothing in the loop can catch it."""


def test_resume_from_a_checkpoint_continues_the_same_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A run killed in iteration 6 of 8 (checkpoint at 4) resumes to the uninterrupted result."""
    scene = scene_from_dict(small_gripper(2, 1))
    x0 = scene.uniform_design()
    settings = Settings(cost="lin", max_iter=8, checkpoint_every=4, change_tol=1e-9)
    ref = optimize(scene, x0, settings, progress=False)
    assert ref.iterations == 8

    original = Model.evaluate
    calls = {"n": 0}

    def evaluate(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 7:  # call 1 analyses the start, call k + 2 iteration k
            raise _Killed
        return original(self, *args, **kwargs)

    out = tmp_path / "run"
    out.mkdir()
    monkeypatch.setattr(Model, "evaluate", evaluate)
    with pytest.raises(_Killed):
        optimize(scene, x0, settings, out_dir=out, progress=False)
    monkeypatch.setattr(Model, "evaluate", original)
    with np.load(out / "checkpoint.npz") as data:
        assert int(data["iteration"]) == 4
        saved_history = json.loads(str(data["history"]))
    assert len(saved_history) == 4

    resumed = optimize(scene, x0, settings, out_dir=out, progress=False)
    assert resumed.iterations == 8
    assert len(resumed.history) == 8
    assert resumed.history[:4] == saved_history  # restored, not recomputed (the timings would differ)
    np.testing.assert_array_equal(resumed.x, ref.x)
    assert resumed.initial_cost == ref.initial_cost
    assert resumed.cost_value == ref.cost_value
    assert resumed.cost == ref.cost


def test_a_run_that_reached_its_cap_continues_with_a_larger_one(tmp_path: Path) -> None:
    scene = scene_from_dict(small_gripper(2, 1))
    x0 = scene.uniform_design()
    settings = Settings(cost="lin", max_iter=7, checkpoint_every=3, change_tol=1e-9)
    ref = optimize(scene, x0, settings, progress=False)
    out = tmp_path / "run"
    short = optimize(scene, x0, replace(settings, max_iter=4), out_dir=out, progress=False)
    assert (short.status, short.iterations) == ("max_iter", 4)
    longer = optimize(scene, x0, settings, out_dir=out, progress=False)
    assert (longer.status, longer.iterations) == (ref.status, 7)
    np.testing.assert_array_equal(longer.x, ref.x)
    assert [h["cost"] for h in longer.history] == [h["cost"] for h in ref.history]
    # a smaller cap than the iterations done leaves the finished run as it is
    again = optimize(scene, x0, replace(settings, max_iter=5), out_dir=out, progress=False)
    assert again.iterations == 7
    np.testing.assert_array_equal(again.x, ref.x)


def test_rerunning_a_finished_run_folder_does_not_change_its_result(tmp_path: Path) -> None:
    scene = scene_from_dict(cantilever_2d(12, 6))
    x0 = scene.uniform_design()
    probe = optimize(scene, x0, Settings(cost="compliance", max_iter=100), progress=False)
    assert probe.status == "converged", probe.reason
    settings = Settings(cost="compliance", max_iter=100, checkpoint_every=probe.iterations)
    out = tmp_path / "run"
    out.mkdir()
    first = optimize(scene, x0, settings, out_dir=out, progress=False)
    assert first.iterations == probe.iterations
    again = optimize(scene, x0, settings, out_dir=out, progress=False)
    assert (again.status, again.iterations) == (first.status, first.iterations)
    np.testing.assert_array_equal(again.x, first.x)


def test_a_checkpoint_of_another_run_is_ignored(tmp_path: Path) -> None:
    scene = scene_from_dict(small_gripper(2, 1))
    x0 = scene.uniform_design()
    out = tmp_path / "run"
    out.mkdir()
    optimize(scene, x0, Settings(cost="lin", max_iter=4, checkpoint_every=2), out_dir=out, progress=False)
    other = copy.deepcopy(small_gripper(2, 1))
    other["materials"][0]["limit"] = 0.25
    scene2 = scene_from_dict(other)
    d = optimize(scene2, scene2.uniform_design(), Settings(cost="lin", max_iter=2, checkpoint_every=2),
                 out_dir=out, progress=False)
    fresh = optimize(scene2, scene2.uniform_design(), Settings(cost="lin", max_iter=2), progress=False)
    assert d.iterations == 2
    np.testing.assert_array_equal(d.x, fresh.x)


def test_a_settled_cost_counts_as_converged_only_when_feasible() -> None:
    from fem.optim.optimize import _stopping_rule

    s = Settings(cost_tol=1e-3, cost_window=5, stall_window=100)
    settled = [-10.0, -50.0, -99.95, -100.0, -99.99, -100.02, -100.01]
    status, reason = _stopping_rule(_history(settled), s, initial_cost=0.0, magnitude=1.0)
    assert status == "converged" and "settled" in reason
    moving = [-10.0, -50.0, -99.0, -100.0, -101.0, -102.0, -103.0]  # 3 % over the window
    assert _stopping_rule(_history(moving), s, initial_cost=0.0, magnitude=1.0) is None
    infeasible = [dict(h, max_constraint=0.05) for h in _history(settled)]
    assert _stopping_rule(infeasible, s, initial_cost=0.0, magnitude=1.0) is None


@pytest.mark.parametrize("optimizer", ["mma", "nlopt_mma", "nlopt_ccsaq"])
def test_every_optimizer_reports_a_cost_that_fails_mid_run_as_failed(optimizer: str, monkeypatch) -> None:
    """One failure handling: the cost raising at the 4th evaluation (an overflowing penalty) ends the run
    ``failed`` with the iteration named, for the own MMA and NLopt alike (NLopt's path raised before)."""
    from fem.physics.costs import CostFunction

    real = CostFunction.value_and_gradient
    calls = {"n": 0}

    def failing(self, ev):
        calls["n"] += 1
        if calls["n"] == 4:
            raise FemError("the exponential penalty overflows")
        return real(self, ev)

    monkeypatch.setattr(CostFunction, "value_and_gradient", failing)
    scene = scene_from_dict(small_gripper(2, 1))
    d = optimize(scene, scene.uniform_design(), Settings(cost="lin", max_iter=10, optimizer=optimizer),
                 progress=False)
    assert d.status == "failed" and "the exponential penalty overflows" in d.reason, (d.status, d.reason)
    assert d.reason.startswith("iteration ")


# --- one loop for every optimiser: progress, history, failure handling, stopping rules ---------------------

OPTIMIZERS = ["mma", "nlopt_mma", "nlopt_ccsaq"]


@pytest.mark.parametrize("optimizer", OPTIMIZERS)
def test_every_optimizer_prints_one_line_and_records_one_row_per_iteration(optimizer: str) -> None:
    scene = scene_from_dict(small_gripper(2, 1))
    stream = io.StringIO()
    d = optimize(scene, scene.uniform_design(), Settings(cost="lin", max_iter=6, optimizer=optimizer),
                 progress=Progress(6, stream=stream))
    assert (d.status, d.iterations) == ("max_iter", 6), d.reason
    assert d.reason == "reached the iteration cap of 6"
    lines = stream.getvalue().splitlines()
    assert [line.split()[1] for line in lines[:-1]] == [f"{k}/6" for k in range(1, 7)]
    assert all(line.startswith("iter ") and " change=" in line for line in lines[:-1])
    assert lines[-1].startswith("final after 6 iterations cost=")
    assert [h["iteration"] for h in d.history] == list(range(6))
    assert list(d.history[0]) == ["iteration", "cost", "SE", "D", "EL", "change", "mean_change", "SE_struct", "vol1",
                                  "max_constraint", "seconds"]
    assert all(np.isfinite(h["change"]) and h["change"] > 0 for h in d.history)  # the step from each design


@pytest.mark.parametrize("optimizer", OPTIMIZERS)
def test_every_optimizer_reports_a_cost_that_is_not_finite_as_failed(optimizer: str, monkeypatch) -> None:
    """A NaN cost at the 4th cost evaluation (the start's, then iterations 0, 1, 2) is the same failure for all."""
    from fem.physics.costs import CostFunction

    real = CostFunction.value_and_gradient
    calls = {"n": 0}

    def nan_at_the_fourth(self, ev):
        calls["n"] += 1
        value, grad = real(self, ev)
        return (float("nan"), grad) if calls["n"] == 4 else (value, grad)

    monkeypatch.setattr(CostFunction, "value_and_gradient", nan_at_the_fourth)
    scene = scene_from_dict(small_gripper(2, 1))
    d = optimize(scene, scene.uniform_design(), Settings(cost="lin", max_iter=10, optimizer=optimizer),
                 progress=False)
    assert (d.status, d.reason) == ("failed", "iteration 2: the cost or its gradient is not finite")
    assert d.iterations == len(d.history) == 2


@pytest.mark.parametrize("optimizer", OPTIMIZERS)
def test_every_optimizer_checks_the_final_analysis(optimizer: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Start, uniform reference, iterations 0 and 1 solve exactly; the analysis of the design returned does not."""
    scene = scene_from_dict(small_gripper(2, 1))
    model = Model(scene)
    _fail_solves_from_the_fourth_analysis(monkeypatch, first=5)
    d = optimize(scene, scene.uniform_design(), Settings(cost="lin", max_iter=2, optimizer=optimizer),
                 progress=False, model=model)
    assert d.status == "failed" and d.reason.startswith("final analysis:"), d.reason
    assert "above tolerance" in d.reason
    assert d.iterations == 2 and not d.evaluation.converged


@pytest.mark.parametrize("optimizer", ["nlopt_mma", "nlopt_ccsaq"])
def test_the_stopping_rules_stop_nlopt_too(optimizer: str) -> None:
    scene = scene_from_dict(small_gripper(2, 1))
    d = optimize(scene, scene.uniform_design(),
                 Settings(cost="lin", max_iter=20, stall_window=2, stall_rel=1e9, optimizer=optimizer), progress=False)
    assert d.status == "stalled" and "in 2 iterations" in d.reason, d.reason
    assert d.iterations == len(d.history) == 3  # the rule needs more than stall_window costs


def test_nlopt_writes_no_checkpoint_and_starts_over(tmp_path: Path) -> None:
    scene = scene_from_dict(small_gripper(2, 1))
    settings = Settings(cost="lin", max_iter=4, checkpoint_every=2, optimizer="nlopt_mma")
    first = optimize(scene, scene.uniform_design(), settings, out_dir=tmp_path / "run", progress=False)
    assert (tmp_path / "run").is_dir() and not (tmp_path / "run" / "checkpoint.npz").exists()
    again = optimize(scene, scene.uniform_design(), settings, out_dir=tmp_path / "run", progress=False)
    assert not again.already_finished and again.iterations == first.iterations == 4
    np.testing.assert_array_equal(again.x, first.x)


def test_the_mean_change_rule_off_has_the_fingerprint_of_runs_made_before_it() -> None:
    """A checkpoint written before ``mean_change_tol`` existed recorded settings without it; with the rule off
    (0) the fingerprint is computed from exactly those settings, so such a run resumes, and with it on it is
    another run."""
    import hashlib
    import json

    from fem.optim.optimize import run_fingerprint

    scene = scene_from_dict(cantilever_2d(8, 4))
    x0 = np.stack(scene.uniform_design())
    before = {k: v for k, v in Settings(mean_change_tol=0.0).as_dict().items() if k not in ("max_iter",
                                                                                             "mean_change_tol")}
    h = hashlib.sha256(json.dumps({"scene": scene.raw, "settings": before}, sort_keys=True, default=str).encode())
    h.update(np.ascontiguousarray(x0).tobytes())
    assert run_fingerprint(scene, Settings(mean_change_tol=0.0), x0) == h.hexdigest()[:16]
    assert run_fingerprint(scene, Settings(), x0) != h.hexdigest()[:16]
