"""``gripforge optimize``: kill and resume, the run folder, and user errors.

The kill test runs the command as a subprocess that holds still right after its checkpoint of iteration 6
is on disk (no race with the poll), sends it SIGKILL, reruns the same command to completion and compares the
design with an uninterrupted run (exact solves, so the two must agree bit for bit).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fem.output.io import read_csv_rows
from fem.output.vtk import read_vti
from fem.scene import scene_from_dict
from loop.cli import main
from tests.fem.scenes import small_gripper

REPO = Path(__file__).resolve().parents[2]
SHAPE = [10, 14]
MAX_ITER = 18
SETTINGS = {"cost": "lin", "n": 2.0, "max_iter": MAX_ITER, "checkpoint_every": 3, "change_tol": 1e-9,
            "stall_window": 1000, "seed": 7}


# --- a small TOML writer for the scene dictionaries ------------------------------------------------------


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"no TOML for {v!r}")


def toml_dumps(data: dict) -> str:
    """TOML for a scene-like dict: top-level values, tables and arrays of tables (one level deep)."""
    lines, tables = [], []
    for key, value in data.items():
        if isinstance(value, dict) or (isinstance(value, list) and value and all(isinstance(x, dict)
                                                                                  for x in value)):
            tables.append((key, value))
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    for key, value in tables:
        for item in value if isinstance(value, list) else [value]:
            lines.append(f"\n[[{key}]]" if isinstance(value, list) else f"\n[{key}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in item.items()]
    text = "\n".join(lines) + "\n"
    assert tomllib.loads(text) == data
    return text


def _scene_dict() -> dict:
    return small_gripper(2, 2, shape=SHAPE)  # exact (double-precision) factors: deterministic


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("cli")
    scene = root / "scene.toml"
    scene.write_text(toml_dumps(_scene_dict()))
    settings = root / "settings.toml"
    settings.write_text(toml_dumps({"optimize": SETTINGS}))
    return {"root": root, "scene": scene, "settings": settings}


def _command(files: dict, out: Path) -> list[str]:
    return [sys.executable, "-m", "loop.cli", "optimize", str(files["scene"]), "--settings", str(files["settings"]),
            "--out", str(out)]


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}


#: The victim: ``gripforge optimize`` whose checkpoint writer, once the checkpoint of iteration ``KILL_AT`` is on
#: disk, writes a marker file and waits to be killed, so the SIGKILL lands at a known point, however loaded the
#: machine (the marker's path is argv[1], the command's arguments follow).
KILL_AT = 6
VICTIM = f"""
import sys, time
import fem.optim.optimize
from loop.cli import main

save = fem.optim.optimize.atomic_save_npz

def save_then_hold(path, **arrays):
    save(path, **arrays)
    if str(path).endswith("checkpoint.npz") and int(arrays["iteration"]) >= {KILL_AT}:
        open(sys.argv[1], "w").close()
        time.sleep(600)

fem.optim.optimize.atomic_save_npz = save_then_hold
sys.exit(main(sys.argv[2:]))
"""


# --- kill and resume ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def runs(files: dict) -> dict:
    root = files["root"]
    whole, killed = root / "whole", root / "killed"
    logs = {name: open(root / f"{name}.log", "wb") for name in ("whole", "killed")}
    ref = victim = None
    try:
        # the uninterrupted run goes on beside the one we kill
        ref = subprocess.Popen(_command(files, whole), cwd=REPO, env=_env(), stdout=logs["whole"],
                               stderr=subprocess.STDOUT)
        marker = root / "victim-holds"
        victim = subprocess.Popen([sys.executable, "-c", VICTIM, str(marker), *_command(files, killed)[3:]],
                                  cwd=REPO, env=_env(), stdout=logs["killed"], stderr=subprocess.STDOUT)
        ckpt = killed / "checkpoint.npz"
        deadline = time.monotonic() + 120
        while not marker.exists():  # the victim holds still once its checkpoint of iteration KILL_AT is written
            assert victim.poll() is None, (root / "killed.log").read_text()[-2000:]
            assert time.monotonic() < deadline, "no checkpoint appeared in 120 s"
            time.sleep(0.05)
        victim.send_signal(signal.SIGKILL)
        victim.wait(timeout=30)
        with np.load(ckpt) as data:
            at_kill = {"iteration": int(data["iteration"]), "history": json.loads(str(data["history"])),
                       "seconds": float(data["seconds"])}
        killed_left_result = (killed / "result.json").exists()
        resumed = subprocess.run(_command(files, killed), cwd=REPO, env=_env(), capture_output=True, timeout=300)
        assert ref.wait(timeout=300) == 0, (root / "whole.log").read_text()[-2000:]
    finally:
        for proc in (ref, victim):
            if proc is not None and proc.poll() is None:
                proc.kill()
        for fh in logs.values():
            fh.close()
    return {"whole": whole, "killed": killed, "victim_rc": victim.returncode, "at_kill": at_kill,
            "killed_left_result": killed_left_result, "resumed": resumed}


def test_killed_run_is_really_killed_mid_run(runs: dict) -> None:
    assert runs["victim_rc"] == -signal.SIGKILL
    assert runs["at_kill"]["iteration"] == KILL_AT < MAX_ITER
    assert not runs["killed_left_result"]


def test_resumed_run_ends_with_the_uninterrupted_design(runs: dict) -> None:
    resumed = runs["resumed"]
    assert resumed.returncode == 0, resumed.stderr.decode()[-2000:]
    with np.load(runs["whole"] / "design.npz") as a, np.load(runs["killed"] / "design.npz") as b:
        assert a["x"].shape == (2, *SHAPE)
        assert np.array_equal(a["x"], b["x"])
        assert np.array_equal(a["r"], b["r"])
        assert np.array_equal(a["material_map"], b["material_map"])
    whole = json.loads((runs["whole"] / "result.json").read_text())
    again = json.loads((runs["killed"] / "result.json").read_text())
    assert again["cost"] == whole["cost"]
    assert again["iterations"] == whole["iterations"] == MAX_ITER
    assert again["seconds"] > runs["at_kill"]["seconds"] > 0  # the time before the kill is counted


def test_resumed_run_continued_from_the_checkpoint(runs: dict) -> None:
    """The rows before the kill are the checkpoint's, timings included: they were restored, not recomputed."""
    k = runs["at_kill"]["iteration"]
    rows = read_csv_rows(runs["killed"] / "history.csv")
    assert len(rows) == MAX_ITER
    saved = runs["at_kill"]["history"]
    assert [r["seconds"] for r in rows[:k]] == [h["seconds"] for h in saved]
    assert [r["cost"] for r in rows[:k]] == [h["cost"] for h in saved]


def test_result_json_has_every_metric(runs: dict) -> None:
    res = json.loads((runs["whole"] / "result.json").read_text())
    for key in ("status", "reason", "cost", "strain_energy_mJ", "output_displacement_mm", "energy_loss",
                "volume_fractions", "threshold_volumes", "sealing", "iterations", "seconds", "seed", "versions"):
        assert key in res, key
    assert res["status"] == "max_iter"
    assert str(MAX_ITER) in res["reason"]
    assert res["cost"] < res["initial_cost"]
    assert res["strain_energy_mJ"] > 0
    # the optimised gripper closes: D < 0 with closing_sign -1, and the closing displacement is -D
    assert res["output_displacement_mm"] < 0
    assert res["closing_displacement_mm"] == pytest.approx(-res["output_displacement_mm"])
    assert res["energy_loss"] > 0
    limits = {"A-30": 0.3, "A-85": 0.2}
    assert set(res["volume_fractions"]) == set(limits)
    for name, limit in limits.items():
        assert 0 < res["volume_fractions"][name] <= limit * (1 + 1e-3)
    assert res["iterations"] == MAX_ITER
    assert res["seconds"] > 0
    assert res["seed"] == 7
    assert res["versions"]["numpy"] == np.__version__
    assert res["versions"]["python"] == sys.version.split()[0]
    assert res["cost_function"]["kind"] == "lin" and res["cost_function"]["B"] > 0


def test_threshold_volumes_and_sealing_match_the_design(runs: dict) -> None:
    res = json.loads((runs["whole"] / "result.json").read_text())
    grid = scene_from_dict(_scene_dict()).grid
    with np.load(runs["whole"] / "design.npz") as data:
        mat_map = data["material_map"]
        r = data["r"]
        assert list(data["materials"]) == ["A-30", "A-85"]
    assert set(np.unique(mat_map)) <= {0, 1, 2}
    for k, name in enumerate(["A-30", "A-85"], start=1):
        tv = res["threshold_volumes"][name]
        assert tv["fraction"] == pytest.approx(np.mean(mat_map == k))
        assert tv["volume_mm3"] == pytest.approx(np.sum(mat_map == k) * grid.element_volume)
    assert np.array_equal(mat_map > 0, r[0] > 0.5)  # solid where the topology variable passes 0.5
    sealing = res["sealing"]
    assert sealing["checked"] is True
    assert isinstance(sealing["sealed"], bool)
    assert sealing["vacuum_faces"] == ["zmax"]
    assert sorted(sealing["atmosphere_faces"]) == ["xmax", "zmin"]
    assert sealing["sealed"] == (sealing["leak_paths"] == 0)


def test_history_csv_has_one_row_per_iteration(runs: dict) -> None:
    rows = read_csv_rows(runs["whole"] / "history.csv")
    res = json.loads((runs["whole"] / "result.json").read_text())
    assert [r["iteration"] for r in rows] == list(range(MAX_ITER))
    for column in ("cost", "SE", "D", "EL", "change", "vol1", "vol2", "max_constraint", "seconds"):
        assert column in rows[0], column
    assert rows[0]["cost"] == pytest.approx(res["initial_cost"], abs=1e-9)
    assert min(r["cost"] for r in rows) < rows[0]["cost"]
    assert all(r["change"] <= 0.1 + 1e-12 for r in rows)  # the move limit


def test_design_vti_round_trips(runs: dict) -> None:
    img = read_vti(runs["whole"] / "design.vti")
    assert img.dim == 2 and img.shape == tuple(SHAPE)
    assert set(img.cell_arrays) == {"r_A-30", "r_A-85", "material"}
    assert "pressure_MPa" in img.point_arrays
    with np.load(runs["whole"] / "design.npz") as data:
        np.testing.assert_array_equal(img.cell_arrays["material"], data["material_map"])
        np.testing.assert_allclose(img.cell_arrays["r_A-30"], data["r"][0], rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(img.cell_arrays["r_A-85"], data["r"][1], rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(img.point_arrays["pressure_MPa"], data["pressure_MPa"], rtol=1e-6, atol=1e-15)
    p = img.point_arrays["pressure_MPa"]
    assert p.shape == (SHAPE[0] + 1, SHAPE[1] + 1)
    np.testing.assert_allclose(p[:, -1], -1.5e-4)  # the vacuum port, z = Lz
    np.testing.assert_allclose(p[:, 0], 0.0, atol=1e-15)  # atmosphere below
    np.testing.assert_allclose(p[-1, :-1], 0.0, atol=1e-15)  # atmosphere outside
    assert p.min() >= -1.5e-4 * (1 + 1e-9) and p.max() <= 1e-12


def test_run_folder_has_plots_and_config(runs: dict) -> None:
    for name in ("convergence.png", "design.png"):
        data = (runs["whole"] / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
    config = json.loads((runs["whole"] / "config.json").read_text())
    assert config["scene"] == _scene_dict()
    assert config["settings"] == {**config["settings"], **SETTINGS}
    assert config["cost"]["E_id"] is not None and config["cost"]["B"] is not None


# --- user errors: one line, exit 2, no traceback ---------------------------------------------------------


def _write_settings(root: Path, name: str, table: dict) -> Path:
    path = root / name
    path.write_text(toml_dumps({"optimize": table}))
    return path


def _one_line_error(stderr: str, *needles: str) -> None:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("gripforge optimize: error:"), lines[0]
    assert "Traceback" not in stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def test_unknown_settings_key_is_one_line_and_exit_2_in_a_subprocess(files: dict) -> None:
    bad = _write_settings(files["root"], "typo.toml", {"mvoe": 0.2})
    out = files["root"] / "typo_run"
    cmd = [sys.executable, "-m", "loop.cli", "optimize", str(files["scene"]), "--settings", str(bad),
           "--out", str(out)]
    proc = subprocess.run(cmd, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    _one_line_error(proc.stderr, "mvoe", "[optimize]")
    assert not out.exists()  # nothing was started


@pytest.mark.parametrize("args, needles", [
    (["--move", "2"], ["optimize.move", "(0, 1]"]),
    (["--move", "0"], ["optimize.move"]),
    (["--n", "0"], ["optimize.n"]),
    (["--n", "nan"], ["optimize.n"]),
    (["--max-iter", "0"], ["optimize.max_iter"]),
])
def test_bad_command_line_setting_is_one_line_and_exit_2(files: dict, capsys, args, needles) -> None:
    out = files["root"] / "bad_run"
    rc = main(["optimize", str(files["scene"]), "--out", str(out), *args])
    assert rc == 2
    _one_line_error(capsys.readouterr().err, *needles)
    assert not out.exists()


@pytest.mark.parametrize("table, needles", [
    ({"move": 2.0}, ["optimize.move"]),
    ({"move": 1.5, "cost": "lin"}, ["optimize.move"]),
    ({"checkpoint_every": 0}, ["optimize.checkpoint_every"]),
    ({"optimizer": "adam"}, ["optimize.optimizer"]),
])
def test_bad_settings_file_value_is_one_line_and_exit_2(files: dict, capsys, table, needles) -> None:
    bad = _write_settings(files["root"], "bad.toml", table)
    rc = main(["optimize", str(files["scene"]), "--settings", str(bad), "--out", str(files["root"] / "bad_run")])
    assert rc == 2
    _one_line_error(capsys.readouterr().err, *needles)


def test_settings_file_with_another_table_is_one_line_and_exit_2(files: dict, capsys) -> None:
    bad = files["root"] / "table.toml"
    bad.write_text("[optimise]\nmove = 0.2\n")
    rc = main(["optimize", str(files["scene"]), "--settings", str(bad), "--out", str(files["root"] / "bad_run")])
    assert rc == 2
    _one_line_error(capsys.readouterr().err, "optimise", "[optimize]")


def test_initial_design_of_the_wrong_shape_is_one_line_and_exit_2(files: dict, capsys) -> None:
    design = files["root"] / "wrong.npz"
    np.savez(design, x=np.full((2, 4, 4), 0.2))
    rc = main(["optimize", str(files["scene"]), "--init", str(design), "--out", str(files["root"] / "bad_run")])
    assert rc == 2
    _one_line_error(capsys.readouterr().err, "--init", "shape")


def test_non_numeric_penalty_parameter_is_one_line_and_exit_2(files: dict, capsys) -> None:
    bad = _write_settings(files["root"], "auto.toml", {"cost": "exp", "B": "auto"})
    rc = main(["optimize", str(files["scene"]), "--settings", str(bad), "--out", str(files["root"] / "bad_run")])
    assert rc == 2
    _one_line_error(capsys.readouterr().err, "B")
