"""Campaigns end to end: two rounds with the virtual lab, status and report, resume after a crash or SIGKILL."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import optuna
import pytest

import fem.optim.optimize
from loop import cli
from loop.campaign.config import load_config
from loop.campaign.runner import run_campaign
from loop.campaign.space import genome_from_trial
from loop.campaign.state import CampaignPaths
from loop.campaign.storage import full_study_name, open_storage, round_study_name
from loop.design.cppn import Genome
from tests.loop.campaign_helpers import ROOT, counting_optimize, run_killed, write_campaign

PNG = b"\x89PNG\r\n\x1a\n"
TS = optuna.trial.TrialState
COMMANDS = ("loop.commands.campaign",)


_counting = counting_optimize


def _study(cfg, k=None):
    name = full_study_name(cfg.name) if k is None else round_study_name(cfg.name, k)
    return optuna.load_study(study_name=name, storage=open_storage(cfg.storage_spec()))


def _asked(study, state=TS.COMPLETE):
    return [t for t in study.get_trials() if t.user_attrs.get("origin") == "asked" and t.state == state]


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """A two-round campaign (3 screening trials, 2 promoted, 2 tested per round) run by `gripforge campaign run`."""
    folder = tmp_path_factory.mktemp("campaign")
    path = write_campaign(folder)
    calls: list[str] = []
    with pytest.MonkeyPatch.context() as mp:
        _counting(mp, calls)
        mp.setattr(cli, "COMMAND_MODULES", COMMANDS)
        rc = cli.main(["campaign", "run", str(path), "--quiet"])
    return load_config(path), rc, calls


def test_a_two_round_campaign_finishes_with_its_designs_tested(campaign):
    cfg, rc, calls = campaign
    assert rc == 0
    rounds = CampaignPaths(cfg.campaign_dir).read_rounds()
    assert [r["status"] for r in rounds] == ["done", "done"]
    batches = [r["batch"] for r in rounds]
    assert [len(b) for b in batches] == [2, 2] and len(set(batches[0] + batches[1])) == 4
    assert all(d.startswith("full-") for b in batches for d in b)
    assert rounds[0]["scorer"] == {"kind": "prior", "prior": "cost", "reason": "no surrogate yet"}
    assert all(set(r["measured"]) == set(r["batch"]) for r in rounds)
    # 3 screening trials and 2 promotions per round, each optimised once, each its own folder
    assert len(calls) == 10 and len(set(calls)) == 10
    assert sum(c.startswith("scr-") for c in calls) == 6
    designs = sorted(p.name for p in (cfg.campaign_dir / "designs").iterdir() if (p / "result.json").is_file())
    assert designs == sorted(calls)
    # round 2's study: its own 3 trials plus the 3 of round 1, re-scored
    r2 = _study(cfg, 2).get_trials()
    assert sum(t.user_attrs.get("origin") == "seeded" for t in r2) == 3
    assert len(_study(cfg).get_trials(states=(TS.COMPLETE,))) == 4  # the promoted runs
    # the surrogate trained on round 1 + 2 logs (4 designs); round 1's 2 designs were too few
    assert "skipped" in rounds[0]["surrogate"] and rounds[1]["surrogate"]["version"] == "v1"


def test_the_round_records_name_files_relative_to_the_campaign_folder(campaign):
    """``rounds.json`` names no folder of the machine: a campaign folder can be moved or committed as it is."""
    cfg, _, _ = campaign
    paths = CampaignPaths(cfg.campaign_dir)
    rounds = paths.read_rounds()
    for r in rounds:
        assert r["import"]["files"] == r["logs"] and len(r["logs"]) == 1
        assert all(not Path(p).is_absolute() and (paths.root / p).is_file() for p in r["import"]["files"])
    text = (cfg.campaign_dir / "rounds.json").read_text()
    assert str(cfg.campaign_dir.resolve()) not in text and str(cfg.campaign_dir) not in text


def test_every_trial_keeps_its_genome_fidelity_run_folder_and_scores(campaign):
    cfg, _, _ = campaign
    trials = _asked(_study(cfg, 1)) + _asked(_study(cfg, 2))
    assert len(trials) == 6
    for t in trials:
        a = t.user_attrs
        assert a["fidelity"] == "screening" and a["run_dir"] == f"designs/{a['design_id']}"
        run_dir = cfg.campaign_dir / a["run_dir"]
        assert (run_dir / "result.json").is_file()
        genome = genome_from_trial(t)
        assert genome == Genome.from_json(a["genome"]) == Genome.from_json((run_dir / "genome.json").read_text())
        assert a["scores"]["scorer"] == "prior:cost" and a["scores"]["values"]["sphere"] == t.values[0]
        assert a["to"]["status"] in ("converged", "max_iter", "stalled")
        assert t.values[0] == pytest.approx(-json.loads((run_dir / "result.json").read_text())["cost"])
    for t in _study(cfg).get_trials():
        assert t.user_attrs["fidelity"] == "full" and t.user_attrs["origin"] == "promoted"


def test_status_and_report(campaign, monkeypatch, capsys):
    cfg, _, _ = campaign
    monkeypatch.setattr(cli, "COMMAND_MODULES", COMMANDS)
    assert cli.main(["campaign", "status", cfg.name, "--root", str(cfg.out_root)]) == 0
    out = capsys.readouterr().out
    assert "2/2 round(s) done; surrogate v1" in out
    assert "round 1: done; trials 3 complete, 0 failed" in out and "3 seeded" in out
    assert "best measured designs (sphere):" in out
    assert cli.main(["campaign", "status", str(cfg.campaign_dir), "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert len(status["tested"]) == 4 and status["surrogate_current"] == "v1"
    assert cli.main(["campaign", "report", str(cfg.source)]) == 0
    out = capsys.readouterr().out
    report = cfg.campaign_dir / "report"
    assert str(report) in out
    assert (report / "history.png").read_bytes()[:8] == PNG
    lines = (report / "designs.md").read_text().splitlines()
    assert sum(line.startswith("| 1 | full-") or line.startswith("| 2 | full-") for line in lines) == 4
    assert json.loads((report / "report.json").read_text())["rounds_done"] == 2


def test_a_finished_campaign_reruns_nothing_and_more_rounds_use_the_surrogate(campaign, tmp_path, monkeypatch):
    cfg, _, _ = campaign
    calls: list[str] = []
    _counting(monkeypatch, calls)
    parts = sorted((cfg.campaign_dir / "store" / "parts").iterdir())
    run_campaign(cfg, log=None)
    assert calls == [] and sorted((cfg.campaign_dir / "store" / "parts").iterdir()) == parts
    # a copy of the campaign folder, extended to a third round: scored by the surrogate trained after round 2
    shutil.copytree(cfg.campaign_dir, tmp_path / "out" / cfg.name)
    text = cfg.source.read_text().replace("rounds = 2", "rounds = 3")
    for name in ("screen.toml", "full.toml"):
        shutil.copy(cfg.source.parent / name, tmp_path / name)
    (tmp_path / "tiny.toml").write_text(text)
    more = load_config(tmp_path / "tiny.toml")
    run_campaign(more, log=None)
    rounds = CampaignPaths(more.campaign_dir).read_rounds()
    assert rounds[2]["status"] == "done"
    assert rounds[2]["scorer"] == {"kind": "surrogate", "version": "v1", "correction": None}
    r3 = _study(more, 3)
    assert sum(t.user_attrs.get("origin") == "seeded" for t in r3.get_trials()) == 6
    for t in _asked(r3):
        s = t.user_attrs["scores"]
        assert s["scorer"] == "surrogate:v1:ucb"
        assert t.values[0] == pytest.approx(s["mean_N"]["sphere"] + 1.0 * s["std_N"]["sphere"])
    assert len(calls) == 5  # round 3 only: 3 trials + 2 promotions


def test_a_campaign_that_asks_for_response_features_writes_them_and_trains_on_them(campaign, tmp_path):
    from surrogate.registry import Registry
    from surrogate.response import RESPONSE_FILE, SURFACE_FILE

    cfg, _, _ = campaign
    assert "response" not in cfg.as_dict()["surrogate"]  # configs without it read (and record) as before
    path = write_campaign(tmp_path, name="responsive")
    path.write_text(path.read_text().replace('kind = "paper_linear"', 'kind = "gradient_boosting"\nresponse = true\n'
                                                                      'params = {n_estimators = 10}'))
    more = load_config(path)
    assert more.surrogate.response and more.as_dict()["surrogate"]["response"] is True
    run_campaign(more, log=None)
    paths = CampaignPaths(more.campaign_dir)
    info = paths.read_rounds()[1]["surrogate"]  # round 1 tested two designs: too few; round 2 retrained on four
    card = Registry(paths.registry).card(info["version"])
    assert card["kind"] == "gradient_boosting" and card["feature_spec"]["response"] is True
    with_files = {d.name for d in Path(paths.designs).iterdir()
                  if (d / RESPONSE_FILE).is_file() and (d / SURFACE_FILE).is_file()}
    assert len(with_files) >= 4


class _Killed(BaseException):
    """Stands for the process dying: not an Exception, so nothing on the way catches it."""


def test_a_campaign_killed_during_a_trial_resumes_without_repeating_finished_work(tmp_path, monkeypatch):
    cfg = load_config(write_campaign(tmp_path, name="crash", rounds=1))
    calls: list[str] = []
    real = fem.optim.optimize.optimize

    def dies_on_the_second_run(scene, x0, settings=None, out_dir=None, **kwargs):
        calls.append(Path(out_dir).name)
        design = real(scene, x0, settings, out_dir=out_dir, **kwargs)
        if len(calls) == 2:
            raise _Killed  # after the TO, before its run folder is written: the checkpoint is there
        return design

    monkeypatch.setattr(fem.optim.optimize, "optimize", dies_on_the_second_run)
    with pytest.raises(_Killed):
        run_campaign(cfg, log=None)
    killed = calls[1]
    assert not (cfg.campaign_dir / "designs" / killed / "result.json").is_file()
    assert (cfg.campaign_dir / "designs" / killed / "checkpoint.npz").is_file()
    calls.clear()
    monkeypatch.setattr(fem.optim.optimize, "optimize", real)
    _counting(monkeypatch, calls)
    run_campaign(cfg, log=None)
    study = _study(cfg, 1)
    failed = study.get_trials(states=(TS.FAIL,))
    assert len(failed) == 1 and failed[0].number == 1
    assert "interrupted" in failed[0].user_attrs["fail_reason"] and failed[0].user_attrs["final"] is False
    retry = [t for t in study.get_trials() if t.user_attrs.get("retry_of") == 1]
    assert len(retry) == 1 and retry[0].state == TS.COMPLETE and retry[0].params == failed[0].params
    assert retry[0].user_attrs["design_id"] == killed
    assert len(_asked(study)) == 3
    # the finished first run is reused; the killed one resumes in its folder; then 1 new trial, 2 promotions
    assert calls[0] == killed and len(calls) == 4 and sum(c.startswith("scr-") for c in calls) == 2
    assert len(CampaignPaths(cfg.campaign_dir).read_rounds()[0]["batch"]) == 2


def test_a_campaign_killed_by_sigkill_mid_round_resumes_and_tests_as_many_designs(tmp_path, monkeypatch, campaign):
    path = write_campaign(tmp_path, name="sigkill", rounds=1)
    proc = run_killed(path, tmp_path, timeout=120)
    assert proc.returncode == -9, proc.stderr[-2000:]
    cfg = load_config(path)
    running = _study(cfg, 1).get_trials(states=(TS.RUNNING,))
    assert len(running) == 1 and running[0].number == 1
    calls: list[str] = []
    _counting(monkeypatch, calls)
    run_campaign(cfg, log=None)
    study = _study(cfg, 1)
    failed = study.get_trials(states=(TS.FAIL,))
    assert len(failed) == 1 and f"pid {failed[0].user_attrs['worker']['pid']}" in failed[0].user_attrs["fail_reason"]
    done = _asked(study)
    assert len(done) == 3 and len({json.dumps(t.params, sort_keys=True) for t in done}) == 3  # no duplicated trial
    assert calls[0] == failed[0].user_attrs["design_id"]  # resumed from its checkpoint
    assert len(calls) == 4  # trial 0 is not run again
    # as many tested designs as the uninterrupted campaign's first round
    uninterrupted = CampaignPaths(campaign[0].campaign_dir).read_rounds()[0]
    assert len(CampaignPaths(cfg.campaign_dir).read_rounds()[0]["batch"]) == len(uninterrupted["batch"]) == 2


def test_the_open_loop_with_a_rig_writes_the_plan_waits_and_imports_the_logs(tmp_path, monkeypatch, capsys):
    from loop.lab.archive import DesignArchive
    from loop.lab.plan import read_plan
    from loop.lab.schema import write_log
    from loop.lab.virtual import emulate

    path = write_campaign(tmp_path, name="open", rounds=1, top="mode = 'open_loop'",
                          lab="backend = 'rig'\nposes = '0,5'\n[acquisition]\nobjectives = ['sphere', 'sphere@robust']")
    path.write_text(path.read_text().replace("trials_per_round = 3\npromote = 2\n", "")
                    .replace("[sampler]\nn_startup_trials = 2\n", ""))
    cfg = load_config(path)
    assert cfg.sampler.kind == "random" and not cfg.surrogate.enabled and cfg.trials_per_round == 2
    assert cfg.acquisition.multi_objective
    calls: list[str] = []
    _counting(monkeypatch, calls)
    monkeypatch.setattr(cli, "COMMAND_MODULES", COMMANDS)
    assert cli.main(["campaign", "run", str(path)]) == 3  # waits for the rig's logs
    assert "waits for its lab logs" in capsys.readouterr().out
    plan = cfg.campaign_dir / "rig" / "outbox" / "r01-open.csv"
    rows = read_plan(plan)
    assert sorted({r["design_id"] for r in rows}) == sorted(calls) and all(c.startswith("full-") for c in calls)
    assert cli.main(["campaign", "run", str(path)]) == 3 and len(calls) == 2  # still waiting; nothing rerun
    table, _ = emulate(rows, DesignArchive(cfg.campaign_dir / "designs"), seed=1)
    write_log(cfg.campaign_dir / "rig" / "inbox" / "r01-open.log.csv", table)
    assert cli.main(["campaign", "run", str(path), "--quiet"]) == 0 and len(calls) == 2
    rec = CampaignPaths(cfg.campaign_dir).read_rounds()[0]
    assert rec["status"] == "done" and rec["import"]["added"] == len(rows) and set(rec["measured"]) == set(calls)
    assert rec["surrogate"] == {"skipped": "open loop: no surrogate"}
    assert all(set(v) == {"sphere", "sphere@robust"} for v in rec["measured"].values())
    trials = _asked(_study(cfg, 1))
    assert len(trials) == 2 and all(t.user_attrs["fidelity"] == "full" and len(t.values) == 2 for t in trials)
    assert cli.main(["campaign", "report", str(cfg.campaign_dir)]) == 0
    assert (cfg.campaign_dir / "report" / "pareto.png").read_bytes()[:8] == PNG


WORKER = """
import os, sys
from pathlib import Path
import fem.optim.optimize
from loop import cli

real = fem.optim.optimize.optimize

def logged(scene, x0, settings=None, out_dir=None, **kwargs):
    with open(sys.argv[2], "a") as fh:
        fh.write(f"{os.getpid()} {Path(out_dir).name}\\n")
    return real(scene, x0, settings, out_dir=out_dir, **kwargs)

fem.optim.optimize.optimize = logged
cli.COMMAND_MODULES = ("loop.commands.campaign",)
sys.exit(cli.main(["campaign", "run", sys.argv[1], "--quiet"]))
"""


def test_two_workers_on_the_journal_storage_never_evaluate_a_trial_twice(tmp_path):
    path = write_campaign(tmp_path, name="pair", rounds=1)
    path.write_text(path.read_text().replace("trials_per_round = 3", "trials_per_round = 4"))
    script = tmp_path / "worker.py"
    script.write_text(textwrap.dedent(WORKER))
    runs = tmp_path / "runs.log"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    procs = [subprocess.Popen([sys.executable, str(script), str(path), str(runs)], env=env, cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=180) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    folders = [line.split()[1] for line in runs.read_text().splitlines()]
    assert len(folders) == len(set(folders)) == 4 + 2  # every run folder optimised once, by one worker
    cfg = load_config(path)
    study = _study(cfg, 1)
    done = _asked(study)
    assert len(done) == 4 and len({t.user_attrs["design_id"] for t in done}) == 4
    assert not study.get_trials(states=(TS.RUNNING, TS.WAITING))
    assert CampaignPaths(cfg.campaign_dir).read_rounds()[0]["status"] == "done"


def test_a_trial_that_draws_the_genome_another_process_is_running_is_dropped_and_drawn_again(tmp_path, monkeypatch):
    from loop.campaign.acquisition import PriorScorer
    from loop.campaign.runner import Campaign
    from loop.campaign.space import suggest_design

    cfg = load_config(write_campaign(tmp_path, name="twin", rounds=1))
    lines: list[str] = []
    campaign = Campaign(cfg, log=lines.append)
    campaign.start()
    study = campaign.trials.round_study(1)
    other = study.ask()  # a second coordinator, seeded alike, is optimising this genome right now
    suggest_design(other, cfg.space)
    for key, value in {"origin": "asked", "round": 1, "worker": {"host": "h", "pid": 1, "started": 0.0}}.items():
        other.set_user_attr(key, value)
    study.enqueue_trial(dict(other.params))  # this process draws the same genome
    calls: list[str] = []
    _counting(monkeypatch, calls)
    scorer = PriorScorer(cfg.acquisition)
    campaign.trials.evaluate_trial(1, study, scorer, cfg.trials_per_round)
    (dropped,) = study.get_trials(states=(TS.FAIL,))
    assert dropped.params == other.params and dropped.user_attrs["surplus"] is True and calls == []
    assert f"same genome as trial {other.number}" in dropped.user_attrs["fail_reason"]
    assert campaign.trials.next_step(study, cfg.trials_per_round) == "ask"  # the dropped trial does not count
    campaign.trials.evaluate_trial(1, study, scorer, cfg.trials_per_round)
    (done,) = study.get_trials(states=(TS.COMPLETE,))
    assert done.params != other.params and len(calls) == 1 and calls[0] == done.user_attrs["design_id"]
    assert any("drawing again" in line for line in lines)


