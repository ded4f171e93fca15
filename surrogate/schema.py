"""The grasp-log schema, as the surrogate reads it, and the reader of a log store.

One row per grasp. The columns are defined here, once (:data:`COLUMNS`); the lab
(``loop.lab.schema``) validates, writes and imports logs with them, and the
reader below checks every file it reads against them. A log store is a folder; every
``*.parquet`` file under it (recursively; hidden names, such as temporary files
of an interrupted write, are skipped) holds rows.

Columns (:data:`LOG_COLUMNS`)::

    design_id     str    run-folder name of the design in the archive
    object        str    one of OBJECTS: sphere, cube, coin
    dx_mm, dy_mm  float  grasp offset from the object's centre (mm)
    tx_deg, ty_deg float tilt of the gripper about x and y (degrees)
    repeat        int    repeat index at this pose
    cycle         int    the gripper's grasp-cycle count (>= 0)
    vacuum_kPa    float  gauge vacuum, negative
    force_N       float  retention force (N, >= 0)
    failed        bool   the grasp failed
    failure_mode  str    why (empty or null when it did not)
    rig_id        str    rig or virtual-lab backend
    timestamp     str    ISO 8601 time of the grasp (a timestamp type is accepted)
    plan_id       str    the test plan; its prefix names the campaign round

An optional column ``round`` (int or str) names the campaign round
explicitly; without it the round is the prefix of ``plan_id`` up to the first
of :data:`ROUND_SEPARATORS` (``"r03/sphere-grid"`` -> ``"r03"``).
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from surrogate.errors import SurrogateError
from surrogate.names import OBJECTS  # the rig's 18.5 mm sphere, 18.5 mm cube, 28.65 mm coin

__all__ = ["ARROW_SCHEMA", "COLUMNS", "COLUMN_NAMES", "Column", "DESIGN_ID_RULE", "KEY_COLUMNS", "LOG_COLUMNS",
           "LogRows", "OBJECTS", "ROUND_SEPARATORS", "SCHEMA_NAME", "campaign_round", "check_design_id",
           "design_id_problem", "read_log_store", "rows_from_table"]

#: The schema's name, stored in every Parquet file's metadata.
SCHEMA_NAME = "gripforge.grasplog/1"


@dataclass(frozen=True)
class Column:
    """One column: name, Python kind, Arrow type and meaning."""

    name: str
    kind: str
    arrow: pa.DataType
    description: str


#: The columns, in stored order: the one definition the lab (writing, importing) and the surrogate
#: (reading) share.
COLUMNS: tuple[Column, ...] = (
    Column("design_id", "design", pa.string(), "run-folder name of the design in the archive"),
    Column("object", "object", pa.string(), "sphere | cube | coin"),
    Column("dx_mm", "float", pa.float64(), "end-effector offset along x from the grasp centre (mm)"),
    Column("dy_mm", "float", pa.float64(), "end-effector offset along y from the grasp centre (mm)"),
    Column("tx_deg", "float", pa.float64(), "end-effector rotation about x (deg)"),
    Column("ty_deg", "float", pa.float64(), "end-effector rotation about y (deg)"),
    Column("repeat", "int", pa.int64(), "repeat index at this pose (>= 0)"),
    Column("cycle", "int", pa.int64(), "the gripper's grasp-cycle count at this grasp (>= 0)"),
    Column("vacuum_kPa", "float", pa.float64(), "gauge vacuum at the gripper (kPa, negative)"),
    Column("force_N", "float", pa.float64(), "retention force: largest vertical force held (N)"),
    Column("failed", "bool", pa.bool_(), "the grasp did not hold the object"),
    Column("failure_mode", "mode", pa.string(), "'' | slip | no_contact | torn | leak | other"),
    Column("rig_id", "id", pa.string(), "rig or lab backend"),
    Column("timestamp", "timestamp", pa.string(), "ISO-8601 UTC time of the grasp"),
    Column("plan_id", "id", pa.string(), "the test plan"),
)
COLUMN_NAMES: tuple[str, ...] = tuple(c.name for c in COLUMNS)
KEY_COLUMNS = ("plan_id", "design_id", "object", "dx_mm", "dy_mm", "tx_deg", "ty_deg", "repeat", "cycle")
ARROW_SCHEMA = pa.schema([pa.field(c.name, c.arrow, nullable=False) for c in COLUMNS],
                         metadata={"schema": SCHEMA_NAME})

#: Column name -> storage kind (``str``, ``float``, ``int``, ``bool``), in order: what the reader checks.
LOG_COLUMNS: dict[str, str] = {c.name: c.kind if c.kind in ("float", "int", "bool") else "str" for c in COLUMNS}
#: Characters that end the campaign-round prefix of a ``plan_id``.
ROUND_SEPARATORS = "/:-"
#: Columns that may hold nulls (read as the empty string).
NULLABLE = frozenset({"failure_mode"})

_ROUND_SPLIT = re.compile("[" + re.escape(ROUND_SEPARATORS) + "]")

#: What a design id is, as the error messages say it.
DESIGN_ID_RULE = ("a design id is the name of its run folder, never a path: letters, digits and . _ - "
                  "(starting with a letter or digit, at most 128 characters)")
_DESIGN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def design_id_problem(design_id: object) -> str | None:
    """Why ``design_id`` is not a design id, or None when it is one.

    A design id names a run folder inside a design archive (``archive / design_id``), so it is a
    single portable file name: letters, digits, ``.``, ``_`` and ``-``, starting with a letter or
    digit (so never ``.`` or ``..``), at most 128 characters. Path separators (``/``, ``\\``), drive
    colons (``:``), spaces and anything else are refused: an id that is a path could reach a folder
    outside the archive. This is the one rule; every command that takes or reads a design id
    (``lab plan``, ``emulate``, ``import``, ``report``, ``respond``, the surrogate's dataset) applies it.
    """
    if not isinstance(design_id, str):
        return f"{design_id!r} is not text; {DESIGN_ID_RULE}"
    if not _DESIGN_ID.fullmatch(design_id):
        return f"{design_id!r} is not a design id; {DESIGN_ID_RULE}"
    return None


def check_design_id(design_id: object, where: str = "design_id",
                    error: type[Exception] = SurrogateError) -> str:
    """Return ``design_id`` when it is a design id (:func:`design_id_problem`), else raise ``error``.

    Parameters
    ----------
    design_id : object
        The id to check.
    where : str
        What holds it, for the message (an option, a file and row).
    error : exception type
        What to raise (the calling layer's user error: :class:`SurrogateError` here,
        :class:`loop.errors.LoopError` in the lab).
    """
    problem = design_id_problem(design_id)
    if problem is not None:
        raise error(f"{where}: {problem}")
    return design_id  # type: ignore[return-value]


def campaign_round(plan_id: str) -> str:
    """The campaign round a plan belongs to: the prefix of ``plan_id`` before the first separator."""
    return _ROUND_SPLIT.split(plan_id, maxsplit=1)[0]


@dataclass(frozen=True, eq=False)
class LogRows:
    """Grasp rows from one or more log files, one numpy array per column.

    Attributes
    ----------
    columns : dict of str to ndarray
        Every column of :data:`LOG_COLUMNS` (str columns as numpy unicode
        arrays, ``float64``, ``int64``, ``bool``), plus ``round`` (str) and
        ``source`` (str: the first 16 hex digits of the SHA-256 of the file
        the row came from).
    files : list of dict
        ``{"path", "sha256", "rows"}`` per file read, in reading order.
    """

    columns: dict[str, np.ndarray]
    files: list[dict]

    def __len__(self) -> int:
        return int(self.columns["design_id"].shape[0])


def _kind_ok(kind: str, typ: pa.DataType) -> bool:
    if pa.types.is_dictionary(typ):
        typ = typ.value_type
    if kind == "str":
        return pa.types.is_string(typ) or pa.types.is_large_string(typ)
    if kind == "float":
        return pa.types.is_floating(typ) or pa.types.is_integer(typ)
    if kind == "int":
        return pa.types.is_integer(typ)
    return pa.types.is_boolean(typ)


def _to_numpy(kind: str, col: pa.ChunkedArray) -> np.ndarray:
    if pa.types.is_dictionary(col.type):
        col = col.cast(col.type.value_type)
    if kind == "str":
        col = col.fill_null("")
        return np.asarray(col.to_pylist(), dtype=str) if len(col) else np.zeros(0, dtype="<U1")
    if kind == "float":
        return np.asarray(col.cast(pa.float64()).to_numpy(zero_copy_only=False), dtype=np.float64)
    if kind == "int":
        return np.asarray(col.cast(pa.int64()).to_numpy(zero_copy_only=False), dtype=np.int64)
    return np.asarray(col.to_numpy(zero_copy_only=False), dtype=bool)


def _check_values(cols: dict[str, np.ndarray], where: str) -> None:
    def bad(name: str, mask: np.ndarray, need: str) -> None:
        if mask.any():
            i = int(np.argmax(mask))
            raise SurrogateError(f"{where}: column {name!r} has {int(mask.sum())} bad value(s) "
                                 f"(first at row {i}: {cols[name][i]!r}); {need}")

    bad("object", ~np.isin(cols["object"], OBJECTS), f"objects must be one of {list(OBJECTS)}")
    ids = cols["design_id"]
    if ids.size:
        uniq, inverse = np.unique(ids, return_inverse=True)
        odd = np.array([design_id_problem(str(u)) is not None for u in uniq], dtype=bool)
        bad("design_id", odd[inverse.ravel()], DESIGN_ID_RULE)
    for name in ("dx_mm", "dy_mm", "tx_deg", "ty_deg"):
        bad(name, ~np.isfinite(cols[name]), "poses must be finite numbers")
    bad("force_N", ~(np.isfinite(cols["force_N"]) & (cols["force_N"] >= 0)),
        "retention force must be a finite number >= 0 (record a failed grasp as 0 N with failed = true)")
    bad("vacuum_kPa", ~(np.isfinite(cols["vacuum_kPa"]) & (cols["vacuum_kPa"] < 0)),
        "vacuum is a negative gauge pressure in kPa (e.g. -60)")
    bad("cycle", cols["cycle"] < 0, "the cycle count starts at 0")
    bad("repeat", cols["repeat"] < 0, "repeat indices start at 0")


def rows_from_table(table: pa.Table, where: str, source: str = "") -> dict[str, np.ndarray]:
    """Check a table against the schema and convert it to numpy columns.

    Parameters
    ----------
    table : pyarrow.Table
        Grasp rows; extra columns are ignored (except ``round``).
    where : str
        Name of the table in error messages (its file path).
    source : str, optional
        Value of the ``source`` column of every row.

    Raises
    ------
    SurrogateError
        Naming the missing columns, the columns of the wrong type, nulls, or
        out-of-range values.
    """
    names = set(table.column_names)
    missing = [c for c in LOG_COLUMNS if c not in names]
    if missing:
        raise SurrogateError(f"{where}: missing column(s) {', '.join(missing)}; a grasp log needs "
                             f"{', '.join(LOG_COLUMNS)}")
    wrong = []
    for name, kind in LOG_COLUMNS.items():
        typ = table.schema.field(name).type
        ok = _kind_ok(kind, typ) or (name == "timestamp" and pa.types.is_timestamp(typ))
        if not ok:
            wrong.append(f"{name} is {typ}, needs {kind}")
    if wrong:
        raise SurrogateError(f"{where}: malformed column(s): {'; '.join(wrong)}")
    cols: dict[str, np.ndarray] = {}
    for name, kind in LOG_COLUMNS.items():
        col = table.column(name)
        if name not in NULLABLE and col.null_count:
            raise SurrogateError(f"{where}: column {name!r} has {col.null_count} null value(s); fill them in")
        if name == "timestamp" and pa.types.is_timestamp(col.type):
            col = pc.strftime(col, format="%Y-%m-%dT%H:%M:%S")
        cols[name] = _to_numpy(kind, col)
    _check_values(cols, where)
    if "round" in names:
        rnd = table.column("round")
        if rnd.null_count:
            raise SurrogateError(f"{where}: column 'round' has {rnd.null_count} null value(s)")
        if not (_kind_ok("int", rnd.type) or _kind_ok("str", rnd.type)):
            raise SurrogateError(f"{where}: malformed column: round is {rnd.type}, needs int or str")
        cols["round"] = np.asarray([str(v) for v in rnd.to_pylist()], dtype=str)
    else:
        cols["round"] = np.asarray([campaign_round(p) for p in cols["plan_id"]], dtype=str)
    if len(cols["round"]) == 0:
        cols["round"] = np.zeros(0, dtype="<U1")
    cols["source"] = np.full(len(cols["design_id"]), source, dtype=f"<U{max(len(source), 1)}")
    return cols


def _log_files(log_dirs: Sequence[str | Path]) -> list[Path]:
    if not log_dirs:
        raise SurrogateError("no log store given; pass --logs DIR (a folder of grasp-log *.parquet files)")
    files: list[Path] = []
    seen: set[Path] = set()
    for d in log_dirs:
        d = Path(d)
        if not d.is_dir():
            raise SurrogateError(f"log store {d}: no such folder; give a folder of grasp-log *.parquet files")
        found = sorted(p for p in d.rglob("*.parquet")
                       if p.is_file() and not any(part.startswith(".") for part in p.relative_to(d).parts))
        if not found:
            raise SurrogateError(f"log store {d}: holds no *.parquet file")
        for p in found:
            rp = p.resolve()
            if rp not in seen:
                seen.add(rp)
                files.append(rp)
    return files


def concat_columns(parts: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenate column dictionaries with the same keys."""
    keys = list(parts[0])
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}


def read_log_store(log_dirs: Sequence[str | Path]) -> LogRows:
    """Read and check every ``*.parquet`` grasp log under the given folders.

    Parameters
    ----------
    log_dirs : sequence of path
        Log-store folders; a file reachable from two of them is read once.

    Returns
    -------
    LogRows
        All rows, in file order (sorted paths per folder).

    Raises
    ------
    SurrogateError
        For a missing folder, a folder without logs, an unreadable file, or a
        file that breaks the schema (the message names the file and columns).
    """
    parts, files = [], []
    for path in _log_files(log_dirs):
        data = path.read_bytes()
        digest = hashlib.sha256(data).hexdigest()
        try:
            table = pq.read_table(pa.BufferReader(data))
        except (pa.ArrowException, OSError) as exc:
            raise SurrogateError(f"grasp log {path}: not a readable Parquet file ({exc})") from None
        cols = rows_from_table(table, f"grasp log {path}", digest[:16])
        parts.append(cols)
        files.append({"path": str(path), "sha256": digest, "rows": int(table.num_rows)})
    return LogRows(concat_columns(parts), files)
