"""The actuated response: what the lab's mechanics says of a design before any object, written for the surrogate."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fem.scene import scene_from_dict
from loop import cli
from loop.errors import LoopError
from loop.lab.archive import DesignArchive
from loop.lab.response import design_response, ensure_responses
from loop.lab.synthetic import pinch_gripper, write_design_folder
from loop.lab.virtual import GraspModel
from loop.lab.virtual_config import VirtualLabConfig
from surrogate.errors import SurrogateError
from surrogate.response import (
    RESPONSE_FILE,
    RESPONSE_SCALARS,
    SURFACE_FILE,
    read_response,
    read_surface,
    response_scalars,
)
from tests.loop.lab_scenes import coarse_gripper

FEATURES = {"finger_t_mm": 5.0, "membrane_t_mm": 5.0, "wall_t_mm": 5.0}


@pytest.fixture()
def designs(tmp_path):
    scene_dict = coarse_gripper(5.0)
    grid = scene_from_dict(scene_dict).grid
    write_design_folder(tmp_path / "pinch", scene_dict, pinch_gripper(grid, **FEATURES))
    write_design_folder(tmp_path / "leaky", scene_dict, pinch_gripper(grid, hole_mm=(5.0, 10.0, 20.0, 30.0),
                                                                      **FEATURES))
    return tmp_path


def test_the_response_is_the_grasp_models_mechanics_without_an_object(designs):
    archive = DesignArchive(designs)
    resp, surfaces = design_response(archive.load("pinch"), vacuum_set_kPa=-74.0)
    model = GraspModel(archive.load("pinch"), VirtualLabConfig(), {}, [-74.0])
    assert resp["leak_ratio"] == pytest.approx(model.mech.leak_ratio)
    assert resp["vacuum_at_gripper_kPa"] == pytest.approx(model.vacuum_at_gripper[-74.0])
    assert resp["stroke_per_kPa_mm"] == pytest.approx(model.mech.stroke_per_kPa_mm)
    # the plate can only stop a node: the collapsed stroke is at most the linear one at the gripper's vacuum
    linear = resp["stroke_per_kPa_mm"] * abs(resp["vacuum_at_gripper_kPa"])
    assert 0 < resp["collapsed_stroke_mm"] <= linear * (1 + 1e-9)
    surface = model.u_state.reshape(-1, 3)[model.surf.nodes]
    assert resp["collapsed_stroke_mm"] == pytest.approx(np.linalg.norm(surface, axis=1).max())
    # the surface file is the whole gripper: the half model's surface and its mirror image
    n = model.surf.nodes.size
    np.testing.assert_allclose(surfaces["points_mm"][n:], surfaces["points_mm"][:n] * [-1.0, 1.0, 1.0])
    # two solves of the same system: equal to round-off (multithreaded BLAS sums in another order), the
    # numerically zero components included
    np.testing.assert_allclose(surfaces["displacement_mm"][:n], surface, rtol=1e-7, atol=1e-9 * np.abs(surface).max())
    assert surfaces["area_mm2"].shape == (2 * n,) and np.all(surfaces["area_mm2"] > 0)
    c = surfaces["compliance_mm_per_N"]
    assert c.shape == (2 * n,) and np.all(c > 0) and 1 <= resp["patches"] <= 80
    assert np.unique(c[:n]).size == resp["patches"]  # a patch's nodes share its representative's value
    leaky, _ = design_response(archive.load("leaky"), vacuum_set_kPa=-74.0)
    assert leaky["leak_ratio"] > 1e3 * resp["leak_ratio"]
    assert abs(leaky["vacuum_at_gripper_kPa"]) < abs(resp["vacuum_at_gripper_kPa"])


def test_ensure_writes_once_and_rewrites_stale_files(designs):
    dirs = [designs / "pinch", designs / "leaky"]
    seen = []
    assert ensure_responses(dirs, progress=lambda done, total: seen.append((done, total))) == 2
    assert seen == [(1, 2), (2, 2)]
    assert ensure_responses(dirs) == 0
    assert ensure_responses(dirs, vacuum_set_kPa=-40.0) == 2  # another set point: stale
    stale = json.loads((designs / "pinch" / RESPONSE_FILE).read_text())
    assert stale["vacuum_set_kPa"] == -40.0
    assert ensure_responses(dirs, VirtualLabConfig(stiffness_scale=2.0), -40.0) == 2


def test_the_surrogate_reads_what_the_lab_writes(designs):
    ensure_responses([designs / "pinch"])
    resp = read_response(designs / "pinch")
    x = response_scalars(resp)
    assert tuple(x) == RESPONSE_SCALARS
    assert x["vacuum_magnitude_kPa"] == pytest.approx(abs(resp["vacuum_at_gripper_kPa"]))
    assert x["log10_collapsed_stroke_mm"] == pytest.approx(np.log10(resp["collapsed_stroke_mm"]))
    surface = read_surface(designs / "pinch")
    assert surface.points.shape == surface.displacement.shape and surface.step == pytest.approx(5.0)


def test_a_missing_surface_makes_the_response_stale(designs):
    ensure_responses([designs / "pinch"])
    (designs / "pinch" / SURFACE_FILE).unlink()
    assert ensure_responses([designs / "pinch"]) == 1
    with pytest.raises(SurrogateError, match="arrays of the wrong shapes"):
        np.savez(designs / "pinch" / SURFACE_FILE, points_mm=np.zeros((3, 3)), displacement_mm=np.zeros((2, 3)),
                 area_mm2=np.zeros(3), compliance_mm_per_N=np.zeros(3), axis_mm=np.zeros(2), step_mm=np.array(1.0))
        read_surface(designs / "pinch")


@pytest.mark.parametrize("content, named", [(None, "no response.json"), ("{", "not readable JSON"),
                                            ({"version": 99}, "version 99"),
                                            ({"version": 2, "leak_ratio": "x"}, "leak_ratio")])
def test_a_missing_or_bad_file_names_the_fix(designs, content, named):
    path = designs / "pinch" / RESPONSE_FILE
    if content is not None:
        path.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(SurrogateError, match=named) as err:
        read_response(designs / "pinch")
    assert "gripforge lab respond" in str(err.value)


def test_cli_respond_takes_an_archive_or_run_folders(designs, capsys):
    assert cli.main(["lab", "respond", str(designs)]) == 0
    assert "wrote 2, 0 already current" in capsys.readouterr().out
    assert cli.main(["lab", "respond", str(designs / "pinch"), "--vacuum-kPa", "-50"]) == 0
    assert "wrote 1, 0 already current" in capsys.readouterr().out
    assert cli.main(["lab", "respond", str(designs / "nowhere")]) == 2
    assert "no such folder" in capsys.readouterr().err


def test_a_non_negative_vacuum_is_refused(designs):
    with pytest.raises(LoopError, match="vacuum_set_kPa must be negative"):
        design_response(DesignArchive(designs).load("pinch"), vacuum_set_kPa=10.0)
