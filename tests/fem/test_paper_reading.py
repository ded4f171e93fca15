"""The paper reading of the gripper (docs/method.md, "the paper reading"): the cost's ``L u`` term, penalty
parameters in watts, the paper's cost of a design, and its meaning of "returned the initial topology".

The paper cost is checked by hand on a small scene: ``L u`` summed from the raw displacement vector, EL converted
to watts from the model's number, and the formula ``-L u / SE + (EL - E_id) / B`` with ``B = 1 W`` and
``E_id = 0 W``; the optimiser's own cost, :func:`fem.physics.costs.paper_cost` and the run folder's record must
all equal it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fem.analysis import Model
from fem.errors import FemError
from fem.optim.optimize import Settings, optimize
from fem.output.io import json_safe
from fem.output.run_folder import RETURNED_INITIAL_BELOW, paper_terms, topology_change, write_run
from fem.physics.costs import PAPER_OUTPUT_NODES, CostFunction, paper_cost, power_in_model_units
from fem.physics.darcy import ENERGY_LOSS_W_PER_MODEL_UNIT
from fem.scene import load_scene, scene_from_dict
from tests.fem.scenes import small_gripper

ROOT = Path(__file__).resolve().parents[2]
CLOSING = -1.0


def _paper_scene() -> dict:
    """The small 3D gripper with the paper's output: five nodes of the outer bottom edge, summed, no spring."""
    raw = small_gripper(3, 2, shape=[4, 5, 6])  # 6 nodes along y at 2 mm: y = 0 .. 10
    raw["output"] = {"where": "zmin & xmax & box(8:8, 0:8, 0:0)", "direction": [1.0, 0.0, 0.0],
                     "closing_sign": CLOSING, "cost_term": "sum"}
    return raw


@pytest.fixture(scope="module")
def analysed() -> dict:
    scene = scene_from_dict(_paper_scene())
    model = Model(scene)
    rng = np.random.default_rng(3)
    x = rng.uniform(0.3, 0.9, size=(model.m, model.grid.n_elements))
    return {"scene": scene, "model": model, "x": x, "ev": model.evaluate(x)}


def test_the_output_set_has_five_nodes_and_sums_them(analysed: dict) -> None:
    scene = analysed["scene"]
    assert scene.output.where.nodes(scene.grid).size == PAPER_OUTPUT_NODES
    assert scene.output.cost_scale(scene.grid) == PAPER_OUTPUT_NODES
    mean = scene_from_dict({**_paper_scene(), "output": {**_paper_scene()["output"], "cost_term": "mean"}})
    assert mean.output.cost_scale(mean.grid) == 1.0


def test_paper_cost_of_a_small_scene_by_hand_equals_the_codes(analysed: dict) -> None:
    scene, ev = analysed["scene"], analysed["ev"]
    assert ev.converged and ev.spring_energy_mJ == 0.0
    nodes = scene.output.where.nodes(scene.grid)
    lu = CLOSING * ev.u[3 * nodes].sum()  # L u: the closing x displacements of the five nodes, summed
    assert lu > 0, "the test design should close the gripper"
    el_watts = ev.energy_loss * 1e9  # MPa mm^3/s -> W (docs/method.md)
    by_hand = -lu / ev.strain_energy_mJ + (el_watts - 0.0) / 1.0

    settings = Settings.from_dict({"cost": "lin", "n": 1.0, "B": "1 W", "E_id": "0 W"})
    cost = CostFunction("lin", 1.0, B=settings.B, E_id=settings.E_id, closing_sign=CLOSING,
                        output_scale=scene.output.cost_scale(scene.grid))
    assert cost.value_and_gradient(ev)[0] == pytest.approx(by_hand, rel=1e-12)
    delta = CLOSING * ev.output_displacement_mm  # the nodes' mean
    assert paper_cost("lin", 1.0, delta, ev.structural_strain_energy_mJ, ev.energy_loss_W) == pytest.approx(
        by_hand, rel=1e-12)
    assert paper_cost("unpen", 2.0, delta, ev.structural_strain_energy_mJ, ev.energy_loss_W) == pytest.approx(
        -lu / ev.strain_energy_mJ ** 0.5, rel=1e-12)
    assert paper_cost("exp", 1.0, delta, ev.structural_strain_energy_mJ, ev.energy_loss_W) is None


def test_summed_output_gradient_matches_central_differences(analysed: dict) -> None:
    model, x, scene = analysed["model"], analysed["x"], analysed["scene"]
    cost = CostFunction("unpen", 1.0, closing_sign=CLOSING, output_scale=scene.output.cost_scale(scene.grid))
    value, grad = cost.value_and_gradient(model.evaluate(x, gradients=cost.gradients))
    mean = CostFunction("unpen", 1.0, closing_sign=CLOSING)
    assert value == pytest.approx(PAPER_OUTPUT_NODES * mean.unpenalised(analysed["ev"]), rel=1e-12)
    h = 1e-5
    for k, e in [(0, int(np.argmax(np.abs(grad[0])))), (1, 7)]:
        xp, xm = x.copy(), x.copy()
        xp[k, e] += h
        xm[k, e] -= h
        fd = (cost.value_and_gradient(model.evaluate(xp))[0] - cost.value_and_gradient(model.evaluate(xm))[0]) / (2 * h)
        assert grad[k, e] == pytest.approx(fd, rel=1e-5, abs=1e-7 * np.abs(grad).max())


@pytest.mark.parametrize(("text", "watts"), [("1 W", 1.0), ("0.5W", 0.5), (" 2e-3 W ", 2e-3), ("0 W", 0.0),
                                             ("1643.7 W", 1643.7)])
def test_a_power_in_watts_is_the_models_number_times_1e9(text: str, watts: float) -> None:
    assert ENERGY_LOSS_W_PER_MODEL_UNIT == 1e9
    assert power_in_model_units("B", text) == pytest.approx(watts * 1e-9, rel=1e-15, abs=0.0)
    settings = Settings.from_dict({"B": text, "E_id": text} if watts > 0 else {"E_id": text})
    assert settings.E_id == pytest.approx(watts * 1e-9, rel=1e-15, abs=0.0)


@pytest.mark.parametrize("bad", ["auto", "1 kW", "W", "1 J", "one W"])
def test_a_power_that_is_not_watts_is_one_error_naming_the_field(bad: str) -> None:
    with pytest.raises(FemError, match=r"optimize\.B = .*watts such as '1 W'"):
        Settings.from_dict({"B": bad})


def test_cost_term_must_be_mean_or_sum() -> None:
    raw = _paper_scene()
    raw["output"]["cost_term"] = "total"
    with pytest.raises(FemError, match="cost_term"):
        scene_from_dict(raw)


def test_the_paper_scenes_have_five_output_nodes_and_no_spring() -> None:
    for name in ("gripper_paper", "gripper_paper_4mm"):
        scene = load_scene(ROOT / "experiments" / "scenes" / f"{name}.toml")
        assert scene.output.where.nodes(scene.grid).size == PAPER_OUTPUT_NODES
        assert scene.output.cost_term == "sum" and scene.output.spring_N_per_mm == 0.0


def test_a_run_records_the_paper_terms_and_counts_an_unchanged_topology_as_returned(tmp_path: Path) -> None:
    scene = scene_from_dict(_paper_scene())
    model = Model(scene)
    x0 = np.stack(scene.uniform_design())
    settings = Settings.from_dict({"cost": "lin", "max_iter": 3, "move": 0.01, "B": "1 W", "E_id": "0 W"})
    design = optimize(scene, x0, settings, progress=False, model=model)
    terms = paper_terms(model, design, x0)
    grid_shaped = np.stack([scene.grid.to_field(v) for v in x0])  # how the baseline passes its starts
    assert paper_terms(model, design, grid_shaped) == terms
    ev = design.evaluation
    assert terms["cost"] == pytest.approx(design.cost_value, rel=1e-9)  # the paper reading's cost is the paper's
    assert terms["D_over_SE_mm_per_mJ"] == pytest.approx(abs(ev.output_displacement_mm) / ev.strain_energy_mJ)
    assert 0.0 <= terms["topology_change"] <= 1.0
    write_run(tmp_path, model, design, settings, x0)
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["paper"] == json_safe(terms)
    assert result["energy_loss_W"] == pytest.approx(ev.energy_loss * 1e9, rel=1e-12)
    assert result["structural_strain_energy_mJ"] == ev.strain_energy_mJ  # no spring: SE is the structure's


def test_the_topology_change_compares_element_by_element_whatever_the_starts_layout() -> None:
    """The baseline passes grid-shaped starts ``(m, nx, ny, nz)``, the design is flat ``(m, nel)`` with x fastest:
    both must be compared in the same element order."""
    scene = scene_from_dict(_paper_scene())
    model = Model(scene)
    x0 = np.random.default_rng(5).uniform(0.0, 1.0, size=(model.m, model.grid.n_elements))
    design = optimize(scene, x0, Settings(cost="unpen", max_iter=1, move=0.01), progress=False, model=model)
    by_hand = topology_change(x0[0], design.x[0])
    grid_shaped = np.stack([scene.grid.to_field(v) for v in x0])
    assert paper_terms(model, design, x0)["topology_change"] == by_hand
    assert paper_terms(model, design, grid_shaped)["topology_change"] == by_hand
    assert by_hand < 0.1  # one step of 0.01 keeps the pattern; a scrambled order would give about 0.5


def test_topology_change_reads_the_shape_of_a_start_below_the_threshold() -> None:
    """A start scaled to a volume limit of 0.2 lies below 0.5 everywhere; a design that keeps its shape has changed
    nothing, one that moves its solid elsewhere everything, a random one about 2 f (1 - f)."""
    rng = np.random.default_rng(0)
    pattern = rng.random(10_000)
    start = 0.4 * pattern  # every value below 0.5
    kept = (pattern > 0.8).astype(float)  # the pattern's top 20 %, solid
    assert topology_change(start, kept) == 0.0 < RETURNED_INITIAL_BELOW
    moved = (pattern < 0.2).astype(float)
    assert topology_change(start, moved) == pytest.approx(0.4, abs=0.02)
    unrelated = (rng.random(10_000) > 0.8).astype(float)
    assert topology_change(start, unrelated) == pytest.approx(2 * 0.2 * 0.8, abs=0.03)
