"""Fidelity levels (fem.fidelity): building, lengths, resampling between levels, the 2D section, fixed pressure."""

from __future__ import annotations

import numpy as np
import pytest

from fem.analysis import Model
from fem.errors import FemError
from fem.fidelity.levels import LEVELS, extrusion_level, get_level, level, level_scene_dict, resample_design
from fem.fidelity.regrid import regrid_scene_dict
from fem.fidelity.resample import overlap_weights
from fem.fidelity.section import section_scene_dict, section_selector
from fem.physics.filters import DensityFilter
from fem.physics.sealed_load import sealed_scene_dict
from fem.scene import load_scene, scene_from_dict
from loop.design.cppn import genome_for_design, initial_design
from tests.fem.scenes import small_gripper

GRIPPER = "experiments/scenes/gripper.toml"
GRIPPER_4MM = "experiments/scenes/gripper_4mm.toml"
SHAPES = {"2d": (25, 50), "4mm": (12, 12, 25), "2mm": (25, 25, 50), "1mm": (50, 50, 100)}


@pytest.fixture(scope="module")
def base():
    return load_scene(GRIPPER)


@pytest.fixture(scope="module")
def setups(base):
    return {name: level(name, base) for name in LEVELS}


def _cppn_start(scene, d: int = 0) -> np.ndarray:
    genome = genome_for_design(5 * d, np.random.default_rng([2024, d]))
    return np.stack([scene.grid.to_flat(v) for v in initial_design(genome, scene.grid.shape, scene.limits)])


# --- the levels ------------------------------------------------------------------------------------------
def test_every_level_builds_with_its_element_count(setups):
    for name, setup in setups.items():
        g = setup.scene.grid
        assert g.shape == SHAPES[name], name
        assert g.dim == LEVELS[name].dimension
        assert g.n_elements == int(np.prod(SHAPES[name]))
        np.testing.assert_allclose(g.lengths, (50.0, 100.0) if g.dim == 2 else (50.0, 50.0, 100.0))
        assert setup.settings.max_iter == LEVELS[name].max_iter
        assert setup.scene.darcy is not None and setup.pressure == "darcy"
    assert setups["1mm"].scene.grid.n_elements == 250_000


def test_4mm_level_is_the_shipped_4mm_scene_and_2mm_is_the_paper_scene(base, setups):
    shipped = load_scene(GRIPPER_4MM).raw
    built = setups["4mm"].scene.raw
    assert {k: v for k, v in built.items() if k != "description"} == \
        {k: v for k, v in shipped.items() if k != "description"}
    assert setups["2mm"].scene.raw == base.raw


def test_filter_radius_and_drainage_length_are_kept_in_mm(setups):
    # the base's 3 mm and 4 mm wherever the mesh resolves them; at 4 mm the floors (1.5 h, 2 h) bind,
    # as in gripper_4mm.toml: a 3 mm cone on 4.17 mm elements would reach no neighbour
    for name, setup in setups.items():
        s, h = setup.scene, min(setup.scene.grid.h)
        expected_r, expected_ds = (6.0, 8.0) if name == "4mm" else (3.0, 4.0)
        assert s.filter_radius_mm == pytest.approx(expected_r), name
        assert s.darcy.ds_mm == pytest.approx(expected_ds), name
        assert s.filter_radius_mm >= 1.5 * h - 1e-12
    for name in ("2d", "4mm", "2mm"):  # the filter couples neighbours on every level (not the identity)
        H = DensityFilter(setups[name].scene.grid, setups[name].scene.filter_radius_mm).matrix
        assert H.diagonal().max() < 1.0


def test_settings_table_wins_over_the_level_cap(base):
    assert level("4mm", base, {"max_iter": 7, "cost": "unpen"}).settings.max_iter == 7
    assert level("4mm", base, {"cost": "unpen"}).settings.max_iter == LEVELS["4mm"].max_iter


def test_unknown_level_names_the_valid_ones(base):
    with pytest.raises(FemError, match="'3mm' is unknown; choose one of 2d, 4mm, 2mm, 1mm"):
        level("3mm", base)
    with pytest.raises(FemError, match="2d, 4mm, 2mm, 1mm"):
        get_level("")
    with pytest.raises(FemError, match="pressure model 'none' is unknown; choose one of darcy, fixed"):
        level("2d", base, pressure="none")


def test_levels_need_a_3d_base():
    with pytest.raises(FemError, match="3D base scene"):
        level_scene_dict("4mm", small_gripper(2))


def test_extrusion_level_is_the_3d_level_of_the_same_element_size():
    assert extrusion_level("2d").name == "2mm"
    assert extrusion_level("4mm").name == "4mm"


# --- the 2D section ----------------------------------------------------------------------------------------
def test_section_selectors_drop_the_depth_axis():
    assert section_selector("xmax | ymin | ymax | zmin", 25.0) == "(xmax | zmin)"
    assert section_selector("zmax & box(40:50, 0:50, 100:100)", 25.0) == "(zmax & box(40:50, 100:100))"
    assert section_selector("ymin", 25.0) is None
    assert section_selector("box(0:10, 30:50, 0:2)", 25.0) is None  # the mid-plane y = 25 lies outside
    assert section_selector("~ymax & zmin", 25.0) == "(all & zmin)"
    with pytest.raises(FemError, match="plane\\(y=3\\) has no counterpart"):
        section_selector("plane(y=3)", 25.0)


def test_section_of_the_gripper_maps_faces_supports_and_output(setups):
    s = setups["2d"].scene
    assert s.formulation == "plane_strain" and s.thickness_mm == pytest.approx(50.0)
    assert s.symmetry == ("xmin",)
    assert [str(p.where) for p in s.pressures] == ["(xmax | zmin)", "zmax"]
    assert s.supports[0].components == ("x", "z")
    flange = s.supports[0].where.nodes(s.grid)
    np.testing.assert_allclose(np.sort(s.grid.node_coords[flange, 0]), np.arange(40.0, 50.1, 2.0))
    assert s.output.direction == (1.0, 0.0) and s.output.closing_sign == -1.0
    assert s.output.where.nodes(s.grid).size == 1  # the bottom outer corner: the edge of the 3D scene


def test_section_and_regrid_keep_nodal_load_resultants():
    data = small_gripper(3, darcy=False, shape=[4, 3, 6])
    data["loads"] = [{"where": "zmin & xmax", "force_N": [-1e-3, 2e-4, 5e-4]}]
    ref = Model(scene_from_dict(data)).f_ext.reshape(-1, 3).sum(axis=0)
    fine = Model(scene_from_dict(regrid_scene_dict(data, 1.0))).f_ext.reshape(-1, 3).sum(axis=0)
    np.testing.assert_allclose(fine, ref, rtol=1e-12)
    sec = Model(scene_from_dict(section_scene_dict(data))).f_ext.reshape(-1, 2).sum(axis=0)
    np.testing.assert_allclose(sec, ref[[0, 2]], rtol=1e-12)


def test_2d_level_analyses_to_finite_values_that_close_the_gripper(setups):
    scene = setups["2d"].scene
    model = Model(scene)
    assert scene.output.closing_sign == -1.0
    for x in (scene.uniform_design(), _cppn_start(scene, 0), _cppn_start(scene, 3)):
        ev = model.evaluate(x)
        assert ev.converged, ev.reason
        assert np.isfinite(ev.strain_energy_mJ) and ev.strain_energy_mJ > 0
        assert np.isfinite(ev.output_displacement_mm) and ev.output_displacement_mm < 0  # closing: towards x = 0
        assert np.isfinite(ev.energy_loss) and ev.energy_loss > 0
        assert all(np.all(np.isfinite(g)) for g in ev.gradients.values())


def test_2d_section_stands_for_the_whole_depth(setups):
    # thickness = L_y: the section's SE and D at the uniform design are the 3D values' size (measured: SE
    # 0.91 vs 1.06 mJ, D -0.071 vs -0.064 mm against the 4 mm mesh); a section of unit thickness is 50x off
    ev2 = Model(setups["2d"].scene).evaluate(setups["2d"].scene.uniform_design(), gradients=())
    ev3 = Model(setups["4mm"].scene).evaluate(setups["4mm"].scene.uniform_design(), gradients=())
    assert ev2.strain_energy_mJ == pytest.approx(ev3.strain_energy_mJ, rel=0.25)
    assert ev2.output_displacement_mm == pytest.approx(ev3.output_displacement_mm, rel=0.25)


# --- the fixed pressure load -------------------------------------------------------------------------------
def test_fixed_pressure_resultant_equals_the_darcy_load_resultant(setups, base):
    darcy = Model(setups["2d"].scene)
    fixed_setup = level("2d", base, {"cost": "unpen"}, pressure="fixed")
    fixed = Model(fixed_setup.scene)
    assert fixed_setup.scene.darcy is None and fixed_setup.scene.name == "gripper_2d_fixed"
    fz_fixed = fixed.f_ext.reshape(-1, 2)[:, 1].sum()
    # 150 Pa on the 50 mm x 50 mm (thickness) top face, pulling it up towards the port
    assert fz_fixed == pytest.approx(1.5e-4 * 50.0 * 50.0, rel=1e-12)
    for x in (darcy.scene.uniform_design(), _cppn_start(darcy.scene, 1)):
        ev = darcy.evaluate(x, gradients=())
        f_darcy = -(darcy.T @ ev.p)
        # divergence theorem: sum_a (T p)_z = oint p n_z dA, whatever the design
        assert f_darcy.reshape(-1, 2)[:, 1].sum() == pytest.approx(fz_fixed, rel=1e-9)
    ev = fixed.evaluate(_cppn_start(fixed.scene, 1), gradients=("strain_energy", "output_displacement"))
    assert ev.converged and ev.strain_energy_mJ > 0 and np.isfinite(ev.output_displacement_mm)
    assert ev.energy_loss == 0.0


def test_fixed_pressure_refuses_energy_loss_costs_and_non_face_vacuum(base):
    with pytest.raises(FemError, match="cost 'lin' .* is undefined; use cost 'unpen'"):
        level("4mm", base, pressure="fixed")
    data = small_gripper(3)
    data["pressure"][1]["where"] = "zmax & xmin"
    with pytest.raises(FemError, match="not one face"):
        sealed_scene_dict(data)


def test_fixed_pressure_3d_weights_are_consistent():
    data = small_gripper(3, shape=[4, 3, 6])
    model = Model(scene_from_dict(sealed_scene_dict(data)))
    fz = model.f_ext.reshape(-1, 3)[:, 2]
    g = model.grid
    top = np.isclose(g.node_coords[:, 2], g.lengths[2])
    assert fz[~top].max() == 0.0 and fz.sum() == pytest.approx(1.5e-4 * g.lengths[0] * g.lengths[1], rel=1e-12)
    # corner : edge : interior = 1/4 : 1/2 : 1 of one element face
    face = 1.5e-4 * g.h[0] * g.h[1]
    assert sorted(np.unique(np.round(fz[top] / face, 12))) == [0.25, 0.5, 1.0]


# --- resampling designs between levels ------------------------------------------------------------------
def test_resampled_uniform_design_keeps_its_volume_fractions_exactly(setups):
    for src in ("2d", "4mm", "2mm"):
        s = setups[src].scene
        x = s.uniform_design()
        for dst in LEVELS:
            y = resample_design(x, s.grid, setups[dst].scene.grid)
            assert y.shape == (3, setups[dst].scene.grid.n_elements)
            np.testing.assert_allclose(y, np.repeat(s.limits[:, None], y.shape[1], axis=1), rtol=0, atol=1e-15)


def test_resampling_keeps_the_volume_fractions_of_any_design(setups):
    rng = np.random.default_rng(3)
    g2, g4, gs = setups["2mm"].scene.grid, setups["4mm"].scene.grid, setups["2d"].scene.grid
    x = rng.random((3, g2.n_elements))
    for to in (g4, gs):
        np.testing.assert_allclose(resample_design(x, g2, to).mean(axis=1), x.mean(axis=1), rtol=1e-12)
    xs = rng.random((3, gs.n_elements))
    np.testing.assert_allclose(resample_design(xs, gs, g4).mean(axis=1), xs.mean(axis=1), rtol=1e-12)
    np.testing.assert_allclose(overlap_weights(12, 25).sum(axis=1), 1.0)


def test_extrusion_then_section_is_the_identity(setups):
    rng = np.random.default_rng(0)
    gs, g3 = setups["2d"].scene.grid, setups["2mm"].scene.grid
    x2 = rng.random((3, gs.n_elements))
    x3 = resample_design(x2, gs, g3)
    f3 = np.stack([g3.to_field(v) for v in x3])
    assert np.all(f3 == f3[:, :, :1, :])  # extruded: the same section at every y
    for section in ("mean", "mid"):
        np.testing.assert_allclose(resample_design(x3, g3, gs, section=section), x2, rtol=0, atol=1e-15)
    # shapes instead of grids, and grid-shaped input, give the same
    np.testing.assert_array_equal(resample_design(np.stack([gs.to_field(v) for v in x2]), gs.shape, g3.shape), x3)


def test_coarsening_and_refining_a_smooth_design_stays_close(setups):
    # 2 mm -> 4 mm -> 2 mm of a smooth field (amplitude 0.3): cell averages on the 4.17 mm cells and back;
    # measured max 0.021, RMS 0.0046; the tolerance leaves 2x: max 0.05, RMS 0.01
    g2, g4 = setups["2mm"].scene.grid, setups["4mm"].scene.grid
    c = g2.element_centres / np.array(g2.lengths)
    f = 0.5 + 0.3 * np.sin(np.pi * c[:, 0]) * np.cos(np.pi * c[:, 1]) * np.cos(np.pi * c[:, 2])
    x = np.stack([f, 0.5 * f, 0.25 * f])
    back = resample_design(resample_design(x, g2, g4), g4, g2)
    err = np.abs(back - x)
    assert err.max() < 0.05 and np.sqrt(np.mean(err**2)) < 0.01
    np.testing.assert_allclose(back.mean(axis=1), x.mean(axis=1), rtol=1e-12)


def test_resample_design_errors_name_the_problem(setups):
    g2, g4 = setups["2mm"].scene.grid, setups["4mm"].scene.grid
    with pytest.raises(FemError, match="from_grid \\(25, 25, 50\\) needs"):
        resample_design(np.zeros((3, 10)), g2, g4)
    with pytest.raises(FemError, match="section must be one of"):
        resample_design(np.zeros((3, g2.n_elements)), g2, (25, 50), section="max")
    from fem.mesh.grid import Grid

    with pytest.raises(FemError, match="same domain"):
        resample_design(np.zeros((3, g2.n_elements)), g2, Grid((12, 12, 25), (1.0, 1.0, 1.0)))


# --- gripforge optimize --level ---------------------------------------------------------------------------
def test_optimize_cli_builds_the_level_and_resamples_init(tmp_path, capsys):
    import json

    from loop.cli import main

    run2d = tmp_path / "r2d"
    assert main(["optimize", GRIPPER, "--level", "2d", "--max-iter", "3", "--out", str(run2d)]) == 0
    config = json.loads((run2d / "config.json").read_text())
    assert config["scene"]["name"] == "gripper_2d" and config["settings"]["max_iter"] == 3
    run4 = tmp_path / "r4"
    main(["optimize", GRIPPER, "--level", "4mm", "--init", str(run2d / "design.npz"), "--max-iter", "1",
          "--out", str(run4)])
    assert "resampled from grid (25, 50) to the level's (12, 12, 25)" in capsys.readouterr().out
    with np.load(run2d / "design.npz") as a, np.load(run4 / "design.npz") as b:
        assert b["x_init"].shape == (3, 12, 12, 25)
        np.testing.assert_allclose(b["x_init"].mean(axis=(1, 2, 3)), a["x"].mean(axis=(1, 2)), rtol=1e-12)
    assert main(["optimize", GRIPPER, "--level", "3mm"]) == 2
    assert "choose one of 2d, 4mm, 2mm, 1mm" in capsys.readouterr().err


def test_level_cap_is_a_default_under_the_settings_file_and_the_command_line(tmp_path):
    from loop.cli import load_settings

    path = tmp_path / "s.toml"
    path.write_text("[optimize]\nmax_iter = 9\n")
    assert load_settings(None, {"max_iter": None}, {"max_iter": 150}).max_iter == 150
    assert load_settings(str(path), {"max_iter": None}, {"max_iter": 150}).max_iter == 9
    assert load_settings(str(path), {"max_iter": 4}, {"max_iter": 150}).max_iter == 4
