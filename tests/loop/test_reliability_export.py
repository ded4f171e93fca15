"""Issue 17, ``gripforge export``: unreadable run folders and failing writes are one line; files load manifold.

Write failures are simulated (tests run as root, so chmod would not stop a
write): ``OSError(ENOSPC)`` from the atomic writer, ``OSError(EACCES)`` from
creating the folder.
"""

from __future__ import annotations

import errno
from pathlib import Path

import numpy as np
import pytest
import trimesh

import fem.cad.meshes as meshes
from tests.loop.test_export import NAMES, SHAPE, run_folder
from tests.loop.tiny import gripforge


def contact_map() -> np.ndarray:
    """Every material with voxels touching only along an edge and at a corner."""
    m = np.zeros(SHAPE, dtype=np.int32)
    m[0, 0, 0] = m[1, 1, 0] = 1  # along an edge
    m[2, 2, 2] = m[3, 3, 3] = 1  # at a corner
    m[0, 2, 4] = m[1, 3, 4] = 2
    m[3, 0, 5] = m[4, 1, 5] = 3
    m[4, 0, 0] = 2
    return m


def one_line_error(capsys, *words: str) -> str:
    captured = capsys.readouterr()
    err = captured.err
    assert err.count("\n") == 1 and err.startswith("gripforge export: error:"), err
    assert "Traceback" not in err + captured.out
    for w in words:
        assert w in err, err
    return err


def test_every_stl_and_3mf_of_an_export_loads_watertight(tmp_path, monkeypatch, capsys):
    run = run_folder(tmp_path / "run", contact_map())
    assert gripforge(monkeypatch, ["export", str(run), "--format", "stl,3mf"]) == 0
    out = run / "export"
    files = sorted(out.glob("*.stl")) + sorted(out.glob("*.3mf"))
    assert len(files) == len(NAMES) + 1
    for path in files:
        loaded = trimesh.load(path)
        parts = list(loaded.geometry.values()) if isinstance(loaded, trimesh.Scene) else [loaded]
        for mesh in parts:
            mesh.merge_vertices()
            assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0, path.name


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty"])
def test_a_corrupt_design_npz_is_one_line_and_writes_nothing(tmp_path, monkeypatch, capsys, damage):
    run = run_folder(tmp_path / "run", contact_map())
    npz = run / "design.npz"
    data = npz.read_bytes()
    npz.write_bytes({"truncated": data[: len(data) // 2], "garbage": b"\x00\xffnot a zip" * 40, "empty": b""}[damage])
    assert gripforge(monkeypatch, ["export", str(run), "--format", "stl"]) == 2
    one_line_error(capsys, "design.npz")
    assert not (run / "export").exists()


def test_a_config_that_is_not_utf8_is_one_line(tmp_path, monkeypatch, capsys):
    run = run_folder(tmp_path / "run", contact_map())
    (run / "config.json").write_bytes(b'{"scene": "\xff\xfe"}')
    assert gripforge(monkeypatch, ["export", str(run)]) == 2
    one_line_error(capsys, "config.json", "UTF-8")
    assert not (run / "export").exists()


def _full_disk_at(suffix: str, monkeypatch) -> None:
    real = meshes.atomic_write_bytes

    def write(path, data):
        if str(path).endswith(suffix):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data)

    monkeypatch.setattr(meshes, "atomic_write_bytes", write)


def test_a_full_disk_is_one_line_and_leaves_no_partial_export_nor_empty_folder(tmp_path, monkeypatch, capsys):
    run = run_folder(tmp_path / "run", contact_map())
    out = tmp_path / "new" / "deeper" / "export"
    _full_disk_at(".3mf", monkeypatch)  # the STL files are written first, then the disk is full
    assert gripforge(monkeypatch, ["export", str(run), "--format", "stl,3mf", "--out", str(out)]) == 2
    one_line_error(capsys, "ENOSPC", "--out")
    assert not (tmp_path / "new").exists()  # the folders this export created are gone again


def test_a_full_disk_keeps_an_earlier_export_in_the_folder(tmp_path, monkeypatch, capsys):
    run = run_folder(tmp_path / "run", contact_map())
    assert gripforge(monkeypatch, ["export", str(run), "--format", "stl"]) == 0
    out = run / "export"
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    _full_disk_at(".3mf", monkeypatch)
    assert gripforge(monkeypatch, ["export", str(run), "--format", "stl,3mf"]) == 2
    one_line_error(capsys, "ENOSPC")
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    assert set(after) == set(before)  # no new file, no temporary file
    assert all(p.endswith((".stl", ".json")) for p in after)


def test_a_folder_that_cannot_be_created_is_one_line(tmp_path, monkeypatch, capsys):
    run = run_folder(tmp_path / "run", contact_map())
    real = Path.mkdir

    def mkdir(self, *args, **kwargs):
        if self.name == "export":
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    out = tmp_path / "made" / "export"
    assert gripforge(monkeypatch, ["export", str(run), "--out", str(out)]) == 2
    one_line_error(capsys, "EACCES", str(out))
    assert not (tmp_path / "made").exists()


@pytest.mark.parametrize("argv, words", [(["--seed", "-1"], ("--seed", "non-negative")),
                                         (["--out", "FILE"], ("is a file",))])
def test_a_bad_seed_or_an_out_that_is_a_file_is_one_line(tmp_path, monkeypatch, capsys, argv, words):
    run = run_folder(tmp_path / "run", contact_map())
    argv = [str(run / "config.json") if a == "FILE" else a for a in argv]
    assert gripforge(monkeypatch, ["export", str(run), *argv]) == 2
    one_line_error(capsys, *words)
    assert not (run / "export").exists()
