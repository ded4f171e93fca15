"""The grasp-log schema ``gripforge.grasplog/1``: one row per grasp.

Columns, in stored order (defined once, in :mod:`surrogate.schema`, which both the lab and the surrogate
read; ``datasets/README.md`` is the user-facing description)::

    design_id     str    design id = run-folder name in the design archive: letters, digits and . _ -
                         (:func:`surrogate.schema.design_id_problem`; never a path)
    object        str    sphere | cube | coin (docs/method.md, section 14)
    dx_mm, dy_mm  float  end-effector offset from the grasp centre (mm), |d| <= 50
    tx_deg, ty_deg float end-effector rotation about x, y (deg), |t| <= 90
    repeat        int    repeat index at this pose, >= 0
    cycle         int    the gripper's grasp-cycle count at this grasp, >= 0
    vacuum_kPa    float  gauge vacuum at the gripper, -101.325 <= v <= -0.1 (-74 at the paper's rig)
    force_N       float  retention force, 0 <= F <= 500
    failed        bool   the grasp did not hold the object
    failure_mode  str    '' | slip | no_contact | torn | leak | another lower-case word
    rig_id        str    the rig or lab backend
    timestamp     str    ISO-8601 with a time zone, stored in UTC as ``YYYY-MM-DDTHH:MM:SS[.ffffff]Z``
    plan_id       str    the test plan the grasp belongs to

A row's identity (duplicates are rejected) is :data:`KEY_COLUMNS`:
``(plan_id, design_id, object, dx_mm, dy_mm, tx_deg, ty_deg, repeat, cycle)``.
The centre pose occurs twice in the paper's protocol (poses 0 and 25) with the
same repeats, so ``cycle`` is part of the key.

Parquet is the stored form (:data:`ARROW_SCHEMA`, non-nullable columns, the
schema name in the file metadata); CSV with a header row is accepted on import.
:func:`validate_rows` checks every row and returns the good rows (normalised
Python values) and the bad ones with one reason each.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from fem.grasp.objects import OBJECT_DIMENSIONS
from loop.errors import LoopError
from surrogate.schema import (
    ARROW_SCHEMA,
    COLUMN_NAMES,
    COLUMNS,
    DESIGN_ID_RULE,
    KEY_COLUMNS,
    SCHEMA_NAME,
    Column,
    design_id_problem,
)

__all__ = ["ARROW_SCHEMA", "COLUMNS", "DESIGN_ID_RULE", "FAILURE_MODES", "KEY_COLUMNS", "OBJECTS", "SCHEMA_NAME",
           "BadRow", "Column", "column_problem", "format_timestamp", "read_log_file", "row_key", "rows_to_table",
           "table_bytes", "validate_rows", "write_log"]

#: The paper's test objects (docs/method.md, section 14), dimensions in mm.
OBJECTS: dict[str, dict[str, float]] = OBJECT_DIMENSIONS
#: Failure modes with a fixed meaning; any other lower-case word is accepted as a rig's own mode.
FAILURE_MODES = ("", "slip", "no_contact", "torn", "leak")


#: Ranges (inclusive) and the hint given when a value falls outside.
LIMITS: dict[str, tuple[float, float, str]] = {
    "dx_mm": (-50.0, 50.0, "offsets are in mm and at most the gripper's half-width (50 mm)"),
    "dy_mm": (-50.0, 50.0, "offsets are in mm and at most the gripper's half-width (50 mm)"),
    "tx_deg": (-90.0, 90.0, "rotations are in degrees, at most 90"),
    "ty_deg": (-90.0, 90.0, "rotations are in degrees, at most 90"),
    "vacuum_kPa": (-101.325, -0.1, "give the gauge vacuum in kPa, negative (-74 at the paper's rig); "
                                   "below -101.3 is probably Pa, above -0.1 probably MPa"),
    "force_N": (0.0, 500.0, "give the retention force in newtons, >= 0 (above 500 is probably mN or gram-force)"),
    "repeat": (0, 10**6, "repeat indices count from 0"),
    "cycle": (0, 10**8, "the cycle count of a fresh gripper is 0"),
}
#: Plan and rig ids (labels, not file names: a plan id may hold the campaign round, ``r03/sphere``).
ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._:/-]*")
_MODE = re.compile(r"[a-z][a-z0-9_]*")
_TRUE = {"true", "1", "yes", "y", "t"}
_FALSE = {"false", "0", "no", "n", "f"}


class _BadValueError(ValueError):
    """A value that does not fit its column."""


@dataclass(frozen=True)
class BadRow:
    """A rejected row: where it came from, its raw values and why."""

    source: str
    line: int
    values: dict[str, Any]
    reason: str


# --- values -----------------------------------------------------------------------------
def format_timestamp(dt: datetime) -> str:
    """``YYYY-MM-DDTHH:MM:SS[.ffffff]Z`` of an aware datetime, in UTC."""
    dt = dt.astimezone(UTC)
    text = dt.strftime("%Y-%m-%dT%H:%M:%S")
    return text + (f".{dt.microsecond:06d}" if dt.microsecond else "") + "Z"


def _parse_timestamp(value: Any) -> str:
    if isinstance(value, datetime):
        dt = value
    elif isinstance(value, str):
        try:
            dt = datetime.fromisoformat(value.strip())
        except ValueError:
            raise _BadValueError(f"{value!r} is not ISO-8601; write e.g. 2024-05-01T12:00:00Z") from None
    else:
        raise _BadValueError(f"{value!r} is not a time stamp; write ISO-8601 UTC, e.g. 2024-05-01T12:00:00Z")
    if dt.tzinfo is None or dt.utcoffset() is None:
        raise _BadValueError(f"{value!s} has no time zone; give UTC with a trailing Z (or an offset)")
    return format_timestamp(dt)


def _parse_float(value: Any) -> float:
    if isinstance(value, bool) or value is None:
        raise _BadValueError(f"{value!r} is not a number")
    try:
        out = float(value.strip()) if isinstance(value, str) else float(value)
    except (TypeError, ValueError):
        raise _BadValueError(f"{value!r} is not a number") from None
    if not math.isfinite(out):
        raise _BadValueError(f"{value!r} is not finite")
    return out


def _parse_int(value: Any) -> int:
    if isinstance(value, bool):
        raise _BadValueError(f"{value!r} is not an integer")
    if isinstance(value, int):
        return int(value)
    out = _parse_float(value)
    if out != int(out):
        raise _BadValueError(f"{value!r} is not an integer")
    return int(out)


def _parse_bool(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in _TRUE | _FALSE:
        return value.strip().lower() in _TRUE
    raise _BadValueError(f"{value!r} is not a boolean; write true or false")


def _parse_value(col: Column, value: Any) -> Any:
    if value is None:
        raise _BadValueError("missing value")
    kind = col.kind
    if kind == "float":
        out: Any = _parse_float(value)
    elif kind == "int":
        out = _parse_int(value)
    elif kind == "bool":
        return _parse_bool(value)
    elif kind == "timestamp":
        return _parse_timestamp(value)
    else:
        if not isinstance(value, str):
            raise _BadValueError(f"{value!r} is not text")
        out = value.strip()
        if kind == "object":
            if out not in OBJECTS:
                raise _BadValueError(f"{out!r} is not a test object; use one of {sorted(OBJECTS)}")
        elif kind == "design":
            problem = design_id_problem(out)
            if problem is not None:
                raise _BadValueError(problem)
        elif kind == "mode":
            if out and not _MODE.fullmatch(out):
                raise _BadValueError(f"{out!r} is not a failure mode; use '' or one of {list(FAILURE_MODES[1:])} "
                           "(or another lower-case word)")
        elif not ID_PATTERN.fullmatch(out):
            raise _BadValueError(f"{out!r} is not an id; use letters, digits and . _ : / - (no spaces, not empty)")
        return out
    if col.name in LIMITS:
        lo, hi, hint = LIMITS[col.name]
        if not lo <= out <= hi:
            raise _BadValueError(f"{out!r} is outside [{lo:g}, {hi:g}]: {hint}")
    return out


def parse_row(raw: Mapping[str, Any]) -> dict[str, Any]:
    """One row's normalised values; raises ``ValueError`` naming every bad field."""
    out: dict[str, Any] = {}
    problems = []
    for col in COLUMNS:
        try:
            out[col.name] = _parse_value(col, raw.get(col.name))
        except _BadValueError as exc:
            problems.append(f"{col.name}: {exc}")
    if not problems and out["failure_mode"] and not out["failed"]:
        problems.append(f"failure_mode: {out['failure_mode']!r} given for a grasp with failed = false; "
                        "clear the mode or set failed = true")
    if problems:
        raise ValueError("; ".join(problems))
    return out


def row_key(row: Mapping[str, Any]) -> tuple:
    """The identity of a (normalised) row: :data:`KEY_COLUMNS`, floats rounded to 1e-6."""
    return tuple(round(row[k], 6) if isinstance(row[k], float) else row[k] for k in KEY_COLUMNS)


def column_problem(columns: Sequence[str]) -> str:
    """Why a file with these columns is not a grasp log ('' when its columns are the schema's)."""
    missing = [c for c in COLUMN_NAMES if c not in columns]
    unknown = [c for c in columns if c not in COLUMN_NAMES]
    if missing:
        return f"column(s) {missing} missing from the file; the schema needs {list(COLUMN_NAMES)}"
    if unknown:
        return f"unknown column(s) {unknown} in the file; remove or rename them (schema {SCHEMA_NAME})"
    return ""


def validate_rows(rows: Sequence[Mapping[str, Any]], columns: Sequence[str], source: str = "",
                  first_line: int = 1, known_designs: Iterable[str] | None = None,
                  stored_keys: set | None = None) -> tuple[list[dict[str, Any]], list[BadRow]]:
    """Check every row against the schema.

    Parameters
    ----------
    rows : sequence of mapping
        Raw rows (str values from CSV, or Python values from Parquet).
    columns : sequence of str
        The file's columns: a missing or unknown column rejects every row.
    source : str
        The file's name, for the reasons.
    first_line : int
        Line (CSV, header = 1) or row number of the first row.
    known_designs : iterable of str, optional
        Design ids of the archive; None skips the check.
    stored_keys : set, optional
        :func:`row_key` of the rows already stored (duplicates are rejected).

    Returns
    -------
    good : list of dict
        Normalised rows, in file order.
    bad : list of BadRow
        Rejected rows with one reason each (several problems joined by ``;``).
    """
    file_reason = column_problem(columns)
    designs = None if known_designs is None else set(known_designs)
    seen: dict[tuple, int] = {}
    good: list[dict[str, Any]] = []
    bad: list[BadRow] = []
    for i, raw in enumerate(rows):
        line = first_line + i
        raw_values = {k: raw.get(k) for k in columns}
        if file_reason:
            bad.append(BadRow(source, line, raw_values, file_reason))
            continue
        try:
            row = parse_row(raw)
        except ValueError as exc:
            bad.append(BadRow(source, line, raw_values, str(exc)))
            continue
        if designs is not None and row["design_id"] not in designs:
            bad.append(BadRow(source, line, raw_values, f"design_id: {row['design_id']!r} is not in the design "
                                                        "archive; add its run folder or fix the id"))
            continue
        key = row_key(row)
        if stored_keys is not None and key in stored_keys:
            bad.append(BadRow(source, line, raw_values, "duplicate: the store already holds this grasp "
                                                        f"(same {', '.join(KEY_COLUMNS)})"))
            continue
        if key in seen:
            bad.append(BadRow(source, line, raw_values, f"duplicate of line {seen[key]} (same "
                                                        f"{', '.join(KEY_COLUMNS)})"))
            continue
        seen[key] = line
        good.append(row)
    return good, bad


# --- tables and files ---------------------------------------------------------------------
def rows_to_table(rows: Sequence[Mapping[str, Any]], metadata: Mapping[str, str] | None = None) -> pa.Table:
    """A table in :data:`ARROW_SCHEMA` from normalised rows."""
    schema = ARROW_SCHEMA
    if metadata:
        schema = schema.with_metadata({**schema.metadata, **{k.encode(): v.encode() for k, v in metadata.items()}})
    arrays = [pa.array([r[c.name] for r in rows], type=c.arrow) for c in COLUMNS]
    return pa.Table.from_arrays(arrays, schema=schema)


def table_bytes(table: pa.Table, fmt: str = "parquet") -> bytes:
    """Serialise a table as Parquet (zstd) or CSV bytes."""
    if fmt == "csv":
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(table.column_names)
        for row in table.to_pylist():
            writer.writerow([repr(v) if isinstance(v, float) else str(v).lower() if isinstance(v, bool) else v
                             for v in row.values()])
        return buf.getvalue().encode("utf-8")
    sink = io.BytesIO()
    pq.write_table(table, sink, compression="zstd")
    return sink.getvalue()


def write_log(path: str | Path, table: pa.Table) -> Path:
    """Write a log atomically: CSV when the name ends in ``.csv``, Parquet otherwise."""
    from fem.output.io import atomic_write_bytes

    path = Path(path)
    fmt = "csv" if path.suffix.lower() == ".csv" else "parquet"
    return atomic_write_bytes(path, table_bytes(table, fmt))


def read_log_file(path: str | Path) -> tuple[list[dict[str, Any]], list[str], int]:
    """Raw rows, column names and the number of the first row of a CSV or Parquet log.

    CSV rows are numbered by file line (the header is line 1, so rows start at
    2); Parquet rows from 1. Raises :class:`LoopError` for a file that cannot
    be read at all.
    """
    path = Path(path)
    if not path.is_file():
        raise LoopError(f"log {path}: no such file; give a grasp log (.parquet or .csv)")
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".parquet", ".pq", ".jsonl", ".ndjson"):
        raise LoopError(f"log {path}: unknown format {suffix!r}; give .parquet, .csv or .jsonl")
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise LoopError(f"log {path}: cannot read it ({exc.strerror or exc})") from None
    if size == 0:
        if suffix in (".jsonl", ".ndjson"):
            raise LoopError(f"log {path}: empty file (0 bytes), no grasp rows; a JSON-lines log has one object "
                            "per grasp (datasets/README.md)")
        raise LoopError(f"log {path}: empty file (0 bytes), no header row; a log starts with the header "
                        f"{','.join(COLUMN_NAMES)} (datasets/README.md)")
    if suffix == ".csv":
        try:
            text = path.read_text(encoding="utf-8-sig")
        except (OSError, UnicodeDecodeError) as exc:
            raise LoopError(f"log {path}: cannot read it as UTF-8 CSV ({exc})") from None
        if not text.strip():
            raise LoopError(f"log {path}: holds only white space, no header row; a CSV log starts with the "
                            f"header {','.join(COLUMN_NAMES)}")
        try:
            reader = csv.DictReader(io.StringIO(text))
            columns = [c.strip() for c in (reader.fieldnames or [])]
            reader.fieldnames = columns
            rows = [dict(r) for r in reader]
        except csv.Error as exc:
            raise LoopError(f"log {path}: not a readable CSV file ({exc})") from None
        for r in rows:
            r.pop(None, None)  # cells beyond the header: reported as a missing/unknown column mismatch
        return rows, columns, 2
    if suffix in (".parquet", ".pq"):
        try:
            table = pq.read_table(path)
            return table.to_pylist(), list(table.column_names), 1
        except (OSError, pa.ArrowException) as exc:
            raise LoopError(f"log {path}: not a readable Parquet file ({exc})") from None
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise LoopError(f"log {path}: cannot read it as UTF-8 JSON lines ({exc})") from None
    rows = []
    for n, line in enumerate(lines, start=1):
        if line.strip():
            try:
                row = json.loads(line)
            except json.JSONDecodeError as exc:
                raise LoopError(f"log {path}: line {n} is not JSON ({exc.msg})") from None
            if not isinstance(row, dict):
                raise LoopError(f"log {path}: line {n} is not a JSON object of the log's columns")
            rows.append(row)
    if not rows:
        raise LoopError(f"log {path}: holds no JSON line; a JSON-lines log has one object per grasp")
    columns = list(dict.fromkeys(k for r in rows for k in r))
    return rows, columns, 1
