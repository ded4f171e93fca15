"""Campaigns over many processes on a PostgreSQL storage: workers, heartbeats, retries, artifacts, credentials.

The tests marked by the ``postgres`` fixture need a server: ``.ci/run`` starts one (``.ci/postgres.sh up``) and
exports ``GRIPFORGE_TEST_POSTGRES_URL`` (and its password apart); without it they skip, except under CI, where they
fail. The others run everywhere (in-memory or journal storages, injected errors).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tarfile
import textwrap
import threading
import time
import uuid
from pathlib import Path

import optuna
import pytest
from sqlalchemy.exc import OperationalError

from loop.campaign.artifacts import fetch_folder, open_artifact_store, upload_folder
from loop.campaign.config import load_config
from loop.campaign.evaluate import design_id
from loop.campaign.heartbeat import Heartbeat, StaleWatch
from loop.campaign.record import ClusterOptions, publish_campaign, read_record, worker_config
from loop.campaign.retry import RetryingStorage, RetryPolicy, is_transient
from loop.campaign.runner import Campaign, run_campaign
from loop.campaign.secrets import ENV_PASSWORD, ENV_PASSWORD_FILE, redact, resolve_credentials
from loop.campaign.space import suggest_design
from loop.campaign.state import CampaignPaths
from loop.campaign.storage import open_storage, round_study_name, trial_id
from loop.errors import LoopError
from tests.loop.campaign_helpers import ROOT, write_campaign

TS = optuna.trial.TrialState
FAST = RetryPolicy(first_s=0.001, factor=2.0, max_s=0.01, give_up_s=5.0)


@pytest.fixture(scope="module")
def postgres() -> tuple[str, str | None]:
    """The test server's URL (no password in it) and its password."""
    url = os.environ.get("GRIPFORGE_TEST_POSTGRES_URL")
    if not url:
        if os.environ.get("CI"):
            pytest.fail("CI must run the PostgreSQL tests: .ci/run starts the server and exports "
                        "GRIPFORGE_TEST_POSTGRES_URL, which is missing")
        pytest.skip("needs a PostgreSQL server: eval \"$(.ci/postgres.sh up)\" exports GRIPFORGE_TEST_POSTGRES_URL")
    return url, os.environ.get("GRIPFORGE_TEST_POSTGRES_PASSWORD")


# --- credentials --------------------------------------------------------------------------------------------
def test_passwords_are_redacted_from_urls_and_messages():
    text = "cannot reach postgresql://lab:s3cr%40t@db.lab:5432/gf; s3cr@t was refused"
    out = redact(text, "s3cr@t")
    assert "s3cr" not in out and "postgresql://lab:***@db.lab:5432/gf" in out
    assert redact("postgresql://lab@db.lab/gf") == "postgresql://lab@db.lab/gf"


def test_the_password_comes_from_a_secret_file_then_the_environment_never_the_url(tmp_path, monkeypatch):
    monkeypatch.delenv(ENV_PASSWORD_FILE, raising=False)
    monkeypatch.setenv(ENV_PASSWORD, "from-env")
    secret = tmp_path / "db.secret"
    secret.write_text("from-file\n")
    secret.chmod(0o600)
    with pytest.raises(LoopError, match="holds a password") as err:  # issue 17: refused, not used
        resolve_credentials("postgresql://lab:in%2Furl@db/gf", secret)
    assert "in%2Furl" not in str(err.value) and "--storage-secret" in str(err.value)
    c = resolve_credentials("postgresql://lab@db/gf", secret)
    assert (c.password, c.source) == ("from-file", "file")
    assert c.engine_kwargs()["connect_args"] == {"password": "from-file"} and "from-file" not in repr(c)
    assert resolve_credentials("postgresql://lab@db/gf").password == "from-env"
    assert resolve_credentials("sqlite:///campaign.db").password is None  # no password to pass
    monkeypatch.setenv(ENV_PASSWORD_FILE, str(secret))
    assert resolve_credentials("postgresql://lab@db/gf").source == "file"
    monkeypatch.delenv(ENV_PASSWORD_FILE)
    monkeypatch.delenv(ENV_PASSWORD)
    c = resolve_credentials("postgresql://lab@db/gf")
    assert (c.password, c.source) == (None, "driver")  # libpq: PGPASSWORD, ~/.pgpass
    assert "connect_args" not in c.engine_kwargs()


def test_a_secret_file_others_can_read_is_refused(tmp_path):
    secret = tmp_path / "db.secret"
    secret.write_text("pw\n")
    secret.chmod(0o644)
    with pytest.raises(LoopError, match="chmod 600"):
        resolve_credentials("postgresql://lab@db/gf", secret)


def test_a_config_with_a_password_in_its_storage_url_is_refused(tmp_path):
    path = write_campaign(tmp_path, name="leaky", top='storage = "postgresql://lab:hunter2@db.lab/gf"')
    with pytest.raises(LoopError, match="holds a password") as err:
        load_config(path)
    assert "hunter2" not in str(err.value) and "storage" in str(err.value)


# --- retries ----------------------------------------------------------------------------------------------------
def _dropped() -> OperationalError:
    return OperationalError("SELECT 1", {}, Exception("server closed the connection unexpectedly"))


class _Flaky:
    """An in-memory storage whose calls fail with a dropped connection as told (before, or after committing)."""

    def __init__(self) -> None:
        self.inner = optuna.storages.InMemoryStorage()
        self.fail: dict[str, int] = {}
        self.lose_reply: set[str] = set()

    def __getattr__(self, name: str):
        fn = getattr(self.inner, name)

        def call(*args, **kwargs):
            if self.fail.get(name, 0) > 0:
                self.fail[name] -= 1
                raise _dropped()
            out = fn(*args, **kwargs)
            if name in self.lose_reply:  # committed, but the reply was lost
                self.lose_reply.discard(name)
                raise _dropped()
            return out

        return call


def test_storage_calls_are_retried_through_dropped_connections():
    flaky = _Flaky()
    lines: list[str] = []
    storage = RetryingStorage(flaky, FAST, lines.append)
    study = optuna.create_study(storage=storage, study_name="s", direction="maximize")
    flaky.fail.update(create_new_trial=2, set_trial_user_attr=1, get_all_trials=3)
    flaky.lose_reply.add("set_trial_state_values")
    trial = study.ask()
    trial.set_user_attr("genome", "{}")
    study.tell(trial, 1.5)
    (t,) = study.get_trials()
    assert t.state == TS.COMPLETE and t.values == [1.5] and t.user_attrs == {"genome": "{}"}
    assert sum("failed (OperationalError" in line for line in lines) == 7
    assert any("set_trial_state_values had gone through" in line for line in lines)
    assert storage.stats["create_new_trial"][0] == 1  # one call of the interface, retried inside


def test_retries_stop_at_their_deadline_and_never_for_a_wrong_password():
    flaky = _Flaky()
    storage = RetryingStorage(flaky, RetryPolicy(first_s=0.001, max_s=0.002, give_up_s=0.05))
    study = optuna.create_study(storage=storage, study_name="s")
    flaky.fail["create_new_trial"] = 10**6
    with pytest.raises(OperationalError):
        study.ask()
    wrong = OperationalError("connect", {}, Exception('FATAL:  password authentication failed for user "lab"'))
    wrapped = optuna.exceptions.StorageInternalError("commit failed")
    wrapped.__cause__ = _dropped()
    assert not is_transient(wrong) and is_transient(wrapped) and not is_transient(ValueError("bad value"))


# --- heartbeats and staleness ------------------------------------------------------------------------------------
def test_a_heartbeat_beats_while_the_block_runs_and_notices_a_trial_finished_elsewhere():
    storage = optuna.storages.InMemoryStorage()
    study = optuna.create_study(storage=storage)
    study.ask()  # another trial first, so that the id of the one beaten is not the first id by chance
    trial = study.ask()
    with Heartbeat(storage, trial_id(storage, study, trial.number), 0.01) as beat:
        first = study.get_trials()[1].user_attrs["heartbeat"]["n"]
        _until(lambda: study.get_trials()[1].user_attrs["heartbeat"]["n"] >= first + 3, 30, "three more beats")
        study.tell(trial, state=TS.FAIL)
        _until(lambda: beat.finished_elsewhere, 30, "the heartbeat to notice the trial finished elsewhere")
    assert first == 1 and beat.count >= 4
    assert "heartbeat" not in study.get_trials()[0].user_attrs


def test_trial_id_names_the_trial_of_its_own_study_and_asks_the_storage_once_per_study_and_trial():
    storage = RetryingStorage(optuna.storages.InMemoryStorage(), FAST)
    first, second = (optuna.create_study(storage=storage, study_name=name) for name in ("a", "b"))
    for _ in range(2):  # interleaved: trial n of one study is not trial n of the other
        first.ask()
        second.ask()
    before = {name: storage.stats.get(name, [0])[0]
              for name in ("get_study_id_from_name", "get_trial_id_from_study_id_trial_number")}
    ids = {(study.study_name, n): trial_id(storage, study, n) for study in (second, first) for n in (1, 0)}
    assert len(set(ids.values())) == 4
    storage.set_trial_user_attr(ids[("b", 1)], "mark", "here")
    assert [t.user_attrs.get("mark") for t in second.get_trials()] == [None, "here"]
    assert all("mark" not in t.user_attrs for t in first.get_trials())
    calls = storage.storage_calls()
    assert trial_id(storage, second, 1) == ids[("b", 1)] and storage.storage_calls() == calls  # cached
    assert storage.stats["get_study_id_from_name"][0] - before["get_study_id_from_name"] == 2  # one per study
    assert (storage.stats["get_trial_id_from_study_id_trial_number"][0]
            - before["get_trial_id_from_study_id_trial_number"]) == 4  # one per trial
    with pytest.raises(KeyError):
        trial_id(storage, first, 7)


def _until(condition, deadline_s: float, what: str) -> None:
    """Poll ``condition`` every 5 ms; fail the test naming ``what`` after ``deadline_s`` seconds."""
    t0 = time.monotonic()
    while not condition():
        assert time.monotonic() - t0 < deadline_s, f"no {what} in {deadline_s} s"
        time.sleep(0.005)


def test_the_staleness_rule_counts_on_its_own_clock_from_the_last_change():
    now = [0.0]
    watch = StaleWatch(10.0, clock=lambda: now[0])
    assert not watch.stale(7, {"n": 1})
    now[0] = 9.0
    assert not watch.stale(7, {"n": 1})
    assert not watch.stale(7, {"n": 2})  # a beat: the count starts again
    now[0] = 18.9
    assert not watch.stale(7, {"n": 2})
    now[0] = 19.0
    assert watch.stale(7, {"n": 2}) and watch.silent_for(7, {"n": 2}) == 10.0


def test_a_trial_of_another_machine_whose_heartbeat_stops_is_failed_with_a_reason_and_re_asked(tmp_path):
    cfg = load_config(write_campaign(tmp_path, name="stale", rounds=1))
    lines: list[str] = []
    coordinator = Campaign(cfg, log=lines.append, options=ClusterOptions(stale_after_s=10.0))
    now = [0.0]
    coordinator.watch.clock = lambda: now[0]
    study = coordinator.trials.round_study(1)
    trial = study.ask()  # a worker elsewhere claims it, then dies
    suggest_design(trial, cfg.space)
    for key, value in {"origin": "asked", "round": 1, "heartbeat": {"n": 1},
                       "worker": {"host": "elsewhere", "pid": 4321, "started": 0.0, "session": "s"}}.items():
        trial.set_user_attr(key, value)
    assert coordinator.trials.recover_stale(1, study) == 0
    now[0] = 6.0
    trial.set_user_attr("heartbeat", {"n": 2})
    assert coordinator.trials.recover_stale(1, study) == 0
    now[0] = 15.0
    assert coordinator.trials.recover_stale(1, study) == 0  # 9 s since the last beat
    now[0] = 16.5
    assert coordinator.trials.recover_stale(1, study) == 1
    (failed,) = study.get_trials(states=(TS.FAIL,))
    reason = failed.user_attrs["fail_reason"]
    assert reason.startswith("stale: worker pid 4321 on elsewhere sent no heartbeat for 10 s") and "re-asked" in reason
    assert failed.user_attrs["final"] is False
    (again,) = study.get_trials(states=(TS.WAITING,))
    assert again.user_attrs["retry_of"] == failed.number
    assert again.system_attrs["fixed_params"] == failed.params
    assert any("marked failed and re-asked" in line for line in lines)


# --- artifacts and the published record --------------------------------------------------------------------------
def _folder(root: Path) -> Path:
    root.mkdir(parents=True)
    (root / "result.json").write_text('{"status": "converged"}')
    (root / "design.npz").write_bytes(bytes(range(256)) * 40)
    (root / "plots").mkdir()
    (root / "plots" / "design.png").write_bytes(b"\x89PNG....")
    (root / ".lock").write_text("")
    (root / "checkpoint.npz").write_bytes(b"partial")
    return root


def test_a_run_folder_travels_through_the_artifact_store_intact(tmp_path):
    store = open_artifact_store(str(tmp_path / "store"))
    study = optuna.create_study()
    trial = study.ask()
    src = _folder(tmp_path / "here" / "scr-0123")
    record = upload_folder(store, src, trial)
    assert record["files"] == 3 and f"artifacts:{record['id']}" in study.get_trials()[0].system_attrs
    dest = tmp_path / "there" / "scr-0123"
    assert fetch_folder(store, record, dest) is True
    for rel in ("result.json", "design.npz", "plots/design.png"):
        assert (dest / rel).read_bytes() == (src / rel).read_bytes()
    assert not (dest / "checkpoint.npz").exists()
    assert fetch_folder(store, record, dest) is False  # complete already
    with pytest.raises(LoopError, match="SHA-256"):
        fetch_folder(store, {**record, "sha256": "0" * 64}, tmp_path / "else" / "scr-0123")
    with pytest.raises(LoopError, match="not in the artifact store"):
        fetch_folder(store, {**record, "id": str(uuid.uuid4())}, tmp_path / "else" / "scr-0123")


def test_an_artifact_that_would_unpack_outside_its_folder_is_refused(tmp_path):
    import hashlib

    evil = tmp_path / "evil.tar.gz"
    (tmp_path / "x").write_text("x")
    with tarfile.open(evil, "w:gz") as tar:
        tar.add(tmp_path / "x", arcname="../outside.txt")
    store = open_artifact_store(str(tmp_path / "store"))
    with open(evil, "rb") as fh:
        store.write("evil", fh)
    record = {"id": "evil", "sha256": hashlib.sha256(evil.read_bytes()).hexdigest()}
    with pytest.raises(LoopError, match="not a plain relative file"):
        fetch_folder(store, record, tmp_path / "designs" / "scr-1")
    assert not (tmp_path / "designs" / "outside.txt").exists()


def test_a_worker_rebuilds_the_config_and_names_run_folders_as_the_coordinator_does(tmp_path):
    cfg = load_config(write_campaign(tmp_path / "coordinator", name="pub"))
    storage = optuna.storages.InMemoryStorage()
    assert read_record(storage, "pub") is None
    publish_campaign(storage, cfg, ClusterOptions(stale_after_s=30.0), "/mnt/artifacts", {"host": "c"})
    record = read_record(storage, "pub")
    assert record["options"] == {"stale_after_s": 30.0, "heartbeat_s": 6.0, "artifacts": "/mnt/artifacts"}
    assert record["state"] == "running"
    wcfg = worker_config(record, tmp_path / "worker", "postgresql://lab@db/gf")
    assert wcfg.campaign_dir == (tmp_path / "worker" / "pub").resolve()
    assert wcfg.screening.scene_path.read_bytes() == cfg.screening.scene_path.read_bytes()
    assert (wcfg.space, wcfg.sampler, wcfg.acquisition, wcfg.trials_per_round, wcfg.seed) == \
        (cfg.space, cfg.sampler, cfg.acquisition, cfg.trials_per_round, cfg.seed)
    trial = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=1)).ask()
    suggest_design(trial, cfg.space)
    for level in ("screening", "full"):
        assert design_id(getattr(wcfg, level), trial.params) == design_id(getattr(cfg, level), trial.params)


# --- a real server --------------------------------------------------------------------------------------------------
def test_a_database_restart_is_survived_by_retrying(postgres, monkeypatch):
    url, password = postgres
    ctl = os.environ.get("GRIPFORGE_TEST_POSTGRES_CTL")
    if not ctl:
        pytest.skip("restarting the server needs GRIPFORGE_TEST_POSTGRES_CTL (.ci/postgres.sh up exports it)")
    if password:
        monkeypatch.setenv(ENV_PASSWORD, password)
    lines: list[str] = []
    storage = open_storage(url, retry=RetryPolicy(first_s=0.2, max_s=1.0, give_up_s=60.0), say=lines.append)
    study = optuna.create_study(storage=storage, study_name=f"restart-{uuid.uuid4().hex[:8]}", direction="maximize")
    trial = study.ask()
    subprocess.run(["bash", ctl, "stop"], check=True, capture_output=True, timeout=60)
    later = threading.Timer(2.0, subprocess.run, args=(["bash", ctl, "start"],),
                            kwargs={"check": True, "capture_output": True, "timeout": 60})
    later.start()
    try:
        trial.set_user_attr("while", "down")  # fails until the server is back
        study.tell(trial, 2.0)
    finally:
        later.join()
    (t,) = study.get_trials()
    assert t.state == TS.COMPLETE and t.values == [2.0] and t.user_attrs["while"] == "down"
    assert any("failed (OperationalError" in line for line in lines)
    assert any("succeeded after" in line for line in lines)


LOGGED = """
import os, signal, sys
from pathlib import Path
import fem.optim.optimize
import fem.output.run_folder
from loop import cli

log, role = sys.argv[1], sys.argv[2]
real, real_save = fem.optim.optimize.optimize, fem.optim.optimize._Loop.save

def note(word, name):
    with open(log, "a") as fh:
        fh.write(f"{word} {os.getpid()} {name}\\n")

def logged(scene, x0, settings=None, out_dir=None, **kwargs):
    note("start", Path(out_dir).name)
    design = real(scene, x0, settings, out_dir=out_dir, **kwargs)
    note("done", Path(out_dir).name)
    return design

def save(self, path, *args, **kwargs):
    real_save(self, path, *args, **kwargs)
    if role == "victim" and self.iteration == 2:  # mid-TO of its first trial, a checkpoint written
        note("kill", Path(path).parent.name)
        os.kill(os.getpid(), signal.SIGKILL)

fem.optim.optimize.optimize = logged
fem.optim.optimize._Loop.save = save
import fem.output.run_folder as run_folder
run_folder.plot_convergence = run_folder.plot_design_slices = lambda *a, **k: None  # see _no_plots
cli.COMMAND_MODULES = ("loop.commands.campaign",)
sys.exit(cli.main(sys.argv[3:]))
"""


def _no_plots(mp: pytest.MonkeyPatch) -> None:
    """No PNGs in run folders: three quarters of a tiny TO's time, and nothing here looks at them."""
    import fem.output.run_folder

    for name in ("plot_convergence", "plot_design_slices"):
        mp.setattr(fem.output.run_folder, name, lambda *a, **k: None)


def _fleet_config(folder: Path, name: str, top: str) -> Path:
    path = write_campaign(folder, name=name, rounds=2, top=top)
    path.write_text(path.read_text().replace("trials_per_round = 3\npromote = 2\ndesigns_per_round = 2",
                                             "trials_per_round = 4\npromote = 4\ndesigns_per_round = 4"))
    return path


def _wait_for(path: Path, text: str, deadline_s: float) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < deadline_s:
        if path.is_file() and text in path.read_text():
            return
        time.sleep(0.1)
    raise AssertionError(f"{path.name}: no {text!r} after {deadline_s} s:\n{path.read_text()[-2000:]}")


def test_a_coordinator_and_three_workers_finish_a_campaign_though_one_worker_is_killed(tmp_path, postgres,
                                                                                        monkeypatch):
    url, password = postgres
    name = f"fleet-{uuid.uuid4().hex[:8]}"
    single = load_config(_fleet_config(tmp_path / "single", name, ""))  # the same campaign in one process
    _no_plots(monkeypatch)
    run_campaign(single, log=None)
    single_rounds = CampaignPaths(single.campaign_dir).read_rounds()

    path = _fleet_config(tmp_path / "fleet", name, f'storage = "{url}"')
    script = tmp_path / "logged.py"
    script.write_text(textwrap.dedent(LOGGED))
    secret = tmp_path / "db.secret"
    secret.write_text(f"{password or ''}\n")
    secret.chmod(0o600)
    runs = tmp_path / "runs.log"
    env = {k: v for k, v in os.environ.items() if k not in (ENV_PASSWORD, "PGPASSWORD", ENV_PASSWORD_FILE)}
    env.update(PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    procs, outs = [], []
    for i, role in enumerate(("victim", "plain", "plain")):
        out = tmp_path / f"worker{i}.out"
        wenv = {**env, "GRIPFORGE_WORKER_HOST": f"worker-{i}"}  # as if on three other machines
        if password:
            wenv[ENV_PASSWORD] = password
        cmd = [sys.executable, str(script), str(runs), role, "campaign", "worker", name, "--storage", url,
               "--workdir", str(tmp_path / f"w{i}"), "--poll", "0.2", "--wait", "120"]
        with open(out, "w") as fh:
            procs.append(subprocess.Popen(cmd, env=wenv, cwd=tmp_path, stdout=fh, stderr=subprocess.STDOUT))
        outs.append(out)
    for out in outs:  # every worker up and waiting before the coordinator publishes the campaign
        _wait_for(out, "waiting for the coordinator", 90)
    coord_out = tmp_path / "coordinator.out"
    cmd = [sys.executable, str(script), str(runs), "plain", "campaign", "run", str(path), "--poll", "0.3",
           "--stale-after", "8", "--storage-secret", str(secret)]
    with open(coord_out, "w") as fh:
        coordinator = subprocess.run(cmd, env=env, cwd=tmp_path, stdout=fh, stderr=subprocess.STDOUT, timeout=300)
    for p in procs:
        p.wait(timeout=60)
    texts = [o.read_text() for o in [*outs, coord_out]]
    assert coordinator.returncode == 0, texts[-1][-3000:]
    assert [p.returncode for p in procs] == [-9, 0, 0], [t[-1500:] for t in texts]

    log = [line.split() for line in runs.read_text().splitlines()]
    (killed,) = [(pid, folder) for word, pid, folder in log if word == "kill"]
    assert ["start", *killed] in log and ["done", *killed] not in log  # killed mid-TO
    done = [folder for word, _, folder in log if word == "done"]
    assert len(done) == len(set(done)) == 2 * 4 + 2 * 4, log  # every run folder optimised to completion once

    cfg = load_config(path)
    storage = open_storage(cfg.storage_spec(), str(secret))
    stale = []
    for k in (1, 2):
        study = optuna.load_study(study_name=round_study_name(name, k), storage=storage)
        trials = [t for t in study.get_trials() if t.user_attrs.get("origin") == "asked"]
        assert all(t.state in (TS.COMPLETE, TS.FAIL) for t in trials)  # none left RUNNING or WAITING
        complete = [t for t in trials if t.state == TS.COMPLETE]
        assert len(complete) == 4 and len({json.dumps(t.params, sort_keys=True) for t in complete}) == 4
        for t in trials:
            if t.state == TS.FAIL:
                assert t.user_attrs["fail_reason"]
                if not t.user_attrs["final"]:  # re-asked: its twin finished with the same parameters
                    stale.append(t)
                    (twin,) = [c for c in complete if c.user_attrs.get("retry_of") == t.number]
                    assert twin.params == t.params and twin.user_attrs["design_id"] == killed[1]
        for t in complete:  # the coordinator has every run folder (fetched from the artifact store)
            assert (cfg.campaign_dir / t.user_attrs["run_dir"] / "result.json").is_file()
        hosts = {t.user_attrs["worker"]["host"] for t in complete}
        assert hosts & {"worker-1", "worker-2"}, hosts
        if k == 2:  # the surrogate promoted after round 1 scores round 2 on the workers too
            assert {t.user_attrs["scores"]["scorer"] for t in complete} == {"surrogate:v1:ucb"}
    assert len(stale) == 1
    assert stale[0].user_attrs["fail_reason"].startswith(f"stale: worker pid {killed[0]} on worker-0 sent no "
                                                         "heartbeat for 8 s")
    rounds = CampaignPaths(cfg.campaign_dir).read_rounds()
    assert [r["status"] for r in rounds] == ["done", "done"]
    assert [len(r["batch"]) for r in rounds] == [len(r["batch"]) for r in single_rounds] == [4, 4]
    assert rounds[1]["scorer"] == single_rounds[1]["scorer"] == {"kind": "surrogate", "version": "v1",
                                                                 "correction": None}
    record = read_record(storage, name)
    assert record["state"] == "done" and "v1" in record["registry"]
    if password:  # never written: not in a file, a log, the record or a trial
        files = [p for p in tmp_path.rglob("*") if p.is_file() and p != secret and p.suffix != ".gz"]
        assert not [p for p in files if password.encode() in p.read_bytes()]
        assert all(password not in t for t in texts)
        attrs = json.dumps([record] + [t.user_attrs for k in (1, 2) for t in optuna.load_study(
            study_name=round_study_name(name, k), storage=storage).get_trials()])
        assert password not in attrs
