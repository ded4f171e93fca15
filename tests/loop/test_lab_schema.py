"""The grasp-log schema: column names and types, normalisation, each kind of bad row, file round trips."""

from __future__ import annotations

import pyarrow as pa
import pytest

from loop.errors import LoopError
from loop.lab.schema import (
    ARROW_SCHEMA,
    COLUMN_NAMES,
    KEY_COLUMNS,
    OBJECTS,
    read_log_file,
    row_key,
    rows_to_table,
    validate_rows,
    write_log,
)
from surrogate import schema as surrogate_schema
from tests.loop.lab_scenes import good_row

NAMES = ("design_id", "object", "dx_mm", "dy_mm", "tx_deg", "ty_deg", "repeat", "cycle", "vacuum_kPa", "force_N",
         "failed", "failure_mode", "rig_id", "timestamp", "plan_id")


def test_columns_are_the_shared_names_in_order_with_their_types():
    assert COLUMN_NAMES == NAMES
    types = {f.name: f.type for f in ARROW_SCHEMA}
    assert types["repeat"] == pa.int64() and types["cycle"] == pa.int64()
    assert types["force_N"] == pa.float64() and types["failed"] == pa.bool_()
    assert all(not f.nullable for f in ARROW_SCHEMA)
    assert ARROW_SCHEMA.metadata[b"schema"] == b"gripforge.grasplog/1"
    assert set(OBJECTS) == {"sphere", "cube", "coin"} and OBJECTS["coin"]["radius_mm"] == 28.65
    assert KEY_COLUMNS[-1] == "cycle"  # the centre pose is tested twice: the cycle keeps the rows apart


def test_the_surrogate_reads_the_same_columns():
    assert tuple(surrogate_schema.LOG_COLUMNS) == NAMES


def test_a_good_row_is_normalised():
    good, bad = validate_rows([good_row(timestamp="2024-05-01T14:00:00+02:00", failed="0", repeat="3.0")],
                              NAMES)
    assert bad == []
    row = good[0]
    assert row["timestamp"] == "2024-05-01T12:00:00Z"
    assert row["failed"] is False and row["repeat"] == 3 and isinstance(row["repeat"], int)
    assert row["dy_mm"] == 2.5 and row["vacuum_kPa"] == -74.0


BAD = [
    ({"object": "banana"}, "object"),
    ({"force_N": "-0.1"}, "force_N"),
    ({"force_N": "nan"}, "force_N"),
    ({"force_N": "1250"}, "force_N"),  # mN given as N
    ({"vacuum_kPa": "-74000"}, "vacuum_kPa"),  # Pa given as kPa
    ({"vacuum_kPa": "-0.074"}, "vacuum_kPa"),  # MPa given as kPa
    ({"vacuum_kPa": "50"}, "vacuum_kPa"),  # not a vacuum
    ({"dx_mm": "0.01", "dy_mm": "75"}, "dy_mm"),
    ({"tx_deg": "120"}, "tx_deg"),
    ({"repeat": "-1"}, "repeat"),
    ({"cycle": "2.5"}, "cycle"),
    ({"failed": "maybe"}, "failed"),
    ({"failure_mode": "slip"}, "failure_mode"),  # a mode for a grasp that held
    ({"failed": "true", "failure_mode": "Bad Mode"}, "failure_mode"),
    ({"timestamp": "yesterday"}, "timestamp"),
    ({"timestamp": "2024-05-01T12:00:00"}, "timestamp"),  # no time zone
    ({"timestamp": "2024-05-01T12:00:00+02:00"}, None),  # converted, fine
    ({"design_id": "my design"}, "design_id"),
    ({"plan_id": ""}, "plan_id"),
    ({"rig_id": None}, "rig_id"),
]


@pytest.mark.parametrize(("change", "field"), BAD)
def test_each_kind_of_bad_row_is_rejected_with_its_reason(change, field):
    rows = [good_row(), good_row(**{"repeat": "4", **change})]
    good, bad = validate_rows(rows, NAMES, "log.csv", first_line=2)
    if field is None:
        assert len(good) == 2 and not bad
        return
    assert len(good) == 1 and good[0]["repeat"] == 3  # the good row is kept
    assert len(bad) == 1 and bad[0].line == 3 and bad[0].source == "log.csv"
    assert bad[0].reason.startswith(f"{field}:"), bad[0].reason


def test_unknown_designs_duplicates_and_column_mismatches():
    rows = [good_row(), good_row(), good_row(design_id="ghost", repeat="5"), good_row(repeat="6")]
    stored = {row_key(validate_rows([good_row(repeat="6")], NAMES)[0][0])}
    good, bad = validate_rows(rows, NAMES, known_designs={"pinch"}, stored_keys=stored)
    assert len(good) == 1
    reasons = [b.reason for b in bad]
    assert reasons[0].startswith("duplicate of line 1")
    assert reasons[1].startswith("design_id: 'ghost' is not in the design archive")
    assert reasons[2].startswith("duplicate: the store already holds")
    _, bad = validate_rows([good_row()], NAMES[:-1])
    assert "missing from the file" in bad[0].reason and "plan_id" in bad[0].reason
    _, bad = validate_rows([{**good_row(), "notes": "x"}], (*NAMES, "notes"))
    assert "unknown column(s) ['notes']" in bad[0].reason


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_a_log_round_trips_through_its_file(tmp_path, suffix):
    good, _ = validate_rows([good_row(repeat=str(r), force_N=str(0.1 * r)) for r in range(5)], NAMES)
    path = write_log(tmp_path / f"log{suffix}", rows_to_table(good))
    raw, columns, first = read_log_file(path)
    again, bad = validate_rows(raw, columns, first_line=first)
    assert not bad and again == good
    assert first == (2 if suffix == ".csv" else 1)


def test_unreadable_files_are_user_errors(tmp_path):
    with pytest.raises(LoopError, match="no such file"):
        read_log_file(tmp_path / "missing.csv")
    (tmp_path / "x.parquet").write_bytes(b"not parquet")
    with pytest.raises(LoopError, match="not a readable Parquet file"):
        read_log_file(tmp_path / "x.parquet")
    (tmp_path / "x.xlsx").write_bytes(b"")
    with pytest.raises(LoopError, match="unknown format"):
        read_log_file(tmp_path / "x.xlsx")
