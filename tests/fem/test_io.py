"""Atomic writes and CSV histories (fem.output.io)."""

from __future__ import annotations

import json
import os
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from fem.errors import FemError
from fem.output import io as fio
from fem.output.io import (
    append_csv_row,
    atomic_open,
    atomic_save_npz,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    read_csv_rows,
)


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def test_write_text_and_bytes_round_trip(tmp_path: Path) -> None:
    assert atomic_write_text(tmp_path / "a.txt", "héllo\nworld\n") == tmp_path / "a.txt"
    assert (tmp_path / "a.txt").read_text(encoding="utf-8") == "héllo\nworld\n"
    atomic_write_bytes(tmp_path / "b.bin", b"\x00\x01\xff")
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01\xff"
    atomic_write_text(tmp_path / "a.txt", "second")
    assert (tmp_path / "a.txt").read_text() == "second"
    assert _leftovers(tmp_path) == []


def test_new_file_gets_umask_permissions_not_0600(tmp_path: Path) -> None:
    mask = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "p.txt", "x")
    finally:
        os.umask(mask)
    assert stat.S_IMODE((tmp_path / "p.txt").stat().st_mode) == 0o644


def test_existing_file_keeps_its_permissions(tmp_path: Path) -> None:
    target = tmp_path / "p.txt"
    target.write_text("old")
    os.chmod(target, 0o640)
    atomic_write_text(target, "new")
    assert stat.S_IMODE(target.stat().st_mode) == 0o640


def test_exception_mid_write_keeps_old_file(tmp_path: Path) -> None:
    target = tmp_path / "result.json"
    target.write_text("old content")
    with pytest.raises(RuntimeError, match="boom"), atomic_open(target, "w") as fh:
        fh.write("half of the new cont")
        fh.flush()
        raise RuntimeError("boom")
    assert target.read_text() == "old content"
    assert _leftovers(tmp_path) == []


def test_failing_fsync_keeps_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "r.json"
    atomic_write_json(target, {"a": 1})

    def broken_fsync(fd: int) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(fio.os, "fsync", broken_fsync)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_json(target, {"a": 2})
    assert json.loads(target.read_text()) == {"a": 1}
    assert _leftovers(tmp_path) == []


def test_failing_npz_writer_keeps_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "design.npz"
    atomic_save_npz(target, rho=np.arange(4.0))

    def half_writer(fh: object, **arrays: object) -> None:
        fh.write(b"PK\x03\x04 partial zip")  # type: ignore[attr-defined]
        raise MemoryError("killed mid-way")

    monkeypatch.setattr(fio.np, "savez_compressed", half_writer)
    with pytest.raises(MemoryError):
        atomic_save_npz(target, rho=np.zeros(4))
    monkeypatch.undo()
    with np.load(target) as data:
        np.testing.assert_array_equal(data["rho"], np.arange(4.0))
    assert _leftovers(tmp_path) == []


def test_missing_folder_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FemError, match="does not exist"):
        atomic_write_text(tmp_path / "nope" / "a.txt", "x")


def test_json_sorted_indented_numpy_converted(tmp_path: Path) -> None:
    @dataclass
    class Metrics:
        cost: float
        ok: bool

    obj = {
        "b": np.float64(1.5),
        "a": np.arange(3),
        "c": {"z": np.int32(7), 2: np.bool_(True)},
        "m": Metrics(cost=np.float32(0.25), ok=False),
        "p": tmp_path / "x",
        "t": (1, None),
    }
    path = atomic_write_json(tmp_path / "r.json", obj)
    text = path.read_text()
    assert text.endswith("}\n")
    assert text.splitlines()[1] == '  "a": ['
    back = json.loads(text)
    assert list(back) == ["a", "b", "c", "m", "p", "t"]
    assert back["a"] == [0, 1, 2] and back["b"] == 1.5
    assert back["c"] == {"2": True, "z": 7}
    assert back["m"] == {"cost": 0.25, "ok": False}
    assert back["p"] == (tmp_path / "x").as_posix()
    assert back["t"] == [1, None]


@pytest.mark.parametrize(
    ("obj", "where"),
    [
        ({"metrics": {"cost": float("nan")}}, r"r\.json\.metrics\.cost is nan"),
        ({"x": np.array([[1.0, 2.0], [np.inf, 0.0]])}, r"r\.json\.x\[1, 0\] is inf"),
        ({"v": [1.0, np.float64("-inf")]}, r"r\.json\.v\[1\] is -inf"),
    ],
)
def test_json_refuses_nan_naming_the_entry(tmp_path: Path, obj: object, where: str) -> None:
    target = tmp_path / "r.json"
    target.write_text("{}")
    with pytest.raises(FemError, match=where):
        atomic_write_json(target, obj)
    assert target.read_text() == "{}"


def test_json_refuses_unknown_types(tmp_path: Path) -> None:
    with pytest.raises(FemError, match=r"r\.json\.f: cannot write a set"):
        atomic_write_json(tmp_path / "r.json", {"f": {1, 2}})


def test_npz_round_trip_exact_path_and_compressed(tmp_path: Path) -> None:
    rho = np.zeros((20, 10, 30))
    rho[3, 1, 0] = 1.0
    path = atomic_save_npz(tmp_path / "design.npz", rho=rho, mats=np.array([1, 2], dtype=np.int8))
    assert path.name == "design.npz"
    assert path.stat().st_size < rho.nbytes / 10  # compressed
    with np.load(path) as data:
        assert sorted(data.files) == ["mats", "rho"]
        np.testing.assert_array_equal(data["rho"], rho)
        assert data["mats"].dtype == np.int8


def test_npz_refuses_object_arrays(tmp_path: Path) -> None:
    with pytest.raises(FemError, match="dtype object"):
        atomic_save_npz(tmp_path / "d.npz", bad=np.array([{}, None], dtype=object))


HEADER = ["iteration", "cost", "change", "status"]


def test_csv_header_written_once_and_values_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "history.csv"
    append_csv_row(path, HEADER, [1, 0.1, np.float64(1 / 3), "running"])
    append_csv_row(path, HEADER, {"iteration": 2, "cost": 0.05, "change": None, "status": "a, b"})
    append_csv_row(path, HEADER, (3, float("nan"), 1e-300, "done"))
    lines = path.read_text().splitlines()
    assert lines[0] == "iteration,cost,change,status"
    assert len(lines) == 4
    rows = read_csv_rows(path)
    assert [r["iteration"] for r in rows] == [1, 2, 3]
    assert rows[0]["change"] == 1 / 3  # exact round trip
    assert rows[1]["change"] is None and rows[1]["status"] == "a, b"
    assert np.isnan(rows[2]["cost"]) and rows[2]["change"] == 1e-300
    assert read_csv_rows(path, convert=False)[0]["iteration"] == "1"


def test_csv_mismatched_header_refused(tmp_path: Path) -> None:
    path = tmp_path / "history.csv"
    append_csv_row(path, HEADER, [1, 0.1, 0.2, "ok"])
    with pytest.raises(FemError, match="has columns"):
        append_csv_row(path, ["iteration", "cost"], [2, 0.1])
    with pytest.raises(FemError, match=r"missing columns \['status'\]"):
        append_csv_row(path, HEADER, {"iteration": 2, "cost": 0.1, "change": 0.0})
    with pytest.raises(FemError, match="3 values for 4 columns"):
        append_csv_row(path, HEADER, [2, 0.1, 0.0])
    assert len(read_csv_rows(path)) == 1


def test_csv_torn_last_line_skipped_and_repaired(tmp_path: Path) -> None:
    path = tmp_path / "history.csv"
    append_csv_row(path, HEADER, [1, 0.1, 0.2, "ok"])
    with open(path, "ab") as fh:  # a writer killed mid-line
        fh.write(b"2,0.0")
    assert [r["iteration"] for r in read_csv_rows(path)] == [1]
    append_csv_row(path, HEADER, [2, 0.05, 0.1, "ok"])
    assert path.read_text().splitlines()[-1] == "2,0.05,0.1,ok"
    assert [r["cost"] for r in read_csv_rows(path)] == [0.1, 0.05]


def test_csv_torn_header_is_rewritten(tmp_path: Path) -> None:
    path = tmp_path / "history.csv"
    path.write_bytes(b"iteration,co")
    append_csv_row(path, HEADER, [1, 0.1, 0.2, "ok"])
    assert path.read_text() == "iteration,cost,change,status\n1,0.1,0.2,ok\n"


def test_read_missing_csv_is_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FemError, match="does not exist"):
        read_csv_rows(tmp_path / "history.csv")


def test_atomic_write_with_keeps_old_file_on_failure(tmp_path):
    from fem.output.io import atomic_write_with

    target = tmp_path / "f.step"
    target.write_bytes(b"old")

    def fail(tmp):
        assert tmp.suffix == ".step"  # writers that pick the format by the suffix see it
        tmp.write_bytes(b"half")
        raise OSError("disk full")

    with pytest.raises(OSError):
        atomic_write_with(target, fail)
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.step"]
    atomic_write_with(target, lambda tmp: tmp.write_bytes(b"new"))
    assert target.read_bytes() == b"new"


def test_json_safe_stores_non_finite_numbers_as_null(tmp_path):
    from fem.output.io import atomic_write_json, json_safe

    data = {"cost": float("nan"), "life": float("inf"), "ok": 1.5, "nested": [{"x": -float("inf")}, 2], "s": "a"}
    with pytest.raises(FemError, match="NaN or Infinity"):
        atomic_write_json(tmp_path / "bad.json", data)
    path = atomic_write_json(tmp_path / "good.json", json_safe(data))
    assert json.loads(path.read_text()) == {"cost": None, "life": None, "ok": 1.5, "nested": [{"x": None}, 2],
                                            "s": "a"}
