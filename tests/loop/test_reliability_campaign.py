"""Issue 17, campaigns: no password in a storage URL, no hang on a database that is down, one line for a damaged
journal, runs/ as the one default root, sane numbers in configs, valid JSON from --json.

None of these runs a trial: campaign folders are written by hand (campaign.json from the config, a journal or
a closed loopback port as the storage), so every test takes a second or two.
"""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import optuna
import pytest

from loop import cli
from loop.campaign.config import load_config
from loop.campaign.secrets import redact
from loop.campaign.state import FORMAT, CampaignPaths
from loop.campaign.storage import open_storage, round_study_name
from loop.defaults import RUNS_ROOT
from loop.errors import LoopError
from tests.loop.campaign_helpers import ROOT, write_campaign

COMMANDS = ("loop.commands.campaign",)
SECRET = "S3cretPw42"


@pytest.fixture(autouse=True)
def _campaign_commands_only(monkeypatch):
    monkeypatch.setattr(cli, "COMMAND_MODULES", COMMANDS)
    for name in ("GRIPFORGE_DB_PASSWORD", "GRIPFORGE_DB_PASSWORD_FILE", "GRIPFORGE_STORAGE", "PGPASSWORD"):
        monkeypatch.delenv(name, raising=False)


def _closed_port() -> int:
    """A loopback port nobody listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(folder: Path, name: str = "tiny", edit: tuple[str, str] = ("", ""), **kwargs) -> Path:
    """:func:`write_campaign`'s config of one round, with ``edit = (old, new)`` replaced in its text."""
    path = write_campaign(folder, name=name, rounds=1, **kwargs)
    if edit[0]:
        assert edit[0] in path.read_text()
        path.write_text(path.read_text().replace(*edit))
    return path


def _started(folder: Path, name: str = "tiny", top: str = "", records: list | None = None,
             edit: tuple[str, str] = ("", "")) -> Path:
    """A campaign folder as `campaign run` leaves it before its first trial: campaign.json (and rounds.json)."""
    cfg = load_config(_config(folder, name, edit, top=top))
    paths = CampaignPaths(cfg.campaign_dir)
    paths.create()
    paths.config_file.write_text(json.dumps({"config": cfg.as_dict(), "created": "2026-01-01T00:00:00+00:00"}))
    if records is not None:  # written as the json module writes NaN and Infinity (tokens JSON does not have)
        paths.rounds_file.write_text(json.dumps({"format": FORMAT, "rounds": records}))
    return cfg.campaign_dir


def _no_constants(text: str) -> object:
    """``json.loads`` that refuses NaN and Infinity, as every other JSON reader does."""
    def refuse(token: str) -> None:
        raise ValueError(f"not JSON: {token}")

    return json.loads(text, parse_constant=refuse)


def _one_line_error(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert lines and "Traceback" not in err, err
    assert lines[-1].startswith("gripforge campaign: error: "), err
    return lines[-1]


# --- security: no password in a storage URL, in any form -----------------------------------------------------------
PASSWORD_URLS = (
    f"postgresql://lab:{SECRET}@db.lab/gf",
    f"postgresql://lab@db.lab/gf?password={SECRET}",
    f"postgresql://lab@db.lab/gf?sslmode=require&PassWord={SECRET}",
    f"postgresql://lab@db.lab/gf?sslpassword={SECRET}",
    f"postgresql+psycopg2://lab@db.lab/gf?pass%77ord={SECRET}",
    f"mysql://lab@db.lab/gf?passwd={SECRET}",
)


def test_a_config_whose_storage_url_carries_a_password_in_any_form_is_refused(tmp_path):
    for i, url in enumerate(PASSWORD_URLS):
        path = write_campaign(tmp_path / str(i), name="leaky", top=f'storage = "{url}"')
        with pytest.raises(LoopError) as err:
            load_config(path)
        text = str(err.value)
        assert SECRET not in text and "storage" in text and "--storage-secret" in text, (url, text)
        assert "\n" not in text
    # a file the password is read from is no password: accepted
    cfg = load_config(write_campaign(tmp_path / "ok", name="ok", top='storage = "postgresql://lab@db/gf?passfile=x"'))
    assert cfg.storage.endswith("passfile=x")


def test_every_form_of_a_url_password_is_redacted():
    for url in PASSWORD_URLS:
        assert SECRET not in redact(f"cannot reach {url}: refused"), url
    assert redact("postgresql://lab@db/gf?sslmode=require") == "postgresql://lab@db/gf?sslmode=require"


def test_campaign_worker_refuses_a_password_url_given_on_the_command_line_or_in_the_environment(tmp_path, capsys,
                                                                                                 monkeypatch):
    port = _closed_port()
    cases = ((["--storage", f"postgresql://lab:{SECRET}@127.0.0.1:{port}/gf"], "--storage"),
             (["--storage", f"postgresql://lab@127.0.0.1:{port}/gf?password={SECRET}"], "--storage"),
             ([], "GRIPFORGE_STORAGE"))
    monkeypatch.setenv("GRIPFORGE_STORAGE", f"postgresql://lab@127.0.0.1:{port}/gf?Password={SECRET}")
    for extra, field in cases:
        rc = cli.main(["campaign", "worker", "demo", *extra, "--workdir", str(tmp_path / "w"), "--retry-for", "0",
                       "--wait", "0"])
        out, err = capsys.readouterr()
        line = _one_line_error(err)
        assert rc == 2 and field in line and "holds a password" in line and "--storage-secret" in line, err
        assert SECRET not in out + err
    assert not (tmp_path / "w").exists()


def test_campaign_run_with_a_password_url_writes_the_secret_nowhere_and_prints_it_nowhere(tmp_path, capsys):
    url = f"postgresql://lab@127.0.0.1:{_closed_port()}/gf?password={SECRET}"
    path = write_campaign(tmp_path, name="leaky", top=f'storage = "{url}"')
    rc = cli.main(["campaign", "run", str(path), "--retry-for", "0"])
    out, err = capsys.readouterr()
    assert rc == 2 and "holds a password" in _one_line_error(err)
    assert SECRET not in out + err
    leaks = [p for p in tmp_path.rglob("*") if p.is_file() and p != path and SECRET.encode() in p.read_bytes()]
    assert leaks == []
    assert not (tmp_path / "out" / "leaky" / "campaign.json").exists()


def test_a_campaign_record_that_holds_a_password_is_refused_without_showing_it(tmp_path, capsys):
    folder = _started(tmp_path)
    record = json.loads((folder / "campaign.json").read_text())
    record["config"]["storage"] = f"postgresql://lab@127.0.0.1:{_closed_port()}/gf?password={SECRET}"
    (folder / "campaign.json").write_text(json.dumps(record))  # as an older gripforge wrote it
    for command in (["status", str(folder), "--json"], ["status", str(folder)], ["report", str(folder)]):
        rc = cli.main(["campaign", *command, "--retry-for", "0"])
        out, err = capsys.readouterr()
        assert rc == 2 and "holds a database password" in _one_line_error(err), err
        assert SECRET not in out + err
    assert not (folder / "report").exists()


# --- hangs: a database that is down ---------------------------------------------------------------------------------
def test_status_and_report_with_the_database_down_fail_within_their_retry_time_naming_the_storage(tmp_path, capsys):
    url = f"postgresql://gf@127.0.0.1:{_closed_port()}/gf_test"
    folder = _started(tmp_path, top=f'storage = "{url}"')
    for command in ("status", "report"):
        t0 = time.monotonic()
        rc = cli.main(["campaign", command, str(folder), "--retry-for", "1"])
        seconds = time.monotonic() - t0
        out, err = capsys.readouterr()
        line = _one_line_error(err)
        assert rc == 2 and seconds < 15, (seconds, err)
        assert url in line and "--retry-for" in line and "not reachable" in line, line
        assert f"{command}: waiting for the campaign's storage" in err  # said while it waited
    parser = cli.build_parser()
    for command in ("status", "report"):  # a few seconds by default, not the workers' ten minutes
        assert parser.parse_args(["campaign", command, "x"]).retry_for == 10.0


def test_a_storage_that_is_down_is_reported_in_one_line_by_open_storage():
    url = f"postgresql://gf@127.0.0.1:{_closed_port()}/gf_test"
    from loop.campaign.retry import RetryPolicy

    lines: list[str] = []
    t0 = time.monotonic()
    with pytest.raises(LoopError, match="not reachable after") as err:
        open_storage(url, retry=RetryPolicy(first_s=0.05, max_s=0.1, give_up_s=0.5), say=lines.append)
    assert time.monotonic() - t0 < 10 and "--retry-for" in str(err.value) and url in str(err.value)
    assert lines and all(url in line for line in lines if "failed" in line)


# --- a damaged journal --------------------------------------------------------------------------------------------
def _journal_with_garbage(folder: Path, name: str, where: str) -> Path:
    journal = folder / "optuna.journal"
    storage = open_storage(f"journal:{journal}")
    study = optuna.create_study(storage=storage, study_name=round_study_name(name, 1), direction="maximize")
    study.optimize(lambda t: t.suggest_float("x", 0.0, 1.0), n_trials=2)
    lines = journal.read_bytes().splitlines(keepends=True)
    garbage = b"}}} not a record {{{\n"
    lines = [lines[0], garbage, *lines[1:]] if where == "middle" else [*lines, garbage]
    journal.write_bytes(b"".join(lines))
    return journal


@pytest.mark.parametrize("where", ["middle", "end"])
def test_a_garbage_line_in_the_journal_is_one_line_naming_the_file_for_status_and_for_a_resumed_run(tmp_path, capsys,
                                                                                                     where):
    folder = _started(tmp_path, records=[{"round": 1, "status": "trials"}])
    journal = _journal_with_garbage(folder, "tiny", where)
    n = 2 if where == "middle" else len(journal.read_bytes().splitlines())
    for command in (["status", str(folder)], ["status", str(folder), "--json"], ["report", str(folder)],
                    ["run", str(tmp_path / "tiny.toml")]):
        rc = cli.main(["campaign", *command])
        out, err = capsys.readouterr()
        line = _one_line_error(err)
        assert rc == 2 and str(journal) in line and f"line {n}" in line and "backup" in line, (command, err)


# --- the default root: runs/ under the current folder ---------------------------------------------------------------
def test_status_and_report_find_a_campaign_by_name_under_runs_in_the_current_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    folder = _started(tmp_path / "configs", name="quickstart", edit=('out = "out"\n', ""))  # a config naming no out
    assert folder == (tmp_path / RUNS_ROOT / "quickstart").resolve()
    assert cli.main(["campaign", "status", "quickstart"]) == 0
    assert capsys.readouterr().out.startswith("campaign quickstart (closed loop): 0/1 round(s) done")
    assert cli.main(["campaign", "report", "quickstart"]) == 0
    assert (tmp_path / "runs" / "quickstart" / "report" / "report.json").is_file()
    args = cli.build_parser().parse_args(["campaign", "worker", "quickstart"])
    assert Path(args.workdir) == RUNS_ROOT / "workers"
    assert cli.build_parser().parse_args(["campaign", "status", "x"]).root == str(RUNS_ROOT)


def test_the_quickstart_config_writes_where_status_looks_from_the_repository_root(monkeypatch):
    monkeypatch.chdir(ROOT)
    cfg = load_config(ROOT / "experiments" / "campaigns" / "quickstart.toml")
    from loop.commands.campaign import DEFAULT_ROOT

    assert cfg.out_root == (ROOT / DEFAULT_ROOT).resolve() and cfg.campaign_dir.name == "quickstart"


# --- numbers in campaign configs -----------------------------------------------------------------------------------
BAD_NUMBERS = (  # (where in the config, TOML text, key named in the message); each accepted before issue 17
    ("top", "[acquisition]\nkappa = 1e300\n", "acquisition.kappa"),
    ("top", "[acquisition]\nxi = -1e300\n", "acquisition.xi"),
    ("top", "[surrogate.params]\nalpha = nan\n", "surrogate.params.alpha"),
    ("edit", ("n_startup_trials = 2", "prior_weight = inf"), "sampler.prior_weight"),
    ("edit", ("max_iter = 3\ncheckpoint_every", "max_iter = 3\nmove = -1e300\ncheckpoint_every"), "optimize.move"),
    ("lab", "wait_s = 1e300\n", "lab.wait_s"),
    ("lab", "vacuum_kPa = nan\n", "lab.vacuum_kPa"),
)


def test_non_finite_or_absurd_numbers_in_a_campaign_config_fail_naming_the_key(tmp_path):
    for i, (where, text, key) in enumerate(BAD_NUMBERS):
        path = _config(tmp_path / str(i), **{where: text})
        with pytest.raises(LoopError) as err:
            load_config(path)
        assert key in str(err.value) and "\n" not in str(err.value), (text, str(err.value))
    path = write_campaign(tmp_path / "seed", seed=-1)
    with pytest.raises(LoopError, match=r"seed = -1: give an integer in \[0, 4294967296\)"):
        load_config(path)


# --- --json is JSON ------------------------------------------------------------------------------------------------
def test_campaign_status_json_is_valid_json_even_with_non_finite_values_recorded(tmp_path, capsys):
    records = [{"round": 1, "status": "done", "batch": ["full-d1"], "scorer": {"kind": "prior", "prior": "cost"},
                "promoted": [{"design_id": "full-d1", "trial": 0, "layers": 1, "values": [float("inf")],
                              "status": "converged"}],
                "measured": {"full-d1": {"sphere": float("nan")}}}]
    folder = _started(tmp_path, records=records)
    assert cli.main(["campaign", "status", str(folder), "--json"]) == 0
    status = _no_constants(capsys.readouterr().out)
    assert status["tested"][0]["measured"] == {"sphere": None}
    assert status["rounds"][0]["best_measured_N"] is None
    assert cli.main(["campaign", "status", str(folder)]) == 0  # the text form too
    assert "nan" not in capsys.readouterr().out.lower()


# --- damaged records and a campaign folder that cannot be made: one line, not a traceback -----------------------------
def test_damaged_campaign_records_are_one_line_naming_the_file(tmp_path, capsys):
    folder = _started(tmp_path, records=[{"round": 1, "status": "trials"}])
    config = (folder / "campaign.json").read_text()
    damage = (("campaign.json", "[]"), ("campaign.json", '{"config": {"name": "tiny"}}'),
              ("rounds.json", json.dumps({"format": FORMAT, "rounds": [{"status": "done"}]})),
              ("rounds.json", json.dumps({"format": FORMAT, "rounds": ["done"]})))
    for name, text in damage:
        (folder / "campaign.json").write_text(config)
        (folder / name).write_text(text)
        rc = cli.main(["campaign", "status", str(folder)])
        line = _one_line_error(capsys.readouterr().err)
        assert rc == 2 and str(folder / name) in line and "backup" in line, (name, text, line)


def test_a_campaign_folder_that_cannot_be_created_is_one_line(tmp_path, capsys):
    (tmp_path / "blocker").write_text("a file where the campaigns' folder should be")
    path = _config(tmp_path, top='out = "blocker"', edit=('out = "out"\n', ""))
    rc = cli.main(["campaign", "run", str(path)])
    line = _one_line_error(capsys.readouterr().err)
    assert rc == 2 and str(tmp_path / "blocker" / "tiny") in line, line
