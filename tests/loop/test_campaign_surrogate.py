"""A campaign's surrogate: started from a given model, corrected after each lab round, gated by rank correlation."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import optuna
import pytest

from loop.campaign.config import load_config
from loop.campaign.pretrained import fidelity_key
from loop.campaign.runner import run_campaign
from loop.campaign.state import CampaignPaths
from loop.campaign.storage import open_storage, round_study_name
from loop.errors import LoopError
from surrogate.registry import CARD, Registry
from tests.loop.campaign_helpers import counting_optimize, run_killed, write_campaign

TS = optuna.trial.TrialState


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A cold-start campaign of two rounds (its refit after round 2 trains v1 on four tested designs)."""
    folder = tmp_path_factory.mktemp("cold")
    cfg = load_config(write_campaign(folder, name="cold"))
    run_campaign(cfg, log=None)
    return cfg


def _pair_registry(trained, folder: Path, surrogate_rho: float = 0.6, prior_rho: float = 0.2) -> Path:
    """The cold campaign's v1 as a model trained for the tiny levels, with a belief (what pretrain.py writes)."""
    root = folder / "given"
    shutil.copytree(trained.campaign_dir / "registry", root)
    card = json.loads((root / "v1" / CARD).read_text())
    card["fidelity_pair"] = {"screening": fidelity_key(trained.screening), "full": fidelity_key(trained.full)}
    card["metrics"]["rank"] = {"surrogate_spearman": surrogate_rho, "prior_spearman": {"cost": prior_rho}}
    (root / "v1" / CARD).write_text(json.dumps(card))
    return root


def _warm(folder: Path, init: str, name: str = "warm", rounds: int = 1, update: str = "correct") -> Path:
    path = write_campaign(folder, name=name, rounds=rounds)
    text = path.read_text().replace('init = "none"', f'init = "{init}"').replace(
        'update = "refit"', f'update = "{update}"').replace('gate = "off"', 'gate = "rank"')
    path.write_text(text)
    return path


def test_a_campaign_started_from_a_given_model_scores_round_one_with_it(trained, tmp_path):
    given = _pair_registry(trained, tmp_path)
    cfg = load_config(_warm(tmp_path, str(given), rounds=2))
    assert cfg.as_dict()["surrogate"]["init"]["version"] == "v1"
    lines: list[str] = []
    run_campaign(cfg, log=lines.append)
    paths = CampaignPaths(cfg.campaign_dir)
    rounds = paths.read_rounds()
    first = rounds[0]["scorer"]
    assert first["kind"] == "surrogate" and first["version"] == "v1" and first["correction"] is None
    assert first["gate"]["use_surrogate"] and first["gate"]["designs"] == 0  # the card's belief alone
    card = Registry(paths.registry).card("v1")
    assert card["imported_from"] == {"origin": f"init = {str(given)!r}", "version": "v1"}
    study = optuna.load_study(study_name=round_study_name(cfg.name, 1), storage=open_storage(cfg.storage_spec()))
    asked = [t for t in study.get_trials(states=(TS.COMPLETE,)) if t.user_attrs.get("origin") == "asked"]
    assert len(asked) == 3 and {t.user_attrs["scores"]["scorer"] for t in asked} == {"surrogate:v1:ucb"}
    # round 1's update: the correction on its two tested designs, the seconds, both rank correlations (undefined
    # on two designs), the evidence the gate of round 2 read
    update = rounds[0]["surrogate"]
    assert update["update"] == "correct" and update["designs"] == 2 and update["correction"]["sphere"]["n"] == 2
    assert update["seconds"] < 30 and update["surrogate_spearman"] is None
    assert len(update["evidence"]["measured_N"]) == 2
    assert rounds[1]["scorer"].get("correction") == update["correction"] or rounds[1]["scorer"]["kind"] == "prior"
    assert any("surrogate v1 (corrected" in line for line in lines)
    assert len(Registry(paths.registry).versions()) == 1  # corrected, never refit


def test_a_belief_that_favours_the_prior_leaves_round_one_to_the_prior(trained, tmp_path):
    given = _pair_registry(trained, tmp_path, surrogate_rho=0.1, prior_rho=0.5)
    cfg = load_config(_warm(tmp_path, str(given)))
    lines: list[str] = []
    run_campaign(cfg, log=lines.append)
    scorer = CampaignPaths(cfg.campaign_dir).read_rounds()[0]["scorer"]
    assert scorer["kind"] == "prior" and scorer["withheld"]["version"] == "v1"
    assert scorer["withheld"]["surrogate_belief"] == pytest.approx(0.1)
    assert any("scored by the prior" in line and "worse than the prior" in line for line in lines)


def test_a_model_trained_for_other_levels_is_refused_naming_the_setting(trained, tmp_path):
    given = _pair_registry(trained, tmp_path)
    path = _warm(tmp_path, str(given))
    reseeded = path.read_text().replace("seed = 3", "seed = 9")  # the seed is recorded, it changes no design
    assert reseeded != path.read_text()
    path.write_text(reseeded)
    assert load_config(path).screening.settings.seed == 9
    path.write_text(path.read_text().replace("[fidelity.full]\nscene = \"full.toml\"\nmax_iter = 3",
                                             "[fidelity.full]\nscene = \"full.toml\"\nmax_iter = 4"))
    with pytest.raises(LoopError, match=r"surrogate\.init = .*full\.settings\.max_iter \(3 in the model's card, 4"):
        load_config(path)
    card = json.loads((given / "v1" / CARD).read_text())
    del card["fidelity_pair"]
    (given / "v1" / CARD).write_text(json.dumps(card))
    with pytest.raises(LoopError, match="was not trained on screening/full pairs"):
        load_config(_warm(tmp_path / "b", str(given)))


def test_a_failed_retrain_is_recorded_printed_and_the_campaign_goes_on(tmp_path, monkeypatch):
    import surrogate.workflow
    from surrogate.errors import SurrogateError

    def fails(*args, **kwargs):
        raise SurrogateError("the disk ate the logs")

    monkeypatch.setattr(surrogate.workflow, "retrain", fails)
    cfg = load_config(write_campaign(tmp_path, name="broken", rounds=3))
    lines: list[str] = []
    run_campaign(cfg, log=lines.append)
    rounds = CampaignPaths(cfg.campaign_dir).read_rounds()
    assert [r["status"] for r in rounds] == ["done"] * 3
    assert "skipped" in rounds[0]["surrogate"]  # two tested designs: too few to retrain
    for r in rounds[1:]:
        assert r["surrogate"]["error"] == "the disk ate the logs"
        assert r["scorer"]["kind"] == "prior" or r is rounds[1]
    assert rounds[2]["scorer"]["kind"] == "prior" and rounds[2]["scorer"]["reason"] == "no surrogate yet"
    assert sum("surrogate not retrained: the disk ate the logs" in line for line in lines) == 2


def test_a_campaign_with_init_killed_by_sigkill_resumes_repeating_nothing(trained, tmp_path, monkeypatch):
    given = _pair_registry(trained, tmp_path)
    path = _warm(tmp_path, str(given), name="killed")
    proc = run_killed(path, tmp_path)
    assert proc.returncode == -9, proc.stderr[-2000:]
    cfg = load_config(path)
    paths = CampaignPaths(cfg.campaign_dir)
    before = paths.read_rounds()[0]["scorer"]
    assert before["kind"] == "surrogate" and Registry(paths.registry).versions() == ["v1"]
    calls: list[str] = []
    counting_optimize(monkeypatch, calls)
    run_campaign(cfg, log=None)
    rounds = paths.read_rounds()
    assert rounds[0]["scorer"] == before and rounds[0]["status"] == "done"
    assert Registry(paths.registry).versions() == ["v1"]  # the init model is not imported twice
    assert len(calls) == 4  # the killed trial resumes, one more trial, two promotions; trial 0 is not run again
    # a changed model behind the same init path is refused on resume: the weights' digest is in the identity
    card = json.loads((given / "v1" / CARD).read_text())
    card["files"] = {k: "0" * 64 for k in card["files"]}
    (given / "v1" / CARD).write_text(json.dumps(card))
    with pytest.raises(LoopError):
        run_campaign(load_config(path), log=None)


def test_offline_pairs_join_the_campaigns_own_in_a_refit(tmp_path):
    from experiments.surrogate.make_pairs import main as make_pairs

    offline = write_campaign(tmp_path / "offline", name="offline", rounds=1)
    assert make_pairs(["--config", str(offline), "--out", str(tmp_path / "pairs"), "--genomes", "3", "--chunk", "3",
                       "--no-response"]) == 0
    path = write_campaign(tmp_path, name="joined", rounds=2)
    path.write_text(path.read_text().replace('update = "refit"', 'update = "refit"\ndata = ["pairs"]'))
    cfg = load_config(path)
    assert cfg.surrogate.data == ((tmp_path / "pairs").resolve(),)
    run_campaign(cfg, log=None)
    paths = CampaignPaths(cfg.campaign_dir)
    refit = paths.read_rounds()[1]["surrogate"]
    card = Registry(paths.registry).card(refit["trained"])
    offline_ids = {e["screening"]["design_id"] for e in json.loads((tmp_path / "pairs" / "pairs.json").read_text())
                   ["pairs"]}
    assert card["data"]["designs"] == 4 + 3 and offline_ids <= set(card["data"]["design_ids"])
    assert refit["designs"] == 4  # the gate's evidence is the campaign's own tested designs only
    bad = path.read_text().replace('data = ["pairs"]', 'data = ["nowhere"]')
    path.write_text(bad)
    with pytest.raises(LoopError, match=r"surrogate\.data \[0\] = 'nowhere'"):
        load_config(path)
    path.write_text(bad.replace('data = ["nowhere"]', 'data = ["pairs"]').replace('update = "refit"',
                                                                                   'update = "none"'))
    with pytest.raises(LoopError, match=r'surrogate\.data joins .* set update = "refit"'):
        load_config(path)
