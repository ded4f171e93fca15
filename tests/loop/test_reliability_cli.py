"""Issue 17, ``gripforge analyze`` and ``optimize``: one line instead of a traceback, and no run destroyed.

Each case runs :func:`loop.cli.main` in-process and checks the exit code, that stderr is one line (no
traceback), and what is (not) left on disk.
"""

from __future__ import annotations

import errno
import json
import time
from pathlib import Path

import numpy as np
import pytest

import fem.output.io
from loop.cli import main
from tests.fem.scenes import small_gripper
from tests.loop.test_cli_optimize import toml_dumps

REPO = Path(__file__).resolve().parents[2]
ARCH = REPO / "experiments" / "scenes" / "topress_arch.toml"
FAST = {"max_iter": 3, "checkpoint_every": 1, "change_tol": 1e-9, "stall_window": 1000}


def _run(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def scene(tmp_path: Path) -> Path:
    path = tmp_path / "scene.toml"
    path.write_text(toml_dumps(small_gripper(2, 1, shape=[6, 8])))
    return path


@pytest.fixture
def settings(tmp_path: Path) -> Path:
    path = tmp_path / "settings.toml"
    path.write_text(toml_dumps({"optimize": FAST}))
    return path


def _truncated(tmp_path: Path, shape: tuple[int, ...]) -> Path:
    good = tmp_path / "good.npz"
    np.savez_compressed(good, x=np.full(shape, 0.3))
    bad = tmp_path / "truncated.npz"
    bad.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    return bad


# --- unreadable inputs ---------------------------------------------------------------------------------


def test_analyze_with_a_truncated_design_is_one_line(tmp_path: Path, scene: Path,
                                                     capsys: pytest.CaptureFixture) -> None:
    rc, _, err = _run(capsys, "analyze", scene, "--design", _truncated(tmp_path, (1, 6, 8)))
    assert rc == 2
    assert "truncated.npz: truncated or corrupt" in _one_line(err)


def test_optimize_with_a_truncated_init_is_one_line_and_leaves_no_folder(tmp_path: Path, scene: Path,
                                                                         capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "R"
    rc, _, err = _run(capsys, "optimize", scene, "--init", _truncated(tmp_path, (1, 6, 8)), "--out", out)
    assert rc == 2 and "--init" in _one_line(err)
    assert not out.exists()


def test_non_utf8_scene_and_settings_are_one_line(tmp_path: Path, scene: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b'name = "\xff\xfe"\n')
    rc, _, err = _run(capsys, "analyze", bad)
    assert rc == 2 and "not UTF-8" in _one_line(err)
    rc, _, err = _run(capsys, "optimize", scene, "--settings", bad, "--out", tmp_path / "R")
    assert rc == 2 and "--settings" in _one_line(err) and "not UTF-8" in err
    assert not (tmp_path / "R").exists()


def test_absurd_pressure_is_one_line_naming_the_key(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "huge.toml"
    path.write_text(ARCH.read_text().replace('value_MPa = 1.0', 'value_MPa = -1e300'))
    rc, _, err = _run(capsys, "analyze", path, "--json")
    assert rc == 2 and "pressure[1].value_MPa" in _one_line(err)


def test_oversized_grid_is_refused_at_once(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "big.toml"
    text = (REPO / "experiments/scenes/topress3d_base.toml").read_text()
    path.write_text(text.replace("shape = [20, 20, 10]", "shape = [1200, 1200, 2500]"))
    t0 = time.perf_counter()
    rc, _, err = _run(capsys, "optimize", path, "--out", tmp_path / "R")
    assert time.perf_counter() - t0 < 10.0
    assert rc == 2 and "GB" in _one_line(err) and "grid.shape" in err
    assert not (tmp_path / "R").exists()


def test_analyze_json_is_valid_json_without_an_output_edge(capsys: pytest.CaptureFixture) -> None:
    """The arch has no output edge: D is NaN, which ``json.dumps`` printed as the invalid token NaN."""
    def refuse(token: str):
        raise ValueError(f"invalid JSON token {token}")

    rc, out, _ = _run(capsys, "analyze", ARCH, "--json")
    assert rc == 0
    data = json.loads(out, parse_constant=refuse)
    assert data["output_displacement_mm"] is None


# --- write errors --------------------------------------------------------------------------------------


def test_full_disk_is_one_line_naming_the_path_and_leaves_no_folder(tmp_path: Path, scene: Path, settings: Path,
                                                                     capsys: pytest.CaptureFixture,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(fem.output.io.os, "fsync", full)
    out = tmp_path / "runs" / "R"
    rc, _, err = _run(capsys, "optimize", scene, "--settings", settings, "--out", out)
    line = _one_line(err)
    assert rc == 2 and "No space left on device (ENOSPC)" in line and str(out) in line
    assert not (tmp_path / "runs").exists()


def test_read_only_folder_is_one_line(tmp_path: Path, scene: Path, settings: Path, capsys: pytest.CaptureFixture,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """Tests run as root, where chmod does not stop writes: the folder refuses new files as EROFS would."""
    def read_only(*args, dir=None, **kwargs):  # noqa: A002 - tempfile.mkstemp's own name
        raise OSError(errno.EROFS, "Read-only file system", str(Path(dir) / ".tmp"))

    monkeypatch.setattr(fem.output.io.tempfile, "mkstemp", read_only)
    out = tmp_path / "R"
    rc, _, err = _run(capsys, "optimize", scene, "--settings", settings, "--out", out)
    line = _one_line(err)
    assert rc == 2 and "EROFS" in line and str(out) in line
    assert not out.exists()


# --- run folders ---------------------------------------------------------------------------------------


def test_other_settings_refuse_the_folder_and_leave_the_first_run_byte_identical(
        tmp_path: Path, scene: Path, settings: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "R"
    rc, _, _ = _run(capsys, "optimize", scene, "--settings", settings, "--cost", "lin", "--out", out)
    assert rc == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    rc, _, err = _run(capsys, "optimize", scene, "--settings", settings, "--cost", "exp", "--out", out)
    line = _one_line(err)
    assert rc == 2 and "settings.cost ('lin' -> 'exp')" in line and "--out" in line and "--overwrite" in line
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before

    rc, stdout, _ = _run(capsys, "optimize", scene, "--settings", settings, "--cost", "lin", "--out", out)
    assert rc == 0 and stdout.startswith("already finished:") and "cost" in stdout
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before

    rc, _, _ = _run(capsys, "optimize", scene, "--settings", settings, "--cost", "exp", "--out", out, "--overwrite")
    assert rc in (0, 1)
    assert json.loads((out / "config.json").read_text())["settings"]["cost"] == "exp"


def test_corrupt_checkpoint_is_one_line_and_overwrite_starts_over(tmp_path: Path, scene: Path, settings: Path,
                                                                  capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "R"
    assert _run(capsys, "optimize", scene, "--settings", settings, "--out", out)[0] == 0
    ckpt = out / "checkpoint.npz"
    ckpt.write_bytes(ckpt.read_bytes()[:100])
    rc, _, err = _run(capsys, "optimize", scene, "--settings", settings, "--out", out, "--max-iter", "5")
    assert rc == 2 and "cannot be resumed" in _one_line(err) and "--overwrite" in err
    rc, _, _ = _run(capsys, "optimize", scene, "--settings", settings, "--out", out, "--max-iter", "5", "--overwrite")
    assert rc == 0 and json.loads((out / "result.json").read_text())["iterations"] == 5


def test_arch_optimizes_with_its_default_cost(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """The arch has no output edge: the default cost is compliance, not 'lin' (which needs one)."""
    out = tmp_path / "arch"
    rc, stdout, err = _run(capsys, "optimize", ARCH, "--max-iter", "1", "--out", out)
    assert rc == 0, err
    assert json.loads((out / "config.json").read_text())["settings"]["cost"] == "compliance"
    assert "D n/a mm" in stdout


def test_file_given_as_out_is_one_line(tmp_path: Path, scene: Path, capsys: pytest.CaptureFixture) -> None:
    target = tmp_path / "file"
    target.write_text("x")
    rc, _, err = _run(capsys, "optimize", scene, "--out", target)
    assert rc == 2 and "is a file" in _one_line(err)
