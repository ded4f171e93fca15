"""A campaign's grasp-log store: validated rows, appended atomically, imported once.

Layout of a store folder::

    parts/part-<nnnnnn>-<digest>.parquet   the stored rows, one part per import (never rewritten)
    quarantine/<stamp>-<digest>.csv        rejected rows of one import, with source, line and reason
    manifest.json                          a summary rebuilt from the parts after every import

The parts are the truth; every ``*.parquet`` file in the store is a complete,
committed part (the surrogate reads them recursively). An import

1. takes the store's lock (``.lock``: see below);
2. removes leftovers of an interrupted import (``.*.tmp`` files);
3. reads every log (CSV, Parquet or JSON lines), skips a file whose SHA-256 a
   part already records (re-importing a file adds nothing), and validates every
   row (:func:`loop.lab.schema.validate_rows`: schema, types, units, ranges,
   known design ids, duplicates within the import and against the store);
4. writes the quarantine file of the rejected rows (atomically);
5. writes the good rows as one new part to a temporary name and renames it into
   place (:func:`os.replace`, atomic): this rename is the commit. The part's
   Parquet metadata records its source files and their SHA-256;
6. then writes the manifest (atomically).

A failure before the rename leaves the store exactly as it was (the quarantine
file of step 4 is removed again, and folders the import created are removed
when empty); after it, the import is complete (a lost manifest is rebuilt by
the next import, and re-importing the same rows finds them all stored). A
folder that cannot be written (read-only, full) is one :class:`LoopError` line.

The lock
--------
``.lock`` holds its owner as JSON (``pid``, ``host``, ``started``, ``token``);
it comes into being complete (written to a temporary file, then hard-linked to
``.lock``, which fails when one exists). A lock whose owner is gone, that is on
this host and its process no longer runs (an import killed with ``kill -9``),
is taken over, and a line on stderr says so; a live owner, or one on another
host (whose process cannot be checked), still blocks the import. Takeovers are
serialised by an advisory lock (``flock``) on the store folder, and a takeover
removes the stale lock only when it still holds the owner found stale, so two
importers that find the same stale lock cannot both take it. A lock written by
an older version holds a bare pid and is checked as one of this host.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import fcntl
import hashlib
import io
import json
import os
import socket
import sys
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from loop.errors import LoopError
from loop.lab.outputs import created_folders, os_reason, remove_if_empty
from loop.lab.schema import (
    ARROW_SCHEMA,
    KEY_COLUMNS,
    SCHEMA_NAME,
    BadRow,
    column_problem,
    format_timestamp,
    read_log_file,
    row_key,
    rows_to_table,
    table_bytes,
    validate_rows,
)

__all__ = ["FileReport", "ImportReport", "LogStore", "write_relabelled"]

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
    from fem.output.io import atomic_write_bytes

    return atomic_write_bytes(path, data)


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


#: What :func:`_read_owner` returns when there is no lock file.
_GONE: dict = {"gone": True}


def _read_owner(lock: Path) -> dict:
    """The owner recorded in a lock file; ``_GONE`` when there is none, ``{}`` when it names none."""
    try:
        text = lock.read_text(encoding="utf-8", errors="replace").strip()
    except FileNotFoundError:
        return _GONE
    except OSError:
        return {}
    if text.isdigit():  # written by an older version: a bare pid, on the host that imports now
        return {"pid": int(text), "host": None}
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        return {}
    if not isinstance(data, dict) or not isinstance(data.get("pid"), int) or isinstance(data.get("pid"), bool):
        return {}
    return data


def _create_lock(lock: Path, owner: dict) -> bool:
    """Create ``lock`` holding ``owner``, complete or not at all; False when a lock exists."""
    text = json.dumps(owner, sort_keys=True) + "\n"
    tmp = lock.with_name(f".lock.{owner['token']}.tmp")
    fd = os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    try:
        try:
            os.write(fd, text.encode())
            os.fsync(fd)
        finally:
            os.close(fd)
        try:
            os.link(tmp, lock)  # fails when the lock exists: the exclusive step
            return True
        except FileExistsError:
            return False
        except FileNotFoundError:  # our temporary file was cleaned up by the import holding the lock
            return False
        except OSError as exc:
            if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV, errno.EMLINK):
                raise
        try:  # a file system without hard links: an exclusive create, then the owner
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        try:
            os.write(fd, text.encode())
            os.fsync(fd)
        finally:
            os.close(fd)
        return True
    finally:
        tmp.unlink(missing_ok=True)


def _pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` runs on this host (a pid we may not signal runs)."""
    if pid <= 0:
        return True  # no real owner to check: do not take it over
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def _why_live(owner: dict, root: Path, lock: Path) -> str | None:
    """The one line that refuses the import while ``owner`` holds the lock; None when the owner is gone."""
    here = socket.gethostname()
    if "pid" not in owner:
        return (f"store {root} is locked ({lock}) by an owner the lock does not name; if no import is running, "
                "delete the lock file")
    pid, host = owner["pid"], owner.get("host")
    since = f" since {owner['started']}" if owner.get("started") else ""
    if host not in (None, here):
        return (f"store {root} is locked by import pid {pid} on host {host}{since} ({lock}); this host ({here}) "
                "cannot tell whether it still runs: wait for it, or, if no import runs there, delete the lock file")
    if _pid_alive(pid):
        return (f"store {root} is locked by import pid {pid} on this host{since} ({lock}), which is still running; "
                "wait for it to finish")
    return None


@contextlib.contextmanager
def _serialised(folder: Path):
    """An exclusive advisory lock (``flock``) on ``folder``, released when the block ends or the process dies."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _bad_part(path: Path, exc: Exception) -> LoopError:
    return LoopError(f"store part {path}: not readable ({exc}); the store is damaged: move the part out of "
                     "parts/ and import its source logs again")


class LogStore:
    """The grasp-log store of a campaign.

    Parameters
    ----------
    root : str or Path
        The store folder (created on the first import).
    log : callable, optional
        Where the store says what it did beyond the import itself (taking over a stale lock):
        one line each (default: stderr).
    """

    def __init__(self, root: str | Path, log: Callable[[str], None] | None = None) -> None:
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise LoopError(f"--store {self.root}: exists and is not a folder")
        self._log = log or _stderr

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
        tables = []
        for p in self.parts():
            try:
                tables.append(pq.read_table(p).select(ARROW_SCHEMA.names).cast(ARROW_SCHEMA))
            except (OSError, pa.ArrowException, KeyError) as exc:
                raise _bad_part(p, exc) from None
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
            try:
                meta = pq.read_schema(p).metadata or {}
                for src in json.loads(meta.get(b"sources", b"[]")):
                    out[src["sha256"]] = p.name
            except (OSError, pa.ArrowException, ValueError, KeyError, TypeError) as exc:
                raise _bad_part(p, exc) from None
        return out

    # --- import ------------------------------------------------------------------------
    @property
    def lock_path(self) -> Path:
        return self.root / ".lock"

    @contextlib.contextmanager
    def _lock(self):
        self.root.mkdir(parents=True, exist_ok=True)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "started": format_timestamp(datetime.now(UTC)),
              "token": uuid.uuid4().hex}
        self._acquire(me)
        try:
            yield
        finally:
            if _read_owner(self.lock_path) == me:  # never remove a lock that is not ours
                self.lock_path.unlink(missing_ok=True)

    def _acquire(self, me: dict) -> dict | None:
        """Take the lock for ``me``; returns the stale owner it took over, if any.

        Removing a stale lock is said in one line (:attr:`_log`), also when another importer then
        takes the freed lock first (this import is then refused, naming that importer)."""
        lock = self.lock_path
        for _ in range(8):
            if _create_lock(lock, me):
                return None
            owner = _read_owner(lock)
            if owner is _GONE:
                continue  # released meanwhile: try again
            blocked = _why_live(owner, self.root, lock)
            if blocked:
                raise LoopError(blocked)
            with _serialised(self.root):  # one takeover at a time
                if _read_owner(lock) != owner:
                    continue  # someone else took it over, or it was released: look again
                lock.unlink(missing_ok=True)
                self._log(f"store {self.root}: took over the lock {lock} of import pid {owner['pid']} on "
                          f"{owner.get('host') or 'this host'}"
                          + (f" (started {owner['started']})" if owner.get("started") else "")
                          + ", which is no longer running")
                if _create_lock(lock, me):
                    return owner
        raise LoopError(f"store {self.root}: could not take the lock {lock}: other imports keep taking it; "
                        "try again when they are done")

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
        created = created_folders(self.root, self.parts_dir, self.root / "quarantine")
        state = {"committed": False}
        try:
            with self._lock():
                self._import(paths, designs, now, report, state)
        except OSError as exc:
            if not state["committed"]:
                remove_if_empty(created)
                raise LoopError(f"store {self.root}: cannot write ({os_reason(exc)}); nothing was imported: free "
                                "space or make the folder writable (or choose another --store), then import "
                                "again") from None
            raise LoopError(f"store {self.root}: the rows were stored ({report.part}) but the manifest could not "
                            f"be written ({os_reason(exc)}); free space and import again to rebuild it") from None
        except BaseException:
            if not state["committed"]:
                remove_if_empty(created)
            raise
        if not (report.added or report.quarantined):
            remove_if_empty(created)  # nothing stored: leave no empty store behind
        return report

    def _import(self, paths: list[Path], designs: set | None, now: datetime, report: ImportReport,
                state: dict) -> None:
        """The body of :meth:`import_files`, under the lock."""
        self._clean_leftovers()
        stored = self.keys()
        sources = self.sources()
        good_rows: list[dict] = []
        bad_rows: list[BadRow] = []
        new_sources: list[dict] = []
        seen_now: dict[str, str] = {}
        for path in paths:
            fr = FileReport(str(path), "", "imported")
            report.files.append(fr)
            try:
                data = path.read_bytes()
            except OSError as exc:
                fr.status, fr.note = "unreadable", f"cannot read it ({exc.strerror or exc})"
                continue
            digest = fr.sha256 = _sha256(data)
            if digest in sources or digest in seen_now:
                fr.status = "already imported"
                fr.note = f"same content as {sources.get(digest) or seen_now[digest]}"
                continue
            try:
                raw, columns, first = read_log_file(path)
            except LoopError as exc:
                fr.status, fr.note = "unreadable", str(exc)
                continue
            if not raw:
                problem = column_problem(columns)
                if problem:  # no row to quarantine, but the file is not a log
                    fr.status, fr.note = "unreadable", f"log {path}: {problem}"
                    continue
                fr.note = "a header and no grasp rows"
            good, bad = validate_rows(raw, columns, path.name, first, designs, stored)
            for r in good:
                stored.add(row_key(r))
            fr.rows, fr.good, fr.bad = len(raw), len(good), len(bad)
            good_rows += good
            bad_rows += bad
            seen_now[digest] = path.name
            new_sources.append({"name": path.name, "sha256": digest, "rows": len(raw), "good": len(good)})
        stamp = now.strftime("%Y%m%dT%H%M%S%fZ")
        part = data = None
        if good_rows:
            table = rows_to_table(good_rows, {"sources": json.dumps(new_sources), "store": STORE_FORMAT,
                                              "imported_at": format_timestamp(now)})
            data = table_bytes(table)
            part = self.parts_dir / f"part-{len(self.parts()) + 1:06d}-{_sha256(data)[:12]}.parquet"
        quarantine = None
        try:
            if bad_rows:
                quarantine = self._write_quarantine(bad_rows, stamp)
            if part is not None:
                self.parts_dir.mkdir(exist_ok=True)
                _write_part(part, data)  # the commit
        except BaseException:
            if quarantine is not None:
                quarantine.unlink(missing_ok=True)
            raise
        state["committed"] = True
        if part is not None:
            report.part = str(part)
            report.added = len(good_rows)
        if bad_rows:
            report.quarantine_file = str(quarantine)
            report.quarantined = len(bad_rows)
            for b in bad_rows:
                k = _reason_kind(b.reason)
                report.reasons[k] = report.reasons.get(k, 0) + 1
        if good_rows or bad_rows or (self.parts() and not (self.root / "manifest.json").is_file()):
            self._write_manifest()

    def _write_quarantine(self, bad: list[BadRow], stamp: str) -> Path:
        from fem.output.io import atomic_write_text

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
        from fem.output.io import atomic_write_json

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


def write_relabelled(table: pa.Table, new_ids: dict[str, str], path: str | Path) -> int:
    """Write the rows of ``table`` whose design is a key of ``new_ids``, each design id replaced by its value,
    atomically to the Parquet file ``path``; how many rows.

    How a campaign's grasps of promoted designs become screening/full pairs: the same grasps, labelled with the
    screening run each design was promoted from.
    """
    from fem.output.io import atomic_write_with

    ids = table.column("design_id").to_pylist()
    table = table.take(pa.array([i for i, d in enumerate(ids) if d in new_ids], pa.int64()))
    relabelled = pa.array([new_ids[d] for d in table.column("design_id").to_pylist()], pa.string())
    table = table.set_column(table.schema.get_field_index("design_id"), "design_id", relabelled)
    atomic_write_with(path, lambda tmp: pq.write_table(table, tmp))
    return table.num_rows

