"""The virtual lab: responds plausibly and testably, matches the analytic contact patch, is deterministic."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from fem.scene import scene_from_dict
from loop import cli
from loop.errors import LoopError
from loop.lab.archive import DesignArchive
from loop.lab.contact import contact_forces, plane_obstacle, solve_lcp
from loop.lab.mechanics import GripperMechanics
from loop.lab.objects import GraspObject
from loop.lab.plan import build_plan, write_plan
from loop.lab.reports import block_means, fit_force, write_reports
from loop.lab.schema import read_log_file, validate_rows
from loop.lab.synthetic import pinch_gripper, write_design_folder
from loop.lab.virtual import GraspModel, emulate
from loop.lab.virtual_config import VirtualLabConfig, load_config
from tests.loop.lab_scenes import block, coarse_gripper

CENTRE = (0.0, 0.0, 0.0, 0.0)
POSES = [CENTRE, (2.5, 0.0, 0.0, 0.0), (5.0, 0.0, 0.0, 0.0), (0.0, 0.0, 15.0, 0.0), (0.0, 0.0, 45.0, 0.0)]
VACUA = [-5.0, -20.0, -40.0, -74.0]
FEATURES = {"finger_t_mm": 5.0, "membrane_t_mm": 5.0, "wall_t_mm": 5.0}


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    root = tmp_path_factory.mktemp("designs")
    scene_dict = coarse_gripper(5.0)
    grid = scene_from_dict(scene_dict).grid
    write_design_folder(root / "pinch", scene_dict, pinch_gripper(grid, **FEATURES))
    write_design_folder(root / "leaky", scene_dict, pinch_gripper(grid, hole_mm=(5.0, 10.0, 20.0, 30.0), **FEATURES))
    return DesignArchive(root)


@pytest.fixture(scope="module")
def pinch(archive):
    return GraspModel(archive.load("pinch"), VirtualLabConfig(), {"sphere": POSES, "cube": [CENTRE]}, VACUA)


def test_force_rises_with_vacuum_magnitude(pinch):
    f = [pinch.force("sphere", CENTRE, v)[0] for v in VACUA]
    assert f[0] == 0.0  # -5 kPa does not close the 1.5 mm gap
    assert f[1] < f[2] < f[3]
    assert f[3] > 0.2


def test_force_falls_with_pose_offset_for_a_pinch_design(pinch):
    f = {p: pinch.force("sphere", p, -74.0)[0] for p in POSES}
    assert f[CENTRE] > 0.2
    assert f[CENTRE] > f[(2.5, 0.0, 0.0, 0.0)] >= f[(5.0, 0.0, 0.0, 0.0)]
    assert f[(2.5, 0.0, 0.0, 0.0)] < 0.2 * f[CENTRE]  # the finger lands on the sphere: the grasp is too high
    assert f[CENTRE] > f[(0.0, 0.0, 15.0, 0.0)] > f[(0.0, 0.0, 45.0, 0.0)]
    # the approach stops where a finger meets the sphere: the offset grasp sits lower on the gripper
    assert pinch.centres[("sphere", (2.5, 0.0, 0.0, 0.0))] < pinch.centres[("sphere", CENTRE)] - 5.0


def test_zero_for_an_object_out_of_reach(pinch, archive):
    force, touched = pinch.force("cube", CENTRE, -74.0)  # 10.75 mm from each finger: beyond their stroke
    assert force == 0.0 and not touched
    plan = build_plan(["pinch"], objects=["cube"], repeats=3, poses="centre", durability_cycles=None)
    table, _ = emulate(plan, archive, seed=1)
    rows = table.to_pylist()
    assert all(r["failed"] and r["failure_mode"] == "no_contact" for r in rows)
    assert max(r["force_N"] for r in rows) < 0.05


def test_an_unsealed_design_holds_less_than_the_same_design_sealed(pinch, archive):
    leaky = GraspModel(archive.load("leaky"), VirtualLabConfig(), {"sphere": [CENTRE]}, [-74.0])
    assert leaky.mech.leak_ratio > 1e3 * pinch.mech.leak_ratio
    assert leaky.vacuum_at_gripper[-74.0] > 0.2 * -74.0  # the supply cannot hold the vacuum against the leak
    assert pinch.vacuum_at_gripper[-74.0] < 0.99 * -74.0
    assert leaky.force("sphere", CENTRE, -74.0)[0] < 0.5 * pinch.force("sphere", CENTRE, -74.0)[0]
    plan = build_plan(["leaky"], objects=["sphere"], repeats=2, poses="centre", durability_cycles=None)
    rows = emulate(plan, archive, seed=0)[0].to_pylist()
    assert all(r["vacuum_kPa"] > -30 for r in rows)


@pytest.mark.parametrize("k_n", [5.0, 1e6])
def test_contact_patch_matches_the_analytic_force(k_n):
    """A rigid flat pressed by delta into the bottom face of a clamped block (nu = 0): uniaxial, exact."""
    E, L, delta = 2.0, 6.0, 0.05
    scene = scene_from_dict(block(shape=(2, 3, 6), h=1.0, poisson=0.0, modulus=E))
    mech = GripperMechanics(scene, np.ones(scene.grid.shape, dtype=int))
    surf = mech.surface()
    bottom = np.nonzero(np.abs(surf.coords[:, 2]) < 1e-9)[0]
    zs, za = mech.half_compliance(surf.nodes[bottom], antisymmetric=True)
    on_plane = surf.on_plane[bottom]
    index = np.r_[np.arange(bottom.size), np.nonzero(~on_plane)[0]]
    side = np.r_[np.ones(bottom.size), -np.ones(int((~on_plane).sum()))]
    C = mech.full_compliance(zs, za, index, side)
    X = surf.coords[bottom][index] * np.stack([side, np.ones_like(side), np.ones_like(side)], axis=1)
    area = surf.area_mm2[bottom][index] * np.stack([side, np.ones_like(side), np.ones_like(side)], axis=1)
    A = 2 * 2.0 * 3.0  # the full block's face: twice the half model's
    assert -area[:, 2].sum() == pytest.approx(A)  # area vectors point out of the block
    plate = GraspObject("plate")

    def distance(points, shift):
        return plate.signed_distance(points, np.array([0.0, 0.0, delta]) + shift)

    from loop.lab.contact import Obstacle

    res = contact_forces(C, X, np.zeros_like(X), area, [Obstacle(np.arange(index.size), distance, True)], k_n,
                         margin_mm=1.0)
    exact = A * delta / (L / E + 1.0 / k_n)
    assert res.object_force_N == pytest.approx(exact, rel=1e-9)
    np.testing.assert_allclose(res.force_N / -area[:, 2], exact / A, rtol=1e-9)  # a uniform contact pressure
    if k_n > 1e5:
        assert res.object_force_N == pytest.approx(E * A * delta / L, rel=1e-4)


def test_mirrored_compliance_equals_the_full_models():
    """C from the symmetric and antisymmetric half models equals the full gripper's, across the mirror too."""
    half = scene_from_dict(block(shape=(2, 2, 3), poisson=0.3))
    full_dict = copy.deepcopy(block(shape=(4, 2, 3), poisson=0.3))
    full_dict["symmetry"] = []
    full = scene_from_dict(full_dict)
    mh = GripperMechanics(half, np.ones(half.grid.shape, dtype=int))
    mf = GripperMechanics(full, np.ones(full.grid.shape, dtype=int))
    gh, gf = half.grid, full.grid
    picks = [gh.node_index(0, 1, 0), gh.node_index(1, 0, 1), gh.node_index(2, 2, 0), gh.node_index(2, 1, 2)]
    zs, za = mh.half_compliance(np.array(picks), antisymmetric=True)
    index = np.array([0, 1, 2, 3, 1, 2, 3])
    side = np.array([1.0, 1, 1, 1, -1, -1, -1])
    C = mh.full_compliance(zs, za, index, side)
    full_nodes = []
    for k, s in zip(index, side, strict=True):
        i, j, kz = np.unravel_index(picks[k], gh.node_shape, order="F")
        full_nodes.append(gf.node_index(2 + int(s) * int(i), j, kz))
    zf, _ = mf.half_compliance(np.array(full_nodes), antisymmetric=False)
    np.testing.assert_allclose(C, zf, rtol=1e-8, atol=1e-10 * np.abs(zf).max())


def test_lab_mechanics_agrees_with_the_fem_model():
    """On a crisp design with an identity filter, the lab's vacuum response is fem.analysis.Model's."""
    from fem.analysis import Model

    data = coarse_gripper(5.0)
    data["filter"] = {"radius_mm": 1.0}  # no neighbour within reach: the identity
    data["output"].pop("spring_N_per_mm", None)
    data["elasticity"]["emin_ratio"] = 1e-9
    scene = scene_from_dict(data)
    mm = pinch_gripper(scene.grid, **FEATURES)
    x = np.stack([scene.grid.to_flat((mm >= n).astype(float)) for n in (1, 2, 3)])
    ev = Model(scene, elastic_solver=("direct", {"precision": "double"}),
               pressure_solver=("direct", {"precision": "double"})).evaluate(x, gradients=())
    mech = GripperMechanics(scene, mm)
    kept = np.repeat(mech.node_kept, 3)
    u_lab = mech.u1 * 0.15  # the scene's port: -150 Pa
    np.testing.assert_allclose(u_lab[kept], ev.u[kept], atol=1e-4 * np.abs(ev.u[kept]).max())


def test_deterministic_for_a_seed(archive):
    plan = build_plan(["pinch"], objects=["sphere"], repeats=3, poses="0,1,25", durability_cycles=None)
    a = emulate(plan, archive, seed=7)[0]
    b = emulate(plan, archive, seed=7)[0]
    c = emulate(plan, archive, seed=8)[0]
    assert a.equals(b)
    assert a.column("force_N").to_pylist() != c.column("force_N").to_pylist()
    forces = np.array(a.column("force_N").to_pylist()[:3])
    assert forces.std() > 0  # repeat-to-repeat noise


def test_wear_tears_the_gripper_after_its_fatigue_life(archive):
    cfg = VirtualLabConfig(fatigue_exponent=0.0, fatigue_cycles_at_break=5.0, fatigue_scatter_ln=0.0)
    plan = build_plan(["pinch"], objects=["sphere"], repeats=10, poses="centre", durability_cycles=None)
    rows = emulate(plan, archive, cfg, seed=0)[0].to_pylist()
    assert all(not r["failed"] for r in rows[:5])
    assert all(r["failed"] and r["failure_mode"] == "torn" and r["force_N"] < 0.05 for r in rows[5:])


def test_solve_lcp_meets_the_complementarity_conditions():
    rng = np.random.default_rng(3)
    M = rng.standard_normal((30, 30))
    W = M @ M.T + 0.1 * np.eye(30)
    q = rng.standard_normal(30)
    lam = solve_lcp(W, q)
    w = W @ lam + q
    assert lam.min() >= 0 and w.min() >= -1e-9 and abs(lam @ w) < 1e-8


def test_solve_lcp_on_a_semi_definite_matrix_from_coupled_duplicates():
    """Two candidates with identical coupling make W singular (and round-off slightly indefinite)."""
    rng = np.random.default_rng(5)
    M = rng.standard_normal((12, 8))
    M = np.vstack([M, M[:3]])  # three duplicated rows: rank 8 of 15
    W = M @ M.T
    W[0, 0] -= 1e-13 * W[0, 0]  # the round-off that broke a plain Cholesky factorisation
    q = rng.standard_normal(15)
    lam = solve_lcp(W, q, max_pivots=1)  # no exact pivoting: the factorised fallback decides
    w = W @ lam + q
    assert np.isfinite(lam).all() and lam.min() >= 0
    assert w.min() >= -1e-5 * np.abs(q).max() and abs(lam @ w) < 1e-5 * np.abs(q).max() * (1 + lam.sum())


def test_plate_obstacle_stops_a_rising_node():
    C = np.eye(3) * 2.0
    res = contact_forces(C, np.array([[0.0, 0.0, 9.0]]), np.array([[0.0, 0.0, 3.0]]), np.array([1.0]),
                         [plane_obstacle(np.array([0]), 10.0)], k_n=1e9, margin_mm=0.5)
    assert res.u[0, 2] == pytest.approx(1.0, abs=1e-6)  # stopped at the plate
    assert res.force_N[0] == pytest.approx(1.0, rel=1e-6)  # (3 - 1) mm / 2 mm/N


def test_config_is_strict(tmp_path):
    (tmp_path / "c.toml").write_text("[virtual_lab]\nfriction_coefficient = 0.4\nmax_contact_nodes = 50\n")
    cfg = load_config(tmp_path / "c.toml")
    assert cfg.friction_coefficient == 0.4 and cfg.max_contact_nodes == 50
    (tmp_path / "bad.toml").write_text("[virtual_lab]\nfriction = 0.4\n")
    with pytest.raises(LoopError, match="unknown key"):
        load_config(tmp_path / "bad.toml")
    with pytest.raises(LoopError, match="noise_cv"):
        VirtualLabConfig(noise_cv=-1.0)


def test_the_documented_config_file_holds_the_defaults():
    from tests.loop.lab_scenes import ROOT

    assert load_config(ROOT / "experiments" / "lab" / "virtual_lab.toml") == VirtualLabConfig()


def test_cli_emulate_and_report(archive, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cli, "COMMAND_MODULES", ("loop.commands.lab",))
    plan = write_plan(tmp_path / "plan.csv", build_plan(["pinch", "leaky"], objects=["sphere"], repeats=2,
                                                        poses="0,1,25,26", durability_cycles=4))
    assert cli.main(["lab", "emulate", str(plan), "--designs", str(archive.root), "--seed", "2"]) == 0
    log = tmp_path / "plan.log.parquet"
    raw, cols, first = read_log_file(log)
    good, bad = validate_rows(raw, cols, first_line=first, known_designs=archive.ids())
    assert not bad and len(good) == 2 * (4 * 2 + 2)
    assert (tmp_path / "plan.log.parquet.summary.json").is_file()
    assert "pinch:" in capsys.readouterr().out
    out = tmp_path / "report"
    assert cli.main(["lab", "report", str(log), "--designs", str(archive.root), "--out", str(out),
                     "--durability-cycles", "4"]) == 0
    for name in ("heatmap_sphere.png", "durability_sphere.png", "poses_pinch.png", "force_vs_simulation_sphere.png",
                 "report.json"):
        assert (out / name).stat().st_size > 0, name


def test_report_blocks_and_the_linear_fit():
    rows = [{"dx_mm": 0.0, "dy_mm": 0.0, "tx_deg": 0.0, "ty_deg": 0.0, "repeat": r % 2, "cycle": c, "force_N": f}
            for r, c, f in ((0, 0, 1.0), (1, 1, 3.0), (0, 250, 0.5), (1, 251, 0.5), (0, 252, 2.0), (1, 253, 2.0))]
    b = block_means(rows)
    assert (b.fresh_N, b.retest_N, b.pose25_N) == (2.0, 0.5, 2.0)
    se = {f"d{i}": (float(i), float(i % 3)) for i in range(8)}
    force = {d: 0.5 + 2.0 * s + 3.0 * dd for d, (s, dd) in se.items()}
    fit = fit_force(force, se)
    assert fit.r2 == pytest.approx(1.0) and np.allclose(fit.beta, (0.5, 2.0, 3.0))
    assert np.isnan(fit_force({"a": 1.0}, {"a": (1.0, 2.0)}).r2)  # too few designs for a fit


def test_reports_refuse_an_empty_log(tmp_path):
    from loop.lab.schema import ARROW_SCHEMA

    with pytest.raises(LoopError, match="no rows"):
        write_reports(ARROW_SCHEMA.empty_table(), tmp_path)


def test_cli_emulate_summary_stores_an_endless_life_as_null(archive, tmp_path, monkeypatch):
    """A gripper that never strains (or holds no material) has infinite cycles to failure, which JSON cannot
    hold: the summary says null and the command succeeds."""
    import loop.lab.virtual as virtual

    monkeypatch.setattr(cli, "COMMAND_MODULES", ("loop.commands.lab",))
    monkeypatch.setattr(virtual.GraspModel, "wear", lambda self, seed: (0.0, float("inf")))
    plan = write_plan(tmp_path / "plan.csv", build_plan(["pinch"], objects=["sphere"], repeats=1, poses="0",
                                                        durability_cycles=None))
    assert cli.main(["lab", "emulate", str(plan), "--designs", str(archive.root)]) == 0
    summary = json.loads((tmp_path / "plan.log.parquet.summary.json").read_text())
    assert summary["designs"][0]["cycles_to_failure"] is None


def test_a_zero_pivot_gets_a_weak_foundation_instead_of_stopping_the_plan(monkeypatch):
    """PARDISO stops at a zero pivot when the thresholded structure is a mechanism (two designs of the 100-design
    surrogate set did); the lab then factors K + 1e-9 max(diag K) I. The first factorisation is made to fail as
    PARDISO did there."""
    import fem.solve
    from fem.errors import FemError

    scene = scene_from_dict(block(shape=(2, 3, 6)))
    sound = GripperMechanics(scene, np.ones(scene.grid.shape, dtype=int))
    real = fem.solve.make_solver
    calls = {"n": 0}

    def make_solver(*args, **kwargs):
        solver = real(*args, **kwargs)
        prepare = solver.prepare

        def failing_once(K):
            calls["n"] += 1
            if calls["n"] == 1:
                raise FemError("PARDISO phase 22 failed: zero pivot")
            return prepare(K)

        solver.prepare = failing_once
        return solver

    monkeypatch.setattr(fem.solve, "make_solver", make_solver)  # imported by GripperMechanics at build time
    patched = GripperMechanics(scene, np.ones(scene.grid.shape, dtype=int))
    assert patched.foundation and not sound.foundation
    # on a sound structure the foundation changes nothing visible
    assert np.allclose(patched.u1, sound.u1, rtol=1e-6, atol=1e-12 * np.abs(sound.u1).max())
