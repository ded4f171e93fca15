"""Issue 17, fem side: unreadable files, write errors, memory, value ranges, checkpoints, run folders, progress.

Each test fails on the code before the fix: a traceback type other than :class:`FemError`, a value accepted
that should be refused, or a message/line that was missing.
"""

from __future__ import annotations

import errno
import io
import json
import math
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

import fem.output.io
from fem.errors import FemError
from fem.optim.optimize import Settings, optimize
from fem.output.io import atomic_write_json, read_npz_array, read_toml
from fem.output.plots import CONVERGENCE_METRICS
from fem.output.progress import Progress
from fem.scene import load_scene, scene_from_dict
from tests.fem.scenes import small_gripper

REPO = Path(__file__).resolve().parents[2]
SCENES = sorted((REPO / "experiments" / "scenes").glob("*.toml"))


# --- truncated or corrupt npz ----------------------------------------------------------------------------


def _npz(path: Path, **arrays) -> Path:
    np.savez_compressed(path, **arrays)
    return path


def test_truncated_npz_is_one_femerror_naming_the_file(tmp_path: Path) -> None:
    good = _npz(tmp_path / "good.npz", x=np.full((1, 6, 8), 0.3))
    bad = tmp_path / "half.npz"
    bad.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(FemError, match=r"--design .*half\.npz: truncated or corrupt"):
        read_npz_array(bad, "x", "--design")


def test_npz_with_a_corrupt_member_is_one_femerror(tmp_path: Path) -> None:
    """A valid zip directory whose compressed member does not inflate (zlib.error inside numpy)."""
    good = _npz(tmp_path / "good.npz", x=np.random.default_rng(0).random((2, 50, 40)))
    raw = bytearray(good.read_bytes())
    with zipfile.ZipFile(good) as zf:
        info = zf.getinfo("x.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    for i in range(start + 20, start + 200):
        raw[i] ^= 0xFF
    bad = tmp_path / "flipped.npz"
    bad.write_bytes(bytes(raw))
    with pytest.raises(FemError, match=r"flipped\.npz: (truncated or corrupt|not a readable)"):
        read_npz_array(bad, "x", "--init")


def test_garbage_and_pickled_files_are_one_femerror(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"PK\x03\x04" + b"x" * 100)
    with pytest.raises(FemError, match="garbage.npz"):
        read_npz_array(garbage, "x", "design file")
    pickled = tmp_path / "obj.npz"
    np.savez(pickled, x=np.array([{"a": 1}], dtype=object))
    with pytest.raises(FemError, match="obj.npz"):
        read_npz_array(pickled, "x", "design file")


def test_non_finite_design_array_is_refused_by_the_reader(tmp_path: Path) -> None:
    path = _npz(tmp_path / "nan.npz", x=np.array([[0.5, np.nan]]))
    with pytest.raises(FemError, match="NaN or infinite"):
        read_npz_array(path, "x", "--design")


# --- non-UTF-8 TOML -----------------------------------------------------------------------------------


def test_non_utf8_toml_is_one_femerror(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes('name = "Gr\u00fcn"\n'.encode("latin-1"))
    with pytest.raises(FemError, match=r"latin1\.toml is not UTF-8 text \(byte 0xfc"):
        read_toml(path, "scene file")
    with pytest.raises(FemError, match="not UTF-8"):
        load_scene(path)


# --- write errors name the file -----------------------------------------------------------------------


def test_disk_full_while_writing_names_the_destination_and_leaves_no_temp(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(fem.output.io.os, "fsync", full)
    target = tmp_path / "result.json"
    with pytest.raises(OSError) as err:
        atomic_write_json(target, {"a": 1})
    assert err.value.errno == errno.ENOSPC
    assert err.value.filename == str(target)
    described = fem.output.io.describe_os_error(err.value)
    assert "ENOSPC" in described and str(target) in described
    assert list(tmp_path.iterdir()) == []


# --- memory estimate ----------------------------------------------------------------------------------


def _with_shape(shape: list[int]) -> dict:
    d = small_gripper(3, 1, shape=[4, 3, 6])
    d["grid"]["shape"] = shape
    return d


def test_a_grid_that_cannot_fit_is_refused_at_once_naming_the_estimate_and_the_memory() -> None:
    t0 = time.perf_counter()
    with pytest.raises(FemError, match=r"grid\.shape = \[1200, 1200, 2500\].* needs about [\d,.]+ GB.*"
                                       r"this machine has [\d,.]+ GB"):
        scene_from_dict(_with_shape([1200, 1200, 2500]))
    assert time.perf_counter() - t0 < 5.0  # before the fix: node arrays of 3.6e9 elements, then a MemoryError


def test_memory_estimate_is_compared_with_the_given_memory() -> None:
    grid = scene_from_dict(_with_shape([4, 3, 6])).grid
    estimate = grid.memory_estimate()
    assert 0 < estimate["peak"] < 1e9
    assert grid.check_memory(available_bytes=1e12) == estimate["peak"]
    with pytest.raises(FemError, match="GB"):
        grid.check_memory(available_bytes=estimate["peak"] / 2)


def test_memory_estimate_bounds_the_measured_peak_of_the_paper_mesh() -> None:
    """Measured: 1.57 GB resident after building the 2 mm gripper model and one analysis; the estimate is above."""
    grid = load_scene(REPO / "experiments/scenes/gripper.toml").grid
    assert 1.57e9 < grid.memory_estimate()["peak"] < 4e9


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_every_shipped_scene_loads_and_its_estimate_fits_this_machine(path: Path) -> None:
    import psutil

    scene = load_scene(path)
    assert 0 < scene.grid.memory_estimate(scene.darcy is not None)["peak"] < psutil.virtual_memory().total


def test_the_1mm_level_with_its_multigrid_is_estimated_above_its_measured_peak() -> None:
    """The 1 mm level's scene says solver 'auto' (the multigrid on 788,103 dofs): estimated 4.8 GB, an upper bound
    of the 3.6 GB peak that experiments/bench/level_1mm.py measured (stencil assembly, torch engine)."""
    from fem.fidelity.levels import level_scene_dict
    from fem.mesh import grid as grid_module
    from fem.mesh.grid import Grid
    from fem.scene import _memory_inputs
    from fem.solve import AUTO_MG_DOFS

    assert grid_module.AUTO_MG_DOFS == AUTO_MG_DOFS
    data = level_scene_dict("1mm", REPO / "experiments/scenes/gripper.toml")
    solver, cells = _memory_inputs(data, 1.0)
    assert solver == "auto" and cells == 3.0
    grid = Grid(tuple(data["grid"]["shape"]), (1.0, 1.0, 1.0))
    measured = json.loads((REPO / "experiments/bench/level_1mm.json").read_text())["peak_rss_MB"] * 2**20
    estimate = grid.memory_estimate(True, solver, cells)["peak"]
    assert measured < estimate < 1.5 * measured
    assert grid.memory_estimate(True, "direct", cells)["peak"] > 3 * estimate  # the factor it does not build


def test_the_1mm_fidelity_level_is_estimated_below_24_gb() -> None:
    """250,000 hexes, 788,103 dofs: about 20 GB (assembly 11.5, float64 factor bound 14.6, Darcy 3.2)."""
    import psutil

    from fem.fidelity.levels import level, level_scene_dict
    from fem.mesh.grid import Grid

    data = level_scene_dict("1mm", REPO / "experiments/scenes/gripper.toml")
    grid = Grid(tuple(data["grid"]["shape"]), (1.0, 1.0, 1.0))
    peak = grid.memory_estimate(True)["peak"]
    assert 15e9 < peak < 24e9
    if psutil.virtual_memory().total > peak:  # refused only where it truly cannot fit
        assert level("1mm", REPO / "experiments/scenes/gripper.toml").scene.grid.n_elements == 250_000


# --- finite, in-range values --------------------------------------------------------------------------


def _gripper() -> dict:
    return small_gripper(2, 1, shape=[6, 8])


@pytest.mark.parametrize(("edit", "key"), [
    (lambda d: d["pressure"][1].update(value_MPa=-1e300), r"pressure\[1\]\.value_MPa"),
    (lambda d: d["pressure"][1].update(value_MPa=math.nan), r"pressure\[1\]\.value_MPa"),
    (lambda d: d["pressure"][1].update(value_MPa=-math.inf), r"pressure\[1\]\.value_MPa"),
    (lambda d: d["materials"][0].update(youngs_modulus_MPa=1e30), r"materials\[0\]\.youngs_modulus_MPa"),
    (lambda d: d["darcy"].update(kv=math.inf), r"darcy\.kv"),
    (lambda d: d["filter"].update(radius_mm=math.inf), r"filter\.radius_mm"),
    (lambda d: d["grid"].update(element_size_mm=[2.0, math.inf]), r"grid\.element_size_mm\[1\]"),
    (lambda d: d["output"].update(spring_N_per_mm=math.inf), r"output\.spring_N_per_mm"),
])
def test_non_finite_or_absurd_scene_values_are_refused_by_key(edit, key: str) -> None:
    d = _gripper()
    edit(d)
    with pytest.raises(FemError, match=key):
        scene_from_dict(d)


def test_absurd_load_is_refused_by_key() -> None:
    d = small_gripper(2, 1, shape=[6, 8], darcy=False)
    d["loads"][0]["force_N"] = [-1e300, 0.0]
    with pytest.raises(FemError, match=r"loads\[0\]\.force_N\[0\]"):
        scene_from_dict(d)


@pytest.mark.parametrize("name", ["change_tol", "cost_tol", "stall_rel", "dual_ftol_rel"])
def test_infinite_settings_are_refused_by_key(name: str) -> None:
    with pytest.raises(FemError, match=f"optimize.{name}"):
        Settings.from_dict({name: math.inf})


# --- the default cost follows the scene ---------------------------------------------------------------


def test_default_cost_follows_the_scene() -> None:
    from fem.optim.optimize import default_cost

    assert default_cost(load_scene(REPO / "experiments/scenes/topress_arch.toml")) == "compliance"
    assert default_cost(load_scene(REPO / "experiments/scenes/gripper_4mm.toml")) == "lin"
    assert default_cost(scene_from_dict(small_gripper(2, 1, shape=[6, 8], darcy=False))) == "unpen"


# --- checkpoints, progress ----------------------------------------------------------------------------


SETTINGS = Settings(cost="lin", n=2.0, max_iter=4, checkpoint_every=2, change_tol=1e-9, stall_window=1000)


def test_corrupt_checkpoint_is_one_femerror_offering_to_start_over(tmp_path: Path) -> None:
    scene = scene_from_dict(_gripper())
    optimize(scene, scene.uniform_design(), SETTINGS, out_dir=tmp_path, progress=False)
    ckpt = tmp_path / "checkpoint.npz"
    ckpt.write_bytes(ckpt.read_bytes()[:200])
    with pytest.raises(FemError, match=r"checkpoint .*checkpoint\.npz: truncated or corrupt.*cannot be resumed.*"
                                       r"--overwrite"):
        optimize(scene, scene.uniform_design(), SETTINGS, out_dir=tmp_path, progress=False)


def test_the_last_cost_printed_is_the_final_cost() -> None:
    """Iteration lines show the design each step began from; the final line shows the one returned."""
    scene = scene_from_dict(_gripper())
    stream = io.StringIO()
    bar = Progress(SETTINGS.max_iter, stream=stream)
    design = optimize(scene, scene.uniform_design(), SETTINGS, progress=bar)
    lines = [ln for ln in stream.getvalue().splitlines() if "cost=" in ln]
    last = lines[-1]
    assert last.startswith(f"final after {design.iterations} iterations")
    printed = float(last.split("cost=")[1].split()[0])
    assert printed == pytest.approx(design.cost_value, rel=1e-3)


def test_convergence_panels_have_units() -> None:
    labels = dict(CONVERGENCE_METRICS)
    assert "(mJ)" in labels["SE"] and "(mm)" in labels["D"]


def test_convergence_title_says_the_status_in_words() -> None:
    from fem.output.run_folder import convergence_title

    scene = scene_from_dict(_gripper())
    design = optimize(scene, scene.uniform_design(), SETTINGS, progress=False)
    title = convergence_title(scene.name, design)
    assert "max_iter" not in title and "stopped at the iteration cap" in title and "cost lin" in title


# --- run folders --------------------------------------------------------------------------------------


def test_run_folder_names_the_keys_that_differ_and_resumes_the_same_run(tmp_path: Path) -> None:
    from fem.output.run_folder import RunFolder

    scene = scene_from_dict(_gripper())
    x0 = scene.uniform_design()
    folder = RunFolder(tmp_path / "R")
    folder.check(scene, SETTINGS, x0)
    folder.start(scene, SETTINGS, x0)
    recorded = json.loads((tmp_path / "R" / "config.json").read_text())
    assert recorded["settings"]["cost"] == "lin"
    RunFolder(tmp_path / "R").check(scene, Settings(**{**SETTINGS.as_dict(), "max_iter": 50}), x0)  # a larger cap
    other = Settings(**{**SETTINGS.as_dict(), "cost": "exp"})
    with pytest.raises(FemError, match=r"settings\.cost \('lin' -> 'exp'\).*--overwrite"):
        RunFolder(tmp_path / "R").check(scene, other, x0)
    with pytest.raises(FemError, match="initial_design"):
        RunFolder(tmp_path / "R").check(scene, SETTINGS, np.full_like(x0, 0.1))
    RunFolder(tmp_path / "R", overwrite=True).check(scene, other, x0)  # allowed: it will replace the run


def test_a_run_folder_recorded_before_the_mean_change_rule_is_the_run_with_the_rule_off(tmp_path: Path) -> None:
    from fem.output.run_folder import RunFolder

    scene = scene_from_dict(_gripper())
    x0 = scene.uniform_design()
    off = Settings(**{**SETTINGS.as_dict(), "mean_change_tol": 0.0})
    RunFolder(tmp_path / "R").start(scene, off, x0)
    config = tmp_path / "R" / "config.json"
    recorded = json.loads(config.read_text())
    del recorded["settings"]["mean_change_tol"]  # as a run written before the setting existed
    config.write_text(json.dumps(recorded))
    RunFolder(tmp_path / "R").check(scene, off, x0)  # the same run
    with pytest.raises(FemError, match=r"settings\.mean_change_tol \(absent -> 0\.0001\)"):
        RunFolder(tmp_path / "R").check(scene, Settings(**{**SETTINGS.as_dict(), "mean_change_tol": 1e-4}), x0)


def test_run_folder_that_could_not_start_is_removed(tmp_path: Path) -> None:
    from fem.output.run_folder import RunFolder

    scene = scene_from_dict(_gripper())
    folder = RunFolder(tmp_path / "a" / "b")
    folder.start(scene, SETTINGS, scene.uniform_design())
    assert (tmp_path / "a" / "b" / "config.json").is_file()
    folder.discard()
    assert list(tmp_path.iterdir()) == []


def test_non_utf8_history_csv_is_one_femerror(tmp_path: Path) -> None:
    from fem.output.io import read_csv_rows

    path = tmp_path / "history.csv"
    path.write_bytes(b"iteration,cost\n0,\xff\n")
    with pytest.raises(FemError, match=r"history\.csv is not UTF-8"):
        read_csv_rows(path)


def test_boolean_grid_shape_is_refused() -> None:
    d = _gripper()
    d["grid"]["shape"] = [True, 8]
    with pytest.raises(FemError, match="grid.shape"):
        scene_from_dict(d)
