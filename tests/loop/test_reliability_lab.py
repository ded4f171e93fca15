"""Issue 17, the lab and the surrogate commands: design ids are names, stale locks, empty logs, unwritable
folders, default places under runs/, valid --json. Each test failed on the code before the fix."""

from __future__ import annotations

import csv
import errno
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from loop import cli
from loop.errors import LoopError
from loop.lab import store as store_module
from loop.lab.archive import DesignArchive
from loop.lab.plan import PLAN_COLUMNS, build_plan, read_plan, write_plan
from loop.lab.schema import COLUMN_NAMES, rows_to_table, validate_rows, write_log
from loop.lab.store import LogStore
from loop.lab.synthetic import write_design_folder
from surrogate.errors import SurrogateError
from tests.loop.lab_scenes import block, good_row, write_csv_log

TRAVERSAL = "d1/../../elsewhere"


def _lab(monkeypatch):
    monkeypatch.setattr(cli, "COMMAND_MODULES", ("loop.commands.lab",))


def _one_line_error(capsys, rc: int, *needles: str) -> str:
    """The command failed with status 2 and one line on stderr (no traceback) holding every needle."""
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for n in needles:
        assert n in err, (n, err)
    return err


def _design(folder: Path) -> Path:
    return write_design_folder(folder, block(shape=(2, 2, 2)), np.ones((2, 2, 2), dtype=np.int32), analyse=False)


@pytest.fixture
def archive(tmp_path) -> Path:
    """``tmp/runs/d1``, a design of the archive, and ``tmp/elsewhere``, a run folder outside it."""
    _design(tmp_path / "runs" / "d1")
    _design(tmp_path / "elsewhere")
    return tmp_path / "runs"


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# --- 1. design ids are names, never paths --------------------------------------------------------------
def test_plan_refuses_a_design_id_that_is_a_path(archive, tmp_path, monkeypatch, capsys):
    _lab(monkeypatch)
    out = tmp_path / "plan.csv"
    rc = cli.main(["lab", "plan", "d1", TRAVERSAL, "--objects", "sphere", "--repeats", "1", "--out", str(out)])
    _one_line_error(capsys, rc, TRAVERSAL, "never a path")
    assert not out.exists()


def test_the_archive_does_not_load_a_design_outside_it(archive):
    designs = DesignArchive(archive)
    assert (archive / TRAVERSAL / "config.json").is_file()  # the path does reach the folder outside
    assert TRAVERSAL not in designs
    with pytest.raises(LoopError, match="never a path"):
        designs.load(TRAVERSAL)
    assert designs.load("d1").design_id == "d1"


def test_emulate_refuses_a_hand_written_plan_that_names_a_path(archive, tmp_path, monkeypatch, capsys):
    _lab(monkeypatch)
    rows = build_plan(["d1"], objects=["sphere"], repeats=1, poses="centre", durability_cycles=None)
    plan = tmp_path / "plan.csv"
    with open(plan, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(PLAN_COLUMNS)
        for r in rows:
            w.writerow([TRAVERSAL if c == "design_id" else r[c] for c in PLAN_COLUMNS])
    with pytest.raises(LoopError, match="never a path"):
        read_plan(plan)
    rc = cli.main(["lab", "emulate", str(plan), "--designs", str(archive)])
    _one_line_error(capsys, rc, TRAVERSAL, "never a path")
    assert not (tmp_path / "plan.log.parquet").exists()


@pytest.mark.parametrize("bad", [TRAVERSAL, "c:elsewhere", "a\\b", "with space"])
def test_import_quarantines_a_design_id_that_is_not_a_name_even_without_an_archive(tmp_path, bad):
    report = LogStore(tmp_path / "store").import_files([write_csv_log(tmp_path / "log.csv", [good_row(design_id=bad)])])
    assert report.added == 0 and report.quarantined == 1
    assert "design_id" in report.summary() and "never a path" in report.summary()


def test_report_refuses_logs_whose_design_id_is_a_path(tmp_path):
    from loop.lab.reports import write_reports

    good, _ = validate_rows([good_row(repeat=str(r)) for r in range(2)], COLUMN_NAMES)
    table = rows_to_table([{**r, "design_id": "d1/../../x"} for r in good])  # a store of an older version
    with pytest.raises(LoopError, match="never a path"):
        write_reports(table, tmp_path / "deep" / "report")
    assert not (tmp_path / "x.png").exists() and not (tmp_path / "deep").exists()


def test_the_surrogate_applies_the_same_rule_to_the_ids_it_reads(tmp_path):
    from surrogate.archive import read_designs
    from surrogate.schema import rows_from_table

    (tmp_path / "c").mkdir()
    with pytest.raises(SurrogateError, match="never a path"):
        read_designs(tmp_path, ["c:elsewhere"])
    good, _ = validate_rows([good_row()], COLUMN_NAMES)
    with pytest.raises(SurrogateError, match="design_id"):
        rows_from_table(rows_to_table([{**good[0], "design_id": "a/b"}]), "grasp log t")


# --- 2. a stale lock is taken over, a live one blocks ---------------------------------------------------
def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.mark.parametrize("form", ["json", "bare pid"])
def test_a_lock_of_a_dead_import_is_taken_over_with_a_line_saying_so(tmp_path, form):
    pid = _dead_pid()
    root = tmp_path / "store"
    root.mkdir()
    text = json.dumps({"pid": pid, "host": socket.gethostname(), "token": "x"}) if form == "json" else str(pid)
    (root / ".lock").write_text(text)
    said: list[str] = []
    report = LogStore(root, log=said.append).import_files([write_csv_log(tmp_path / "log.csv", [good_row()])])
    assert report.added == 1
    assert len(said) == 1 and "took over" in said[0] and str(pid) in said[0]
    assert not (root / ".lock").exists()


def test_a_lock_of_a_dead_import_is_taken_over_by_the_cli_with_a_line_on_stderr(tmp_path, monkeypatch, capsys):
    _lab(monkeypatch)
    root = tmp_path / "store"
    root.mkdir()
    (root / ".lock").write_text(json.dumps({"pid": _dead_pid(), "host": socket.gethostname()}))
    log = write_csv_log(tmp_path / "log.csv", [good_row()])
    assert cli.main(["lab", "import", str(log), "--store", str(root)]) == 0
    assert "took over the lock" in capsys.readouterr().err


def test_a_live_owner_still_blocks_and_is_named(tmp_path):
    root = tmp_path / "store"
    root.mkdir()
    owner = {"pid": os.getpid(), "host": socket.gethostname(), "started": "2024-05-01T12:00:00Z", "token": "live"}
    (root / ".lock").write_text(json.dumps(owner))
    with pytest.raises(LoopError, match=f"pid {os.getpid()} on this host since 2024-05-01T12:00:00Z.*still running"):
        LogStore(root).import_files([write_csv_log(tmp_path / "log.csv", [good_row()])])
    assert json.loads((root / ".lock").read_text()) == owner  # untouched
    assert not (root / "parts").exists()


def test_a_lock_of_another_host_blocks(tmp_path):
    root = tmp_path / "store"
    root.mkdir()
    (root / ".lock").write_text(json.dumps({"pid": _dead_pid(), "host": "rig-pc-7"}))
    with pytest.raises(LoopError, match="on host rig-pc-7"):
        LogStore(root).import_files([write_csv_log(tmp_path / "log.csv", [good_row()])])


def test_the_lock_records_host_and_pid_while_importing(tmp_path, monkeypatch):
    seen = {}
    real = store_module.validate_rows

    def spy(*args, **kwargs):
        seen.update(json.loads((tmp_path / "store" / ".lock").read_text()))
        return real(*args, **kwargs)

    monkeypatch.setattr(store_module, "validate_rows", spy)
    LogStore(tmp_path / "store").import_files([write_csv_log(tmp_path / "log.csv", [good_row()])])
    assert seen["pid"] == os.getpid() and seen["host"] == socket.gethostname() and seen["token"]


def test_two_takeovers_of_one_stale_lock_do_not_both_win(tmp_path, monkeypatch):
    """Another importer takes the stale lock over between our reading it and our turn to take it over: we must
    find its (live) lock, leave it alone and be refused, not remove it."""
    import contextlib

    root = tmp_path / "store"
    root.mkdir()
    (root / ".lock").write_text(json.dumps({"pid": _dead_pid(), "host": socket.gethostname(), "token": "dead"}))
    winner = {"pid": os.getpid(), "host": socket.gethostname(), "token": "winner"}
    real = store_module._serialised

    @contextlib.contextmanager
    def competitor_first(folder):
        with real(folder):
            (root / ".lock").unlink()
            (root / ".lock").write_text(json.dumps(winner))  # it won the takeover just before us
            yield

    monkeypatch.setattr(store_module, "_serialised", competitor_first)
    with pytest.raises(LoopError, match="still running"):
        LogStore(root).import_files([write_csv_log(tmp_path / "log.csv", [good_row()])])
    assert json.loads((root / ".lock").read_text()) == winner


# --- 3. degenerate logs -----------------------------------------------------------------------------------
@pytest.mark.parametrize(("name", "content"), [("empty.csv", b""), ("blank.csv", b"\n  \n"), ("empty.jsonl", b""),
                                               ("blank.jsonl", b"\n\n"), ("empty.parquet", b"")])
def test_an_empty_log_is_an_error_in_one_line(tmp_path, monkeypatch, capsys, name, content):
    _lab(monkeypatch)
    log = tmp_path / name
    log.write_bytes(content)
    store = tmp_path / "store"
    rc = cli.main(["lab", "import", str(log), "--store", str(store)])
    _one_line_error(capsys, rc, name, "nothing was imported")
    assert not store.exists()  # no empty store left behind


def test_an_empty_log_among_good_ones_is_reported_and_fails_the_import(tmp_path, monkeypatch, capsys):
    _lab(monkeypatch)
    (tmp_path / "empty.csv").write_bytes(b"")
    good = write_csv_log(tmp_path / "good.csv", [good_row()])
    rc = cli.main(["lab", "import", str(good), str(tmp_path / "empty.csv"), "--store", str(tmp_path / "s")])
    out = capsys.readouterr().out
    assert rc == 1 and "added 1 row(s)" in out and "empty.csv: unreadable" in out and "no header" in out


def test_a_header_only_log_is_zero_rows_and_says_so(tmp_path):
    """The header proves the file is a log of this schema: a rig that logged no grasp. It imports as 0 rows
    (status 0), with a note."""
    report = LogStore(tmp_path / "store").import_files([write_csv_log(tmp_path / "head.csv", [])])
    assert report.ok and report.added == 0 and "a header and no grasp rows" in report.summary()


def test_a_header_only_log_with_other_columns_is_an_error(tmp_path, monkeypatch, capsys):
    _lab(monkeypatch)
    log = write_csv_log(tmp_path / "head.csv", [], columns=("design", "force"))
    rc = cli.main(["lab", "import", str(log), "--store", str(tmp_path / "s")])
    _one_line_error(capsys, rc, "missing from the file")


def test_report_of_an_empty_log_is_one_line(tmp_path, monkeypatch, capsys):
    _lab(monkeypatch)
    (tmp_path / "empty.csv").write_bytes(b"")
    rc = cli.main(["lab", "report", str(tmp_path / "empty.csv"), "--out", str(tmp_path / "r")])
    _one_line_error(capsys, rc, "empty file")


@pytest.mark.parametrize(("suffix", "content", "needle"), [
    (".jsonl", b"[1, 2]\n", "not a JSON object"),
    (".csv", b"design_id\n" + b"x" * 200_000 + b"\n", "not a readable CSV"),
])
def test_garbled_logs_are_one_line(tmp_path, monkeypatch, capsys, suffix, content, needle):
    _lab(monkeypatch)
    log = tmp_path / f"log{suffix}"
    log.write_bytes(content)
    rc = cli.main(["lab", "report", str(log), "--out", str(tmp_path / "r")])
    _one_line_error(capsys, rc, needle)


@pytest.mark.parametrize(("text", "needle"), [
    ("\xff\xfe garbage", "UTF-8"),
    ('[1, 2]\n', "not an object"),
    (None, "not a finite number"),
])
def test_garbled_plans_are_one_line(tmp_path, monkeypatch, capsys, text, needle):
    _lab(monkeypatch)
    rows = build_plan(["d1"], objects=["sphere"], repeats=1, poses="centre", durability_cycles=None)
    if text is None:  # a cycle count of inf
        plan = tmp_path / "plan.jsonl"
        plan.write_text(json.dumps({**rows[0], "cycle": "inf"}) + "\n")
    else:
        plan = tmp_path / "plan.jsonl"
        plan.write_bytes(text.encode("latin-1"))
    _design(tmp_path / "runs" / "d1")
    rc = cli.main(["lab", "emulate", str(plan), "--designs", str(tmp_path / "runs")])
    _one_line_error(capsys, rc, needle)


def test_a_damaged_store_part_is_one_line(tmp_path, monkeypatch, capsys):
    _lab(monkeypatch)
    st = LogStore(tmp_path / "store")
    st.import_files([write_csv_log(tmp_path / "log.csv", [good_row()])])
    st.parts()[0].write_bytes(b"PAR1 torn")
    rc = cli.main(["lab", "report", "--store", str(tmp_path / "store"), "--out", str(tmp_path / "r")])
    _one_line_error(capsys, rc, "store part", "damaged")
    rc = cli.main(["lab", "import", str(write_csv_log(tmp_path / "more.csv", [good_row(repeat="9")])),
                   "--store", str(tmp_path / "store")])
    _one_line_error(capsys, rc, "store part")


# --- 4. a folder that cannot be written ---------------------------------------------------------------------
def _fail(code: int):
    def raise_(*args, **kwargs):
        raise OSError(code, os.strerror(code), str(args[0]) if args else None)

    return raise_


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES])
def test_import_into_a_full_or_read_only_folder_is_one_line_and_leaves_no_store(tmp_path, monkeypatch, capsys, code):
    _lab(monkeypatch)
    monkeypatch.setattr(store_module, "_write_part", _fail(code))
    store = tmp_path / "new" / "store"
    rc = cli.main(["lab", "import", str(write_csv_log(tmp_path / "log.csv", [good_row(), good_row(force_N="x")])),
                   "--store", str(store)])
    _one_line_error(capsys, rc, str(store), "nothing was imported")
    assert not (tmp_path / "new").exists()


def test_a_failed_commit_removes_its_quarantine_file(tmp_path, monkeypatch):
    st = LogStore(tmp_path / "store")
    st.import_files([write_csv_log(tmp_path / "first.csv", [good_row(repeat="0")])])
    before = _snapshot(tmp_path / "store")
    monkeypatch.setattr(store_module, "_write_part", _fail(errno.ENOSPC))
    with pytest.raises(LoopError, match="no space left"):
        st.import_files([write_csv_log(tmp_path / "second.csv", [good_row(repeat="1"), good_row(object="x")])])
    assert _snapshot(tmp_path / "store") == before


def test_import_into_a_store_below_a_file_is_one_line(tmp_path, monkeypatch, capsys):
    _lab(monkeypatch)
    (tmp_path / "afile").write_text("x")
    rc = cli.main(["lab", "import", str(write_csv_log(tmp_path / "log.csv", [good_row()])),
                   "--store", str(tmp_path / "afile" / "store")])
    _one_line_error(capsys, rc, "afile")


def test_report_into_a_full_folder_is_one_line_and_leaves_the_old_report(tmp_path, monkeypatch, capsys):
    import fem.output.io

    _lab(monkeypatch)
    good, _ = validate_rows([good_row(repeat=str(r)) for r in range(2)], COLUMN_NAMES)
    log = write_log(tmp_path / "log.parquet", rows_to_table(good))
    out = tmp_path / "runs" / "lab_report"
    rc = cli.main(["lab", "report", str(log), "--out", str(out)])
    assert rc == 0
    before = _snapshot(out)
    real = fem.output.io.atomic_write_bytes
    calls = {"n": 0}

    def second_fails(path, data):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real(path, data)

    monkeypatch.setattr(fem.output.io, "atomic_write_bytes", second_fails)
    capsys.readouterr()
    rc = cli.main(["lab", "report", str(log), "--out", str(out)])
    _one_line_error(capsys, rc, "no space left")
    assert _snapshot(out) == before
    assert sorted(p.name for p in out.parent.iterdir()) == ["lab_report"]  # no staging folder left
    calls["n"] = 0
    rc = cli.main(["lab", "report", str(log), "--out", str(tmp_path / "fresh" / "r")])
    _one_line_error(capsys, rc, "no space left")
    assert not (tmp_path / "fresh").exists()


def test_plan_into_a_read_only_folder_is_one_line(tmp_path, monkeypatch, capsys):
    import fem.output.io

    _lab(monkeypatch)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(fem.output.io, "atomic_write_text", _fail(errno.EACCES))
    rc = cli.main(["lab", "plan", "d1", "--objects", "sphere", "--repeats", "1", "--out", str(tmp_path / "p.csv")])
    _one_line_error(capsys, rc, "permission denied")
    rc = cli.main(["lab", "plan", "d1", "--objects", "sphere", "--repeats", "1"])  # the default place
    _one_line_error(capsys, rc, "permission denied")
    assert not (tmp_path / "runs").exists()


def test_emulate_writes_the_log_and_its_summary_as_a_pair(archive, tmp_path, monkeypatch, capsys):
    import fem.output.io
    import loop.lab.virtual as virtual

    _lab(monkeypatch)
    good, _ = validate_rows([good_row(design_id="d1")], COLUMN_NAMES)
    monkeypatch.setattr(virtual, "emulate", lambda plan, archive, cfg, seed: (rows_to_table(good), []))
    monkeypatch.setattr(fem.output.io, "atomic_write_json", _fail(errno.ENOSPC))
    plan = write_plan(tmp_path / "plan.csv", build_plan(["d1"], objects=["sphere"], repeats=1, poses="centre",
                                                        durability_cycles=None))
    rc = cli.main(["lab", "emulate", str(plan), "--designs", str(archive)])
    _one_line_error(capsys, rc, "no space left")
    assert not (tmp_path / "plan.log.parquet").exists()


# --- 5. default places under runs/ ----------------------------------------------------------------------------
def test_lab_commands_write_under_runs_by_default_and_the_archive_ignores_those_folders(tmp_path, monkeypatch,
                                                                                        capsys):
    _lab(monkeypatch)
    monkeypatch.chdir(tmp_path)
    _design(Path("runs") / "d1")
    assert cli.main(["lab", "plan", "d1", "--designs", "runs", "--objects", "sphere", "--repeats", "2",
                     "--poses", "centre", "--no-durability", "--plan-id", "r01/sphere"]) == 0
    plans = list(Path("runs", "plans").iterdir())
    assert [p.name for p in plans] == ["r01_sphere.csv"]  # a plan id with a round is still one file name
    assert read_plan(plans[0])[0]["plan_id"] == "r01/sphere"
    log = write_csv_log(tmp_path / "log.csv", [good_row(design_id="d1", repeat=str(r)) for r in range(2)])
    assert cli.main(["lab", "import", str(log), "--designs", "runs"]) == 0
    assert LogStore(Path("runs", "grasp_logs")).read().num_rows == 2
    assert cli.main(["lab", "report", "--store", "runs/grasp_logs", "--designs", "runs"]) == 0
    assert (tmp_path / "runs" / "lab_report" / "report.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.csv", "runs"]  # nothing in the current folder
    assert DesignArchive("runs").ids() == ["d1"]  # plans/, grasp_logs/, lab_report/ are not designs
    assert "runs/grasp_logs" in capsys.readouterr().out


def test_the_lab_help_states_the_default_places(capsys):
    parser = cli.build_parser()
    with pytest.raises(SystemExit):
        parser.parse_args(["lab", "import", "--help"])
    assert "runs/grasp_logs" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        parser.parse_args(["lab", "report", "--help"])
    assert "runs/lab_report" in capsys.readouterr().out


def _surrogate(monkeypatch):
    monkeypatch.setattr(cli, "COMMAND_MODULES", ("loop.commands.surrogate",))


def test_the_surrogate_registry_defaults_to_runs_and_still_finds_an_old_one(tmp_path, monkeypatch, capsys):
    _surrogate(monkeypatch)
    monkeypatch.chdir(tmp_path)
    assert cli.main(["surrogate", "evaluate"]) == 2
    assert "runs/surrogates" in capsys.readouterr().err
    Path("surrogates").mkdir()  # the default of earlier versions
    cli.main(["surrogate", "evaluate"])
    err = capsys.readouterr().err
    assert "using ./surrogates" in err and "runs/surrogates" in err


# --- 6. --json is always valid JSON -----------------------------------------------------------------------------
def _strict(text: str):
    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


@pytest.mark.parametrize("command", ["evaluate", "predict"])
def test_surrogate_json_output_is_valid_json_with_non_finite_numbers(tmp_path, monkeypatch, capsys, command):
    import surrogate.predict
    import surrogate.workflow

    _surrogate(monkeypatch)
    out = {"version": "v1", "metrics": {"all": {"r2": float("nan"), "rmse_N": float("inf")}}, "dataset": {}}
    monkeypatch.setattr(surrogate.workflow, "evaluate", lambda *a, **k: out)
    monkeypatch.setattr(surrogate.predict, "predict_designs", lambda *a, **k: out)
    argv = ["surrogate", command, "--registry", str(tmp_path), "--json"]
    assert cli.main(argv + ([str(tmp_path)] if command == "predict" else [])) == 0
    data = _strict(capsys.readouterr().out)
    assert data["metrics"]["all"] == {"r2": None, "rmse_N": None}


# --- the same classes in the virtual lab's config -----------------------------------------------------------------
@pytest.mark.parametrize(("content", "needle"), [
    (b"[virtual_lab]\nfriction_coefficient = 0.4 # \xff\n", "UTF-8"),
    (b"virtual_lab = 3\n", "must be a table"),
    (b"[virtual_lab]\nstiffness_scale = 1e300\n", "absurdly large"),
    (b"[virtual_lab]\nmax_contact_nodes = 100000000\n", "max_contact_nodes"),
    (b"[virtual_lab]\nrig_id = \"rig one\"\n", "rig_id"),
])
def test_a_bad_virtual_lab_config_is_one_line(tmp_path, monkeypatch, capsys, content, needle):
    _lab(monkeypatch)
    (tmp_path / "lab.toml").write_bytes(content)
    plan = write_plan(tmp_path / "plan.csv", build_plan(["d1"], objects=["sphere"], repeats=1, poses="centre",
                                                        durability_cycles=None))
    _design(tmp_path / "runs" / "d1")
    rc = cli.main(["lab", "emulate", str(plan), "--designs", str(tmp_path / "runs"), "--config",
                   str(tmp_path / "lab.toml")])
    _one_line_error(capsys, rc, needle)
    assert not (tmp_path / "plan.log.parquet").exists()


@pytest.mark.parametrize(("option", "value"), [("--repeats", "5000"), ("--start-cycle", "1000000000000"),
                                               ("--durability-cycles", "1000000000000")])
def test_absurd_plan_sizes_are_refused_at_once(tmp_path, monkeypatch, capsys, option, value):
    """(5000 repeats of one pose stay small here; at the default 3 objects x 41 poses, 10^8 repeats would
    take the machine's memory.)"""
    _lab(monkeypatch)
    rc = cli.main(["lab", "plan", "d1", "--objects", "sphere", "--poses", "centre", option, value,
                   "--out", str(tmp_path / "p.csv")])
    _one_line_error(capsys, rc, option)
    assert not (tmp_path / "p.csv").exists()
