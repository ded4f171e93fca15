"""gripforge export: every format, exact volumes, orientation through every exporter, mirroring, errors."""

from __future__ import annotations

import json
import sys
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest
import trimesh

from fem.cad import step_available
from fem.output.io import atomic_save_npz, atomic_write_json
from fem.output.vtk import read_vti
from loop.errors import LoopError
from loop.export import export_run
from tests.loop.tiny import fields_from_map, gripforge, tiny_scene_dict

NS = {"m": "http://schemas.microsoft.com/3dmanufacturing/core/2015/02"}
NAMES = ("A-30", "A-85", "A-95")
H = (1.0, 2.0, 3.0)  # distinct element sizes per axis lock the axis mapping
SHAPE = (5, 4, 6)


def run_folder(path, material_map, h=H, symmetry=True):
    """A run folder as write_run leaves it, reduced to what export reads (config.json, design.npz)."""
    path.mkdir(parents=True, exist_ok=True)
    scene = tiny_scene_dict(shape=material_map.shape, h=h, symmetry=symmetry)
    atomic_write_json(path / "config.json", {"scene": scene, "settings": {}, "cost": {}})
    r = fields_from_map(material_map)
    atomic_save_npz(path / "design.npz", x=r, r=r, material_map=material_map, x_init=r,
                    materials=np.array(NAMES))
    return path


def asymmetric_map():
    """A-30 as an L off the symmetry plane, A-85 one voxel, A-95 a bar: no axis can be swapped unnoticed.

    A-30: x in [1, 4), y in [1, 3), z in [0, 2), plus x in [1, 2), y in [1, 3), z in [2, 5).
    A-85: voxel (4, 3, 5).  A-95: x in [2, 4), y = 0, z = 3.
    """
    m = np.zeros(SHAPE, dtype=np.int32)
    m[1:4, 1:3, 0:2] = 1
    m[1:2, 1:3, 2:5] = 1
    m[4, 3, 5] = 2
    m[2:4, 0, 3] = 3
    return m


EXPECTED_BOUNDS = {  # voxel index ranges [lo, hi) per axis
    "A-30": ((1, 1, 0), (4, 3, 5)),
    "A-85": ((4, 3, 5), (5, 4, 6)),
    "A-95": ((2, 0, 3), (4, 1, 4)),
}


def test_every_format_writes_its_files(tmp_path, monkeypatch, capsys):
    mat = asymmetric_map()
    run = run_folder(tmp_path / "run", mat)
    formats = "stl,3mf,vti" + (",step" if step_available() else "")
    assert gripforge(monkeypatch, ["export", str(run), "--format", formats]) == 0
    out = run / "export"
    names = sorted(p.name for p in out.iterdir())
    expected = ["design.3mf", "design.vti", "design_A-30.stl", "design_A-85.stl", "design_A-95.stl",
                "design_export.json"] + (["design.step"] if step_available() else [])
    assert names == sorted(expected)
    assert all((out / n).stat().st_size > 0 for n in names)
    # the cover report is printed: voxels against boxes, exact, per material
    text = capsys.readouterr().out
    for name in NAMES:
        line = next(ln for ln in text.splitlines() if ln.strip().startswith(f"{name}:"))
        assert f"{int((mat == NAMES.index(name) + 1).sum())} voxels in" in line and "exact" in line
    # 3MF: one named object per material
    with zipfile.ZipFile(out / "design.3mf") as z:
        root = ET.fromstring(z.read("3D/3dmodel.model"))
    assert [o.get("name") for o in root.iter(f"{{{NS['m']}}}object")] == list(NAMES)
    # VTI: the material map comes back unchanged, with the grid's spacing
    img = read_vti(out / "design.vti")
    np.testing.assert_array_equal(img.cell_arrays["material"], mat)
    assert img.spacing_mm == H and img.origin_mm == (0.0, 0.0, 0.0)
    report = json.loads((out / "design_export.json").read_text())
    assert [m["n_voxels"] for m in report["materials"]] == [int((mat == k).sum()) for k in (1, 2, 3)]
    assert all(m["exact"] for m in report["materials"])


def test_stl_volume_per_material_is_voxel_count_times_element_volume(tmp_path):
    rng = np.random.default_rng(3)
    mat = rng.choice(4, size=SHAPE, p=[0.4, 0.3, 0.2, 0.1]).astype(np.int32)
    report = export_run(run_folder(tmp_path / "run", mat), ["stl"], seed=5)
    ev = float(np.prod(H))
    for k, name in enumerate(NAMES, start=1):
        mesh = trimesh.load(tmp_path / "run" / "export" / f"design_{name}.stl")
        n = int((mat == k).sum())
        # STL stores float32: vertices moved off an edge or corner where voxels touch round at ~1e-7 (issue 17)
        assert mesh.volume == pytest.approx(n * ev, rel=1e-6)
        assert report.materials[k - 1].n_voxels == n and report.materials[k - 1].volume_mm3 == pytest.approx(n * ev)
        assert report.materials[k - 1].exact and 1 <= report.materials[k - 1].n_boxes <= n


def test_asymmetric_design_keeps_its_orientation_in_stl_3mf_and_vti(tmp_path):
    mat = asymmetric_map()
    run = run_folder(tmp_path / "run", mat)
    export_run(run, ["stl", "3mf", "vti"])
    out = run / "export"
    with zipfile.ZipFile(out / "design.3mf") as z:
        root = ET.fromstring(z.read("3D/3dmodel.model"))
    objects = {o.get("name"): o for o in root.iter(f"{{{NS['m']}}}object")}
    h = np.array(H)
    for name, (lo, hi) in EXPECTED_BOUNDS.items():
        want = np.array([np.array(lo) * h, np.array(hi) * h])
        np.testing.assert_allclose(trimesh.load(out / f"design_{name}.stl").bounds, want, atol=1e-5)  # float32
        v = np.array([[float(e.get(c)) for c in "xyz"] for e in objects[name].iter(f"{{{NS['m']}}}vertex")])
        np.testing.assert_allclose([v.min(axis=0), v.max(axis=0)], want, atol=1e-12)
    img = read_vti(out / "design.vti")
    assert img.cell_arrays["material"][4, 3, 5] == 2 and img.cell_arrays["material"][2, 0, 3] == 3
    np.testing.assert_array_equal(img.cell_arrays["r_A-30"], (mat >= 1).astype(float))


def test_full_gripper_mirrors_at_x0_and_doubles_the_volume(tmp_path):
    mat = asymmetric_map()
    mat[0, 1:3, 0:2] = 1  # touches the symmetry plane: the two halves fuse there
    run = run_folder(tmp_path / "run", mat)
    half = export_run(run, ["stl"])
    full = export_run(run, ["stl", "vti"], full=True)
    h = np.array(H)
    for k, name in enumerate(NAMES):
        assert full.materials[k].volume_mm3 == pytest.approx(2 * half.materials[k].volume_mm3)
        m_half = trimesh.load(run / "export" / f"design_{name}.stl")
        m_full = trimesh.load(run / "export" / f"design_full_{name}.stl")
        assert m_full.volume == pytest.approx(2 * m_half.volume, rel=1e-9)
        lo, hi = (np.array(b) * h for b in EXPECTED_BOUNDS[name])
        lo[0] = 0.0 if name == "A-30" else lo[0]
        np.testing.assert_allclose(m_full.bounds[:, 0], [-hi[0], hi[0]], atol=1e-5)
        np.testing.assert_allclose(m_full.bounds[:, 1:], [lo[1:], hi[1:]], atol=1e-5)
    body = trimesh.load(run / "export" / "design_full_A-30.stl")
    assert body.body_count == 1  # fused across x = 0, not two touching bodies
    img = read_vti(run / "export" / "design_full.vti")
    assert img.shape == (2 * SHAPE[0], *SHAPE[1:]) and img.origin_mm[0] == -SHAPE[0] * H[0]
    np.testing.assert_array_equal(img.cell_arrays["material"][SHAPE[0]:], mat)
    np.testing.assert_array_equal(img.cell_arrays["material"][: SHAPE[0]], mat[::-1])


def test_full_needs_the_symmetry_plane(tmp_path, monkeypatch, capsys):
    run = run_folder(tmp_path / "run", asymmetric_map(), symmetry=False)
    assert gripforge(monkeypatch, ["export", str(run), "--full"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "symmetry" in err and err.startswith("gripforge export: error:")


def test_step_without_opencascade_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "OCP", None)  # `import OCP` fails even where it is installed
    run = run_folder(tmp_path / "run", asymmetric_map())
    assert gripforge(monkeypatch, ["export", str(run), "--format", "stl,step"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("gripforge export: error: STEP export needs OpenCASCADE") and "gripforge[step]" in err
    assert not (run / "export").exists()  # checked before anything is written


@pytest.mark.parametrize("case", ["no folder", "no design.npz", "bad format", "empty design"])
def test_user_mistakes_are_one_line_errors(tmp_path, monkeypatch, capsys, case):
    run = run_folder(tmp_path / "run", asymmetric_map())
    argv = ["export", str(run)]
    if case == "no folder":
        argv[1] = str(tmp_path / "nowhere")
    elif case == "no design.npz":
        (run / "design.npz").unlink()
    elif case == "bad format":
        argv += ["--format", "obj"]
    else:
        run_folder(run, np.zeros(SHAPE, dtype=np.int32))
    assert gripforge(monkeypatch, argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("gripforge export: error:")
    with pytest.raises(LoopError):
        export_run(argv[1], ["obj"] if case == "bad format" else ["stl"])
