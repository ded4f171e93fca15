"""Campaigns on named fidelity levels: ``level = ...`` in ``[fidelity.*]`` builds the level from the scene as base."""

from __future__ import annotations

import json

import numpy as np
import pytest

from loop import cli
from loop.campaign.config import load_config
from loop.campaign.evaluate import design_id
from loop.campaign.record import worker_config
from loop.campaign.state import CampaignPaths
from tests.loop.campaign_helpers import write_campaign

LEVELS = {"screening": '\nlevel = "2d"\nmax_iter = 2', "full": '\nlevel = "4mm"'}


def _with_levels(path, screening=LEVELS["screening"], full=LEVELS["full"]):
    text = path.read_text()
    text = text.replace('scene = "screen.toml"', 'scene = "screen.toml"' + screening, 1)
    text = text.replace('scene = "full.toml"\nmax_iter = 3', 'scene = "full.toml"' + full, 1)
    path.write_text(text)
    return path


def test_a_level_is_built_from_the_scene_and_brings_its_iteration_cap(tmp_path):
    cfg = load_config(_with_levels(write_campaign(tmp_path)))
    assert (cfg.screening.level, cfg.full.level) == ("2d", "4mm")
    assert cfg.screening.settings.max_iter == 2  # the table's own cap wins
    # the [optimize] table names max_iter = 3 for both levels, which wins over the level's 150
    assert cfg.full.settings.max_iter == 3
    assert cfg.screening.load_scene().grid.shape == (25, 50)  # the 2 mm section of the 50 x 100 mm domain
    assert cfg.full.load_scene().grid.shape == (12, 12, 25)  # gripper_4mm.toml's grid
    assert cfg.two_levels


def test_without_a_max_iter_the_level_cap_applies(tmp_path):
    path = write_campaign(tmp_path)
    path.write_text(path.read_text().replace("max_iter = 3\ncheckpoint_every = 1", "checkpoint_every = 1", 1))
    cfg = load_config(_with_levels(path, full='\nlevel = "4mm"'))
    assert cfg.full.settings.max_iter == 150 and cfg.screening.settings.max_iter == 2


def test_the_level_names_its_run_folders(tmp_path):
    plain = load_config(write_campaign(tmp_path / "a"))
    levelled = load_config(_with_levels(write_campaign(tmp_path / "b")))
    params = {"layers": 1}
    assert design_id(plain.full, params) != design_id(levelled.full, params)
    # the same level from the same base names the same folder; the pressure model is part of the name
    again = load_config(_with_levels(write_campaign(tmp_path / "c")))
    assert design_id(again.full, params) == design_id(levelled.full, params)
    assert levelled.full.identity() == {"level": "4mm", "pressure": "darcy"} and plain.full.identity() == {}


def test_a_worker_rebuilds_the_same_levels_from_the_published_record(tmp_path):
    cfg = load_config(_with_levels(write_campaign(tmp_path / "c")))
    record = {"config": json.loads(json.dumps(cfg.as_dict(), default=str)),
              "scenes": {"screening": cfg.screening.scene_path.read_text(), "full": cfg.full.scene_path.read_text()}}
    mine = worker_config(record, tmp_path / "worker", "journal")
    params = {"layers": 2}
    for a, b in ((cfg.screening, mine.screening), (cfg.full, mine.full)):
        assert (b.level, b.pressure, b.settings) == (a.level, a.pressure, a.settings)
        assert design_id(a, params) == design_id(b, params)
        assert b.load_scene().grid.shape == a.load_scene().grid.shape


@pytest.mark.slow
def test_a_campaign_screens_on_the_2d_section_and_tests_4mm_designs(tmp_path, monkeypatch):
    path = _with_levels(write_campaign(tmp_path, name="levels", rounds=1))
    text = path.read_text().replace("trials_per_round = 3\npromote = 2\ndesigns_per_round = 2",
                                    "trials_per_round = 2\npromote = 1\ndesigns_per_round = 1", 1)
    path.write_text(text)
    monkeypatch.setattr(cli, "COMMAND_MODULES", ("loop.commands.campaign",))
    assert cli.main(["campaign", "run", str(path), "--quiet"]) == 0
    cfg = load_config(path)
    (round_,) = CampaignPaths(cfg.campaign_dir).read_rounds()
    assert round_["status"] == "done" and len(round_["batch"]) == 1
    folders = {p.name: p for p in (cfg.campaign_dir / "designs").iterdir() if (p / "result.json").is_file()}
    shapes = {name: np.load(p / "design.npz")["x"].shape for name, p in folders.items()}
    assert sorted(s for n, s in shapes.items() if n.startswith("scr-")) == [(3, 25, 50)] * 2
    assert [s for n, s in shapes.items() if n.startswith("full-")] == [(3, 12, 12, 25)]
    origin = json.loads((folders[round_["batch"][0]] / "campaign.json").read_text())
    assert origin["level"] == "4mm" and origin["pressure"] == "darcy"
