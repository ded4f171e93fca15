"""Scene validation: every mistake names its key; nothing is silently ignored."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest

from fem.errors import FemError
from fem.scene import load_scene, scene_from_dict
from loop.cli import main
from tests.fem.scenes import small_gripper

SCENES = Path(__file__).resolve().parents[2] / "experiments" / "scenes"


def _broken(edit) -> dict:
    d = copy.deepcopy(small_gripper())
    edit(d)
    return d


CASES = [
    (lambda d: d["elasticity"].update(poisson=0.5), "elasticity.poisson"),
    (lambda d: d["elasticity"].update(poisson="0.3"), "elasticity.poisson must be float"),
    (lambda d: d["elasticity"].update(poison=0.3), "poison"),
    (lambda d: d.update(colour="red"), "colour"),
    (lambda d: d["materials"][0].update(youngs_modulus_MPa=-1.0), "materials[0].youngs_modulus_MPa"),
    (lambda d: d["materials"][1].update(limit=1.5), "materials[1].limit"),
    (lambda d: d["materials"][1].update(limit=0.0), "materials[1].limit"),
    (lambda d: d["materials"][0].update(name="A-31"), "materials[0].name"),
    (lambda d: d["supports"][0].update(where="ymin & box(100:200, 0:1, 0:1)"), "matches no node"),
    (lambda d: d.update(supports=[]), "no supports"),
    (lambda d: d["supports"][0].update(components=["w"]), "supports[0].components"),
    (lambda d: d["grid"].update(shape=[4, 3]), "grid.shape"),
    (lambda d: d["grid"].update(element_size_mm=-2.0), "grid.element_size_mm"),
    (lambda d: d["darcy"].update(eps=2.0), "darcy.eps"),
    (lambda d: d.update(pressure=[]), "darcy needs at least one [[pressure]]"),
    (lambda d: d["pressure"][0].update(where="zmin &"), "pressure[0].where"),
    (lambda d: d["output"].update(direction=[0.0, 0.0, 0.0]), "output.direction"),
    (lambda d: d["elasticity"].update(formulation="plane_stress"), "elasticity.formulation"),
    (lambda d: d["elasticity"].update(emin_MPa=1.0), "emin"),
    (lambda d: d.update(symmetry=["wmin"]), "symmetry"),
]


@pytest.mark.parametrize(("edit", "needle"), CASES)
def test_bad_scene_fails_with_the_key_named(edit, needle: str) -> None:
    with pytest.raises(FemError, match=None) as info:
        scene_from_dict(_broken(edit))
    assert needle in str(info.value)


def test_shipped_scenes_load() -> None:
    names = sorted(p.stem for p in SCENES.glob("*.toml"))
    assert {"gripper", "topress_arch", "topress3d_base", "top3d_cantilever"} <= set(names)
    for name in names:
        scene = load_scene(SCENES / f"{name}.toml")
        assert scene.grid.n_elements > 0


def test_paper_gripper_scene_is_the_paper_domain() -> None:
    s = load_scene(SCENES / "gripper.toml")
    assert s.grid.lengths == (50.0, 50.0, 100.0)
    assert s.grid.n_elements == 31_250 and s.grid.n_dofs == 103_428
    assert [m.material.name for m in s.materials] == ["A-30", "A-85", "A-95"]
    assert [m.limit for m in s.materials] == [0.2, 0.1, 0.05]
    assert s.pressures[-1].value_MPa == pytest.approx(-1.5e-4)


def test_cli_reports_user_errors_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text((SCENES / "topress_arch.toml").read_text().replace("poisson = 0.3", "poisson = 0.5"))
    assert main(["analyze", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "elasticity.poisson" in err and "Traceback" not in err
    assert main(["analyze", str(tmp_path / "missing.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "broken.toml").write_text("name = [")
    assert main(["analyze", str(tmp_path / "broken.toml")]) == 2
    assert "not valid TOML" in capsys.readouterr().err
