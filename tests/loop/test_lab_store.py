"""The log store: good rows kept and bad ones quarantined with reasons, crash safety, idempotent re-import."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from loop import cli
from loop.errors import LoopError
from loop.lab import store as store_module
from loop.lab.schema import COLUMN_NAMES, rows_to_table, validate_rows, write_log
from loop.lab.store import LogStore
from surrogate import schema as surrogate_schema
from tests.loop.lab_scenes import good_row, write_csv_log


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


MIXED = [
    good_row(repeat="0"),
    good_row(repeat="1", force_N="-2"),                # negative force
    good_row(repeat="2", vacuum_kPa="-74000"),         # Pa, not kPa
    good_row(repeat="3", object="pyramid"),            # unknown object
    good_row(repeat="4", design_id="ghost"),           # unknown design
    good_row(repeat="5", timestamp="noon"),            # not ISO-8601
    good_row(repeat="0"),                              # duplicate of line 2
    good_row(repeat="6", failure_mode="slip"),         # a mode for a grasp that held
    good_row(repeat="7", cycle="-3"),                  # negative cycle
    good_row(repeat="8", failed="true", failure_mode="slip", force_N="0"),
]
EXPECTED = {3: "force_N", 4: "vacuum_kPa", 5: "object", 6: "design_id", 7: "timestamp", 8: "duplicate",
            9: "failure_mode", 10: "cycle"}


def test_bad_rows_are_quarantined_with_their_reason_and_good_rows_kept(tmp_path):
    log = write_csv_log(tmp_path / "log.csv", MIXED)
    report = LogStore(tmp_path / "store").import_files([log], known_designs={"pinch"})
    assert report.added == 2 and report.quarantined == 8 and not report.ok
    stored = LogStore(tmp_path / "store").read().to_pylist()
    assert [r["repeat"] for r in stored] == [0, 8]
    with open(report.quarantine_file) as fh:
        q = list(csv.DictReader(fh))
    got = {int(r["line"]): r["reason"] for r in q}
    assert set(got) == set(EXPECTED)
    for line, field in EXPECTED.items():
        assert got[line].startswith(field), (line, got[line])
    assert all(r["source"] == "log.csv" for r in q)
    manifest = json.loads((tmp_path / "store" / "manifest.json").read_text())
    assert manifest["rows"] == 2 and len(manifest["parts"]) == 1 and len(manifest["quarantine"]) == 1
    assert "quarantined 8" in report.summary() and "log.csv: imported" in report.summary()


def test_reimporting_adds_nothing(tmp_path):
    rows = [good_row(repeat=str(r)) for r in range(4)]
    log = write_csv_log(tmp_path / "log.csv", rows)
    st = LogStore(tmp_path / "store")
    assert st.import_files([log]).added == 4
    before = _snapshot(tmp_path / "store")
    again = st.import_files([log])
    assert again.added == 0 and again.files[0].status == "already imported"
    assert _snapshot(tmp_path / "store") == before
    copy = write_csv_log(tmp_path / "copy.csv", rows[::-1])  # same rows, other bytes: every row is a duplicate
    third = st.import_files([copy])
    assert third.added == 0 and third.quarantined == 4
    assert st.read().num_rows == 4
    # a log given twice in one call counts once
    fresh = LogStore(tmp_path / "fresh")
    assert fresh.import_files([log, log]).added == 4 and fresh.read().num_rows == 4


@pytest.mark.parametrize("where", ["_write_part", "table_bytes"])
def test_a_crash_mid_import_leaves_the_store_as_it_was(tmp_path, monkeypatch, where):
    st = LogStore(tmp_path / "store")
    st.import_files([write_csv_log(tmp_path / "first.csv", [good_row(repeat="0")])])
    before = _snapshot(tmp_path / "store")

    def crash(*args, **kwargs):
        raise RuntimeError("power cut")

    monkeypatch.setattr(store_module, where, crash)
    second = write_csv_log(tmp_path / "second.csv",
                           [good_row(repeat=str(r)) for r in range(1, 6)] + [good_row(object="x")])
    with pytest.raises(RuntimeError, match="power cut"):
        st.import_files([second])
    assert _snapshot(tmp_path / "store") == before  # no part, no quarantine, no temp file, lock released
    assert st.read().num_rows == 1
    monkeypatch.undo()
    report = st.import_files([second])  # the interrupted import can simply be rerun
    assert report.added == 5 and report.quarantined == 1 and st.read().num_rows == 6


def test_a_crash_inside_the_atomic_write_leaves_no_part(tmp_path, monkeypatch):
    import fem.output.io

    st = LogStore(tmp_path / "store")
    real_replace = fem.output.io.os.replace

    def replace(src, dst):
        if str(dst).endswith(".parquet"):
            raise OSError("disk full")
        return real_replace(src, dst)

    monkeypatch.setattr(fem.output.io.os, "replace", replace)
    with pytest.raises(LoopError, match="disk full"):  # a failed write is one line, not a traceback
        st.import_files([write_csv_log(tmp_path / "log.csv", [good_row()])])
    assert st.parts() == [] and st.read().num_rows == 0
    assert not list((tmp_path / "store").rglob("*.tmp"))


def test_parquet_and_jsonl_logs_import_and_the_store_is_locked_while_importing(tmp_path):
    good, _ = validate_rows([good_row(repeat=str(r)) for r in range(3)], COLUMN_NAMES)
    pq_log = write_log(tmp_path / "log.parquet", rows_to_table(good))
    jl = tmp_path / "log.jsonl"
    jl.write_text("".join(json.dumps({**good_row(), "repeat": 9}) + "\n" for _ in range(1)))
    st = LogStore(tmp_path / "store")
    report = st.import_files([pq_log, jl])
    assert report.added == 4 and report.ok
    (tmp_path / "store" / ".lock").write_text("1")
    with pytest.raises(LoopError, match="locked"):
        st.import_files([pq_log])
    with pytest.raises(LoopError, match="do not exist"):
        LogStore(tmp_path / "other").import_files([tmp_path / "nope.csv"])


def test_the_surrogate_reads_the_store(tmp_path):
    st = LogStore(tmp_path / "store")
    st.import_files([write_csv_log(tmp_path / "log.csv", [good_row(repeat=str(r)) for r in range(3)])])
    rows = surrogate_schema.read_log_store([tmp_path / "store"])
    assert len(rows) == 3


def test_cli_import_exit_code_and_summary(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cli, "COMMAND_MODULES", ("loop.commands.lab",))
    good = write_csv_log(tmp_path / "good.csv", [good_row()])
    bad = write_csv_log(tmp_path / "bad.csv", [good_row(force_N="oops")])
    store = str(tmp_path / "store")
    assert cli.main(["lab", "import", str(good), "--store", store]) == 0
    assert "added 1 row(s)" in capsys.readouterr().out
    assert cli.main(["lab", "import", str(bad), "--store", store]) == 1
    assert "force_N" in capsys.readouterr().out
    assert cli.main(["lab", "import", str(tmp_path / "missing.csv"), "--store", store]) == 2
    assert "do not exist" in capsys.readouterr().err


def test_the_example_log_is_valid(tmp_path):
    from tests.loop.lab_scenes import ROOT

    report = LogStore(tmp_path / "store").import_files([ROOT / "datasets" / "examples" / "grasp_log_example.csv"])
    assert report.ok and report.added == 6
    stamps = LogStore(tmp_path / "store").read().column("timestamp").to_pylist()
    assert stamps[-1] == "2024-03-06T13:21:00Z"  # converted to UTC
