"""A campaign's grasp-log store: validated rows, appended atomically, imported once.

Layout of a store folder::

    parts/part-<nnnnnn>-<digest>.parquet   the stored rows, one part per import (never rewritten)
    quarantine/<stamp>-<digest>.csv        rejected rows of one import, with source, line and reason
    manifest.json                          a summary rebuilt from the parts after every import

The parts are the truth; every ``*.parquet`` file in the store is a complete,
committed part (the surrogate reads them recursively). An import

1. takes the store's lock (``.lock``, created exclusively);
2. removes leftovers of an interrupted import (``.*.tmp`` files);
3. reads every log (CSV, Parquet or JSON lines), skips a file whose SHA-256 a
   part already records (re-importing a file adds nothing), and validates every
   row (:func:`loop.lab.schema.validate_rows`: schema, types, units, ranges,
   known design ids, duplicates within the import and against the store);
4. writes the good rows as one new part to a temporary name and renames it into
   place (:func:`os.replace`, atomic): this rename is the commit. The part's
   Parquet metadata records its source files and their SHA-256;
5. then writes the quarantine file and the manifest (both atomically).

A failure before the rename leaves the store exactly as it was; after it, the
import is complete (a lost quarantine or manifest is rebuilt by the next
import, and re-importing the same rows finds them all stored).
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from loop.errors import LoopError
from loop.lab.schema import (
    ARROW_SCHEMA,
    KEY_COLUMNS,
    SCHEMA_NAME,
    BadRow,
    format_timestamp,
    read_log_file,
    row_key,
    rows_to_table,
    table_bytes,
    validate_rows,
)

__all__ = ["FileReport", "ImportReport", "LogStore"]

STORE_FORMAT = "gripforge.logstore/1"


@dataclass
class FileReport:
    """What an import did with one file."""

    path: str
    sha256: str
    status: str  # 'imported', 'already imported', 'unreadable'
    rows: int = 0
    good: int = 0
    bad: int = 0
    note: str = ""


@dataclass
class ImportReport:
    """The one summary of an import."""

    store: str
    files: list[FileReport] = field(default_factory=list)
    added: int = 0
    quarantined: int = 0
    part: str | None = None
    quarantine_file: str | None = None
    designs_checked: bool = False
    reasons: dict[str, int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.quarantined == 0 and all(f.status != "unreadable" for f in self.files)

    def summary(self) -> str:
        lines = [f"store {self.store}: added {self.added} row(s), quarantined {self.quarantined}"
                 + (f" -> {self.quarantine_file}" if self.quarantine_file else "")]
        for f in self.files:
            extra = f" ({f.note})" if f.note else ""
            lines.append(f"  {f.path}: {f.status}, {f.rows} row(s), {f.good} good, {f.bad} bad{extra}")
        for reason, n in sorted(self.reasons.items(), key=lambda kv: -kv[1])[:10]:
            lines.append(f"  {n:6d} x {reason}")
        if not self.designs_checked:
            lines.append("  design ids not checked against an archive (give --designs DIR)")
        return "\n".join(lines)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _reason_kind(reason: str) -> str:
    """A short class of a reason for the summary (the field names before the values)."""
    parts = [p.split(":")[0].strip() for p in reason.split(";")]
    return ", ".join(dict.fromkeys(p for p in parts if p))[:120]


def _write_part(path: Path, data: bytes) -> Path:
    """Write one part atomically (a temporary ``.tmp`` name, fsync, rename): the commit of an import."""
    from fem.io import atomic_write_bytes

    return atomic_write_bytes(path, data)


class LogStore:
    """The grasp-log store of a campaign.

    Parameters
    ----------
    root : str or Path
        The store folder (created on the first import).
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise LoopError(f"--store {self.root}: exists and is not a folder")

    @property
    def parts_dir(self) -> Path:
        return self.root / "parts"

    def parts(self) -> list[Path]:
        """Committed parts, in import order."""
        if not self.parts_dir.is_dir():
            return []
        return sorted(p for p in self.parts_dir.glob("part-*.parquet") if p.is_file())

    def read(self) -> pa.Table:
        """Every stored row (an empty table in the schema when the store is empty)."""
        tables = [pq.read_table(p).select(ARROW_SCHEMA.names).cast(ARROW_SCHEMA) for p in self.parts()]
        if not tables:
            return ARROW_SCHEMA.empty_table()
        return pa.concat_tables(tables)

    def keys(self) -> set:
        """:func:`loop.lab.schema.row_key` of every stored row."""
        return {row_key(r) for r in self.read().select(list(KEY_COLUMNS)).to_pylist()}

    def sources(self) -> dict[str, str]:
        """SHA-256 of every imported file -> the part that holds its rows."""
        out: dict[str, str] = {}
        for p in self.parts():
            meta = pq.read_schema(p).metadata or {}
            for src in json.loads(meta.get(b"sources", b"[]")):
                out[src["sha256"]] = p.name
        return out

    # --- import ------------------------------------------------------------------------
    @contextlib.contextmanager
    def _lock(self):
        self.root.mkdir(parents=True, exist_ok=True)
        lock = self.root / ".lock"
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            raise LoopError(f"store {self.root} is locked by another import ({lock}); if none is running, "
                            "delete the lock file") from None
        try:
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
            yield
        finally:
            lock.unlink(missing_ok=True)

    def _clean_leftovers(self) -> None:
        for folder in (self.root, self.parts_dir, self.root / "quarantine"):
            if folder.is_dir():
                for tmp in folder.glob(".*.tmp"):
                    tmp.unlink(missing_ok=True)

    def import_files(self, paths: Sequence[str | Path], known_designs: Iterable[str] | None = None,
                     now: datetime | None = None) -> ImportReport:
        """Validate logs and append their good rows to the store (see the module docstring).

        Parameters
        ----------
        paths : sequence of path
            Log files (``.parquet``, ``.csv``, ``.jsonl``); a path that does not
            exist is an error before anything is read.
        known_designs : iterable of str, optional
            Design ids of the archive (None: not checked).
        now : datetime, optional
            Import time stamp (for tests).

        Returns
        -------
        ImportReport
        """
        paths = [Path(p) for p in paths]
        if not paths:
            raise LoopError("LOGS: give at least one log file")
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            raise LoopError(f"log file(s) {missing} do not exist; nothing was imported")
        designs = None if known_designs is None else set(known_designs)
        now = now or datetime.now(UTC)
        report = ImportReport(str(self.root), designs_checked=designs is not None)
        with self._lock():
            self._clean_leftovers()
            stored = self.keys()
            sources = self.sources()
            good_rows: list[dict] = []
            bad_rows: list[BadRow] = []
            new_sources: list[dict] = []
            seen_now: dict[str, str] = {}
            for path in paths:
                data = path.read_bytes()
                digest = _sha256(data)
                fr = FileReport(str(path), digest, "imported")
                report.files.append(fr)
                if digest in sources or digest in seen_now:
                    fr.status = "already imported"
                    fr.note = f"same content as {sources.get(digest) or seen_now[digest]}"
                    continue
                try:
                    raw, columns, first = read_log_file(path)
                except LoopError as exc:
                    fr.status, fr.note = "unreadable", str(exc)
                    continue
                good, bad = validate_rows(raw, columns, path.name, first, designs, stored)
                for r in good:
                    stored.add(row_key(r))
                fr.rows, fr.good, fr.bad = len(raw), len(good), len(bad)
                good_rows += good
                bad_rows += bad
                seen_now[digest] = path.name
                new_sources.append({"name": path.name, "sha256": digest, "rows": len(raw), "good": len(good)})
            stamp = now.strftime("%Y%m%dT%H%M%S%fZ")
            if good_rows:
                table = rows_to_table(good_rows, {"sources": json.dumps(new_sources), "store": STORE_FORMAT,
                                                  "imported_at": format_timestamp(now)})
                data = table_bytes(table)
                name = f"part-{len(self.parts()) + 1:06d}-{_sha256(data)[:12]}.parquet"
                self.parts_dir.mkdir(exist_ok=True)
                _write_part(self.parts_dir / name, data)  # the commit
                report.part = str(self.parts_dir / name)
                report.added = len(good_rows)
            if bad_rows:
                report.quarantine_file = str(self._write_quarantine(bad_rows, stamp))
                report.quarantined = len(bad_rows)
                for b in bad_rows:
                    k = _reason_kind(b.reason)
                    report.reasons[k] = report.reasons.get(k, 0) + 1
            if good_rows or bad_rows:
                self._write_manifest()
        return report

    def _write_quarantine(self, bad: list[BadRow], stamp: str) -> Path:
        from fem.io import atomic_write_text

        folder = self.root / "quarantine"
        folder.mkdir(exist_ok=True)
        columns = list(dict.fromkeys(k for b in bad for k in b.values))
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["source", "line", "reason", *columns])
        for b in bad:
            w.writerow([b.source, b.line, b.reason, *[b.values.get(c, "") for c in columns]])
        text = buf.getvalue()
        path = folder / f"{stamp}-{_sha256(text.encode())[:8]}.csv"
        return atomic_write_text(path, text)

    def _write_manifest(self) -> Path:
        from fem.io import atomic_write_json

        parts = []
        total = 0
        for p in self.parts():
            meta = pq.read_schema(p).metadata or {}
            rows = pq.ParquetFile(p).metadata.num_rows
            total += rows
            parts.append({"file": f"parts/{p.name}", "rows": rows,
                          "imported_at": meta.get(b"imported_at", b"").decode(),
                          "sources": json.loads(meta.get(b"sources", b"[]"))})
        quarantine = sorted(p.name for p in (self.root / "quarantine").glob("*.csv")) \
            if (self.root / "quarantine").is_dir() else []
        return atomic_write_json(self.root / "manifest.json", {
            "format": STORE_FORMAT, "schema": SCHEMA_NAME, "rows": total, "parts": parts,
            "quarantine": [f"quarantine/{q}" for q in quarantine]})

