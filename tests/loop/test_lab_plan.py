"""Test plans: exactly the paper's 41 poses in its order, repeats, cycles, the durability retest, files, CLI."""

from __future__ import annotations

import itertools

import pytest

from loop import cli
from loop.errors import LoopError
from loop.lab.plan import PAPER_POSES, PLAN_COLUMNS, build_plan, read_plan, select_poses, write_plan

T = (0.0, 2.5, 5.0, 7.5, 10.0)
R = (0.0, 15.0, 30.0, 45.0)


def test_the_paper_has_exactly_41_poses_in_its_order():
    assert len(PAPER_POSES) == 41
    assert [p.index for p in PAPER_POSES] == list(range(41))
    # translations: the 5 x 5 grid, dx the outer loop; rotations: the 4 x 4 grid, tx the outer loop
    assert [(p.dx_mm, p.dy_mm) for p in PAPER_POSES[:25]] == list(itertools.product(T, T))
    assert all(p.tx_deg == p.ty_deg == 0 for p in PAPER_POSES[:25])
    assert [(p.tx_deg, p.ty_deg) for p in PAPER_POSES[25:]] == list(itertools.product(R, R))
    assert all(p.dx_mm == p.dy_mm == 0 for p in PAPER_POSES[25:])
    assert [p.index for p in PAPER_POSES if p.is_centre] == [0, 25]
    assert len({p.as_tuple() for p in PAPER_POSES}) == 40  # the centre is the one pose tested twice


def test_the_full_protocol_per_design_and_object():
    rows = build_plan(["d1", "d2"])
    assert len(rows) == 2 * (3 * 41 * 10 + 10)
    assert [r["sequence"] for r in rows] == list(range(len(rows)))
    assert len({r["plan_id"] for r in rows}) == 1
    for design in ("d1", "d2"):
        mine = [r for r in rows if r["design_id"] == design]
        assert [r["cycle"] for r in mine] == list(range(len(mine)))  # one gripper, counted from 0
        for obj in ("sphere", "cube", "coin"):
            proto = [r for r in mine if r["object"] == obj and r["phase"] == "protocol"]
            assert len(proto) == 410
            assert [r["pose_index"] for r in proto] == [i for i in range(41) for _ in range(10)]
            assert [r["repeat"] for r in proto] == list(range(10)) * 41
        assert [r["object"] for r in mine][:410] == ["sphere"] * 410


def test_the_durability_retest_is_at_the_centre_after_250_cycles():
    rows = [r for r in build_plan(["d1"]) if r["design_id"] == "d1"]
    retest = [r for r in rows if r["phase"] == "durability"]
    assert len(retest) == 10
    assert [r["cycle"] for r in retest] == list(range(250, 260))
    assert all(r["object"] == "sphere" and r["pose_index"] == 0 and r["dx_mm"] == r["ty_deg"] == 0 for r in retest)
    before, after = rows[249], rows[260]
    assert before["pose_index"] == 24 and after["pose_index"] == 25  # between the translation and rotation grids


def test_smaller_plans_on_request():
    rows = build_plan(["d1"], objects=["cube"], repeats=2, poses="rotations")
    proto = [r for r in rows if r["phase"] == "protocol"]
    assert len(proto) == 16 * 2 and {r["object"] for r in rows} == {"cube"}
    assert [r["pose_index"] for r in proto][::2] == list(range(25, 41))
    retest = [r for r in rows if r["phase"] == "durability"]
    assert len(retest) == 2 and retest[0]["cycle"] == 250  # short plans: conditioning cycles, then the retest
    assert [p.index for p in select_poses("0,24,40")] == [0, 24, 40]
    none = build_plan(["d1"], objects=["coin"], repeats=1, poses="centre", durability_cycles=None)
    assert len(none) == 1 and none[0]["phase"] == "protocol"


def test_plan_id_is_a_digest_of_the_request():
    a = build_plan(["d1"], objects=["sphere"], repeats=1)
    b = build_plan(["d1"], objects=["sphere"], repeats=1)
    c = build_plan(["d1"], objects=["sphere"], repeats=2)
    assert a[0]["plan_id"] == b[0]["plan_id"] != c[0]["plan_id"]
    assert build_plan(["d1"], repeats=1, plan_id="r01/sphere")[0]["plan_id"] == "r01/sphere"


@pytest.mark.parametrize("suffix", [".csv", ".jsonl"])
def test_plan_files_round_trip(tmp_path, suffix):
    rows = build_plan(["d1"], objects=["sphere", "coin"], repeats=3, poses="0,5,30")
    path = write_plan(tmp_path / f"plan{suffix}", rows)
    assert read_plan(path) == rows
    assert list(rows[0]) == list(PLAN_COLUMNS)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"objects": ["banana"]}, "--objects"), ({"repeats": 0}, "--repeats"), ({"poses": "41"}, "--poses"),
    ({"vacuum_kPa": -740.0}, "--vacuum-kPa"), ({"design_ids": ["a b"]}, "design id"),
    ({"design_ids": ["a", "a"]}, "twice"),
])
def test_bad_requests_are_user_errors(kwargs, match):
    args = {"design_ids": ["d1"], **kwargs}
    with pytest.raises(LoopError, match=match):
        build_plan(**args)


def test_cli_writes_a_plan(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cli, "COMMAND_MODULES", ("loop.commands.lab",))
    out = tmp_path / "p.csv"
    assert cli.main(["lab", "plan", "d1", "d2", "--objects", "sphere", "--repeats", "2", "--out", str(out)]) == 0
    rows = read_plan(out)
    assert len(rows) == 2 * (41 * 2 + 2)
    assert "168 grasps" in capsys.readouterr().out
    assert cli.main(["lab", "plan", "d1", "--objects", "pebble"]) == 2
    assert "--objects pebble" in capsys.readouterr().err
