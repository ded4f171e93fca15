"""Issue 17: the campaign report a user wants to see (figures of the whole campaign; scores named by kind and unit).

A three-round tiny campaign (rounds 1-2 scored by the prior, round 3 by the surrogate v1 trained after round 2)
and a one-round campaign with two objectives, both on the virtual lab.
"""

from __future__ import annotations

import csv
import io
import json
import shutil

import numpy as np
import optuna
import pytest
from PIL import Image
from scipy.stats import spearmanr

from loop import cli
from loop.campaign import figures
from loop.campaign.config import load_config
from loop.campaign.report import campaign_status, score_kind, write_report
from loop.campaign.runner import run_campaign
from loop.campaign.state import CampaignPaths
from loop.campaign.storage import open_storage, round_study_name
from tests.loop.campaign_helpers import write_campaign

COMMANDS = ("loop.commands.campaign",)


def _strict_json(text: str):
    def refuse(name):
        raise ValueError(f"non-finite number {name} in JSON")

    return json.loads(text, parse_constant=refuse)


def _png(path):
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        return im.size


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    """Rounds 1-2 scored by the prior, round 3 by the surrogate v1 (trained on the 4 designs of rounds 1-2)."""
    folder = tmp_path_factory.mktemp("report3")
    cfg = load_config(write_campaign(folder, name="three", rounds=3))
    run_campaign(cfg, log=None)
    rounds = CampaignPaths(cfg.campaign_dir).read_rounds()
    assert [r["scorer"]["kind"] for r in rounds] == ["prior", "prior", "surrogate"]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cli, "COMMAND_MODULES", COMMANDS)
        assert cli.main(["campaign", "report", str(cfg.campaign_dir)]) == 0
    return cfg


@pytest.fixture(scope="module")
def multi(tmp_path_factory):
    """One round with two objectives (the sphere at the centre and over two poses)."""
    folder = tmp_path_factory.mktemp("report2")
    cfg = load_config(write_campaign(folder, name="multi", rounds=1, lab="poses = '0,5'\n[acquisition]\n"
                                     "objectives = ['sphere', 'sphere@robust']"))
    run_campaign(cfg, log=None)
    return cfg


def _asked(cfg, k):
    study = optuna.load_study(study_name=round_study_name(cfg.name, k), storage=open_storage(cfg.storage_spec()))
    return [t for t in study.get_trials() if t.user_attrs.get("origin") == "asked"
            and t.state == optuna.trial.TrialState.COMPLETE]


def test_the_report_draws_history_gallery_and_scorer_figures_and_lists_them(three):
    report = three.campaign_dir / "report"
    data = _strict_json((report / "report.json").read_text())
    assert set(data["figures"]) == {"history", "gallery", "scorer"}
    for key in ("history", "gallery", "scorer"):
        assert data["files"][key] == str(report / f"{key}.png")
        w, h = _png(report / f"{key}.png")
        assert w > 300 and h > 300
    assert not (report / "pareto.png").exists() and "pareto" not in data["files"]  # one objective
    md = (report / "report.md").read_text()
    for key in ("history", "gallery", "scorer"):
        assert f"![{key}]({key}.png)" in md
    assert "no Pareto front" in md and "pareto.png" not in md
    assert data["files"]["report_md"] == str(report / "report.md")


def test_history_shows_every_screening_trial_and_every_tested_design_per_round(three):
    status = campaign_status(CampaignPaths(three.campaign_dir), trials=True)
    series = figures.history_series(status)
    prior, surrogate, measured = series["panels"]
    assert [p["kind"] for p in series["panels"]] == ["prior", "surrogate", "measured"]
    assert prior["unit"] == "mm/mJ" and surrogate["unit"] == "N" and measured["unit"] == "N"
    for panel, rounds in ((prior, (1, 2)), (surrogate, (3,))):
        want = sorted((k, t.number, t.values[0]) for k in rounds for t in _asked(three, k))
        got = sorted((p["round"], p["trial"], p["value"]) for p in panel["series"][0]["points"])
        assert got == want and len(got) == 3 * len(rounds)
    recs = CampaignPaths(three.campaign_dir).read_rounds()
    want = sorted((r["round"], d, v["sphere"]) for r in recs for d, v in r["measured"].items())
    pts = measured["series"][0]["points"]
    assert sorted((p["round"], p["design_id"], p["value"]) for p in pts) == want and len(want) == 6
    best = [b["value"] for b in measured["series"][0]["best_so_far"]]
    assert best == list(np.maximum.accumulate([max(v for k, _, v in want if k == r) for r in (1, 2, 3)]))
    # the prior's best-so-far line runs over rounds 1-2; the surrogate's is its own
    assert [b["round"] for b in prior["series"][0]["best_so_far"]] == [1, 2]
    fig = figures.history_figure(status, series)
    axes = fig.axes
    assert len(axes) == 3
    for ax, panel in zip(axes, series["panels"], strict=True):
        offsets = ax.collections[0].get_offsets()
        assert sorted(offsets[:, 1].tolist()) == sorted(p["value"] for p in panel["series"][0]["points"])
    assert "mm/mJ" in axes[0].get_ylabel() and "(N)" in axes[1].get_ylabel() and "(N)" in axes[2].get_ylabel()


def test_the_gallery_shows_the_mid_slice_of_each_tested_design_with_its_force(three):
    status = campaign_status(CampaignPaths(three.campaign_dir), trials=True)
    series = figures.gallery_series(status, three.campaign_dir)
    recs = CampaignPaths(three.campaign_dir).read_rounds()
    assert [d["design_id"] for d in series["designs"]] == [d for r in recs for d in r["batch"]]
    for d in series["designs"]:
        with np.load(three.campaign_dir / "designs" / d["design_id"] / "design.npz") as z:
            mat = z["material_map"]
        assert d["slice_shape"] == [5, 10] and np.array_equal(d["_slice"], mat[:, mat.shape[1] // 2, :])
        assert d["element_mm"] == [10.0, 10.0]
        assert d["measured_N"] == recs[d["round"] - 1]["measured"][d["design_id"]]["sphere"]
    fig = figures.gallery_figure(status, three.campaign_dir, series)
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert len(titles) == 6
    for d, title in zip(series["designs"], titles, strict=True):
        assert d["design_id"] in title and f"round {d['round']}" in title and f"{d['measured_N']:.4g} N" in title
    stored = _strict_json((three.campaign_dir / "report" / "report.json").read_text())
    assert [d["design_id"] for d in stored["figures"]["gallery"]["data"]["designs"]] == \
        [d["design_id"] for d in series["designs"]]


def test_measured_force_against_the_score_that_chose_each_design_with_spearman(three):
    status = campaign_status(CampaignPaths(three.campaign_dir), trials=True)
    series = figures.scorer_series(status)
    recs = CampaignPaths(three.campaign_dir).read_rounds()
    chose = {e["design_id"]: e["values"][0] for r in recs for e in r["promoted"]}
    measured = {d: v["sphere"] for r in recs for d, v in r["measured"].items()}
    prior, surrogate = series["groups"]
    assert (prior["kind"], prior["n"], surrogate["kind"], surrogate["n"]) == ("prior", 4, "surrogate", 2)
    for g in (prior, surrogate):
        for p in g["points"]:
            assert p["score"] == chose[p["design_id"]] and p["measured_N"] == measured[p["design_id"]]
    x, y = [p["score"] for p in prior["points"]], [p["measured_N"] for p in prior["points"]]
    rho = spearmanr(x, y).statistic
    if np.isfinite(rho):
        assert prior["spearman"] == pytest.approx(rho)
    else:
        assert prior["spearman"] is None
    assert surrogate["spearman"] is None  # two designs rank nothing
    fig = figures.scorer_figure(status, series)
    assert len(fig.axes) == 2
    assert "Spearman" in fig.axes[0].get_title() and "(mm/mJ)" in fig.axes[0].get_xlabel()
    assert "(N)" in fig.axes[1].get_xlabel()
    stored = _strict_json((three.campaign_dir / "report" / "report.json").read_text())
    assert [g["kind"] for g in stored["scorer_ranking"]["groups"]] == ["prior", "surrogate"]


def test_designs_table_and_report_json_name_the_score_kind_and_unit(three):
    report = three.campaign_dir / "report"
    rows = list(csv.DictReader(io.StringIO((report / "designs.csv").read_text())))
    header = list(rows[0])
    assert "score_sphere" not in header and "scorer" not in header
    for col in ("score_kind", "prior_sphere_mm_per_mJ", "ucb_sphere_N", "predicted_sphere_N",
                "predicted_sphere_std_N", "measured_sphere_N"):
        assert col in header
    recs = CampaignPaths(three.campaign_dir).read_rounds()
    for row in rows:
        k = int(row["round"])
        entry = next(e for e in recs[k - 1]["promoted"] if e["design_id"] == row["design_id"])
        if k < 3:
            assert row["score_kind"] == "prior -cost (lin) [mm/mJ]"
            assert float(row["prior_sphere_mm_per_mJ"]) == pytest.approx(entry["values"][0])
            assert row["ucb_sphere_N"] == row["predicted_sphere_N"] == ""
        else:
            assert row["score_kind"] == "surrogate v1 ucb [N]" and row["prior_sphere_mm_per_mJ"] == ""
            mean, std = entry["scores"]["mean_N"]["sphere"], entry["scores"]["std_N"]["sphere"]
            assert float(row["ucb_sphere_N"]) == pytest.approx(mean + std)
            assert float(row["predicted_sphere_N"]) == pytest.approx(mean)
            assert float(row["predicted_sphere_std_N"]) == pytest.approx(std)
    md = (report / "designs.md").read_text()
    assert "prior: negative final TO cost (lin) [mm/mJ], a rank, not a force" in md
    assert "surrogate v1: UCB of the predicted retention force (mean + 1 std) [N]" in md
    data = _strict_json((report / "report.json").read_text())
    for t in data["tested"]:
        assert "predicted" not in t
        if t["round"] < 3:
            assert t["score"]["kind"] == "prior" and t["score"]["unit"] == "mm/mJ" and "predicted_N" not in t
            assert "not a force" in t["score"]["label"]
        else:
            assert t["score"]["kind"] == "surrogate" and t["score"]["unit"] == "N"
            entry = next(e for e in recs[2]["promoted"] if e["design_id"] == t["design_id"])
            assert t["predicted_N"] == entry["scores"]["mean_N"] and t["predicted_std_N"] == entry["scores"]["std_N"]
    assert [r["score_kind"]["kind"] for r in data["rounds"]] == ["prior", "prior", "surrogate"]


def test_a_pareto_front_only_with_two_or_more_objectives(multi, tmp_path):
    status = write_report(CampaignPaths(multi.campaign_dir), tmp_path / "rep")
    assert _png(tmp_path / "rep" / "pareto.png") and status["files"]["pareto"] == str(tmp_path / "rep" / "pareto.png")
    data = _strict_json((tmp_path / "rep" / "report.json").read_text())
    pairs = data["figures"]["pareto"]["data"]["pairs"]
    assert [(p["x"], p["y"]) for p in pairs] == [("sphere", "sphere@robust")]
    rec = CampaignPaths(multi.campaign_dir).read_rounds()[0]
    assert sorted(q["design_id"] for q in pairs[0]["points"]) == sorted(rec["measured"])
    v = {d: (m["sphere"], m["sphere@robust"]) for d, m in rec["measured"].items()}
    front = {d for d in v if not any(all(o >= s for o, s in zip(v[e], v[d], strict=True)) and v[e] != v[d]
                                     for e in v)}
    assert {q["design_id"] for q in pairs[0]["front"]} == front
    fig = figures.pareto_figure(data, figures.pareto_series(status))
    assert fig.axes[0].get_xlabel() == "measured sphere (N)"
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "![pareto](pareto.png)" in md and "no Pareto front" not in md
    header = (tmp_path / "rep" / "designs.csv").read_text().splitlines()[0].split(",")
    assert "prior_sphere@robust_mm_per_mJ" in header and "measured_sphere@robust_N" in header


def test_missing_or_corrupt_designs_are_drawn_as_a_note_not_a_traceback(three, tmp_path):
    copy = tmp_path / "three"
    shutil.copytree(three.campaign_dir, copy, ignore=shutil.ignore_patterns("report"))
    recs = CampaignPaths(copy).read_rounds()
    gone, broken = recs[0]["batch"]
    (copy / "designs" / gone / "design.npz").unlink()
    path = copy / "designs" / broken / "design.npz"
    path.write_bytes(path.read_bytes()[:100])
    status = write_report(CampaignPaths(copy))
    notes = {d["design_id"]: d["note"] for d in status["figures"]["gallery"]["data"]["designs"]}
    assert notes[gone] == "no design.npz" and notes[broken].startswith("unreadable design.npz")
    assert sum(n == "" for n in notes.values()) == 4
    _png(copy / "report" / "gallery.png")


def test_score_kind_names_each_prior_and_acquisition_with_its_unit():
    config = {"acquisition": {"kind": "ucb", "kappa": 2.0, "xi": 0.0, "prior": "cost"},
              "full": {"settings": {"cost": "lin", "n": 1.0}}, "space": {"cost_n": None}}
    assert score_kind({"kind": "prior", "prior": "cost"}, config)["unit"] == "mm/mJ"
    assert score_kind({"kind": "prior", "prior": "closing"}, config)["unit"] == "mm"
    drawn = {**config, "space": {"cost_n": [0.5, 2.0]}}
    assert score_kind({"kind": "prior", "prior": "cost"}, drawn)["unit"] == "mm/mJ^(1/n)"
    compliance = {**config, "full": {"settings": {"cost": "compliance", "n": 1.0}}}
    assert score_kind({"kind": "prior", "prior": "cost"}, compliance)["unit"] == "mJ"
    ucb = score_kind({"kind": "surrogate", "version": "v2"}, config)
    assert ucb["unit"] == "N" and "mean + 2 std" in ucb["label"] and ucb["column"].format("cube") == "ucb_cube_N"
    mean = score_kind({"kind": "surrogate", "version": "v2"}, {**config, "acquisition": {"kind": "mean"}})
    assert mean["column"].format("sphere") == "predicted_sphere_N" and "predicted retention force" in mean["label"]
    ei = score_kind({"kind": "surrogate", "version": "v2"}, {**config, "acquisition": {"kind": "ei", "xi": 0.1}})
    assert "expected improvement" in ei["label"] and ei["unit"] == "N"
    for sk in (score_kind({"kind": "prior", "prior": "cost"}, config),
               score_kind({"kind": "prior", "prior": "closing"}, config)):
        assert "not a force" in sk["label"] and "predicted" not in sk["label"]
