"""Atomic file writes and append-only CSV histories for run folders.

Every file a run leaves behind (``result.json``, ``design.npz``, the ParaView
image, plots) is written to a temporary file in the destination folder,
flushed and ``fsync``'ed, then moved over the destination with
:func:`os.replace`, which is atomic on POSIX and Windows for paths on one
file system. A crash or an exception mid-write therefore leaves either the
complete old file or the complete new one, never a torn mix, and no
temporary file behind (except after a hard kill, which leaves at most one
``.<name>.*.tmp`` file that is never read).

``history.csv`` grows one row per iteration, so it is appended to instead of
rewritten: each row is one ``write`` of a whole line followed by ``fsync``.
A hard kill can at worst leave a last line without its newline; the next
:func:`append_csv_row` cuts that torn tail off and :func:`read_csv_rows`
skips it.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import errno
import io
import json
import math
import os
import tempfile
import tomllib
import zipfile
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path, PurePath
from typing import IO, Any

import numpy as np

from fem.errors import FemError

__all__ = [
    "append_csv_row",
    "atomic_open",
    "atomic_save_npz",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "describe_os_error",
    "read_csv_rows",
    "read_npz",
    "read_npz_array",
    "read_text",
    "read_json_object",
    "read_toml",
    "to_jsonable",
]

PathLike = str | os.PathLike[str]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_dir(folder: Path) -> None:
    """Make a rename durable; a no-op where directories cannot be opened (Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _check_folder(path: Path) -> None:
    folder = path.parent
    if not folder.is_dir():
        raise FemError(f"cannot write {path}: folder {folder} does not exist; create it (or the run folder) first")
    if path.is_dir():
        raise FemError(f"cannot write {path}: it is a folder; choose a file name")


@contextlib.contextmanager
def _replacing(path: Path, prefix: str, suffix: str) -> Iterator[tuple[int, Path]]:
    """A temporary file beside ``path`` (its descriptor and path) that replaces ``path`` when the block ends.

    The new file gets the permissions of the file it replaces, or ``0o666 & ~umask`` (``mkstemp`` alone gives
    0600). On any error the temporary file is removed and ``path`` left as it was; an :class:`OSError` is
    re-raised naming the destination (a full disk's ENOSPC names no file by itself).
    """
    _check_folder(path)
    try:
        perm = path.stat().st_mode & 0o7777
    except FileNotFoundError:
        perm = 0o666 & ~_umask()
    try:
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=prefix, suffix=suffix)
    except OSError as exc:  # a read-only or full folder: name it
        raise _with_path(exc, path.parent) from None
    tmp = Path(name)
    try:
        yield fd, tmp
        os.chmod(tmp, perm)
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise _with_path(exc, path) from exc
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    _fsync_dir(path.parent)


@contextlib.contextmanager
def atomic_open(path: PathLike, mode: str = "w", encoding: str = "utf-8") -> Iterator[IO[Any]]:
    """Open a temporary file that replaces ``path`` when the block ends without error.

    Parameters
    ----------
    path : str or os.PathLike
        Destination file. Its folder must exist.
    mode : {'w', 'wb'}
        Text (UTF-8, ``'\\n'`` line ends) or binary.
    encoding : str, optional
        Text encoding for ``mode='w'``.

    Yields
    ------
    file object
        The temporary file, in the destination folder. If the ``with`` block
        raises, the temporary file is removed and ``path`` is left untouched.

    Notes
    -----
    The new file gets the permissions of the file it replaces, or
    ``0o666 & ~umask`` when there was none (``mkstemp`` alone would give 0600).
    """
    if mode not in ("w", "wb"):
        raise FemError(f"atomic_open mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    with _replacing(path, f".{path.name}.", ".tmp") as (fd, _tmp):
        if mode == "w":
            fh: IO[Any] = open(fd, "w", encoding=encoding, newline="\n")
        else:
            fh = open(fd, "wb")
        with fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())


def atomic_write_with(path: PathLike, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a temporary path beside ``path``, then rename it over ``path``.

    For writers that insist on a file name (OpenCASCADE's STEP writer); the
    temporary name keeps the target's suffix, since such writers pick the
    format by it. On any error the temporary file is removed and ``path`` is
    left as it was.
    """
    path = Path(path)
    with _replacing(path, f".{path.stem}.", f".tmp{path.suffix}") as (fd, tmp):
        os.close(fd)
        write(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
    return path


#: What a truncated or corrupt ``.npz`` raises inside :func:`numpy.load` (a zip archive of ``.npy`` members).
_NPZ_ERRORS: tuple[type[BaseException], ...] = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile,
                                                 zlib.error, NotImplementedError, RuntimeError)


def _npz_problem(exc: BaseException) -> str:
    """What is wrong with an unreadable ``.npz``, in words, from the error :func:`numpy.load` raised."""
    text = str(exc).strip() or type(exc).__name__
    if isinstance(exc, zipfile.BadZipFile | zlib.error | EOFError):
        return f"truncated or corrupt ({text})"
    if isinstance(exc, ValueError) and "pickle" in text:
        return "not an .npz archive of arrays (numpy would have to unpickle it, which gripforge never does)"
    return f"not a readable .npz file ({text})"


def read_npz(path: PathLike, what: str, keys: Sequence[str] | None = None,
             fix: str = "write it again (or give another file)") -> dict[str, np.ndarray]:
    """Every array (or the named ones) of an ``.npz`` file, read into memory.

    Parameters
    ----------
    path : str or os.PathLike
        The file.
    what : str
        How the file is named in messages (an option such as ``--design``, or ``checkpoint``).
    keys : sequence of str, optional
        Arrays that must be present; only these are read. All arrays by default.
    fix : str, optional
        What the user should do about an unreadable file, the end of the message.

    Returns
    -------
    dict of str to ndarray

    Raises
    ------
    FemError
        One line naming the file and what is wrong: missing, not a zip archive, truncated or
        corrupt (a member that does not decompress), a missing key, or pickled data (never loaded).
    """
    path = Path(path)
    if not path.is_file():
        raise FemError(f"{what} {path}: no such file; give a .npz written by gripforge")
    try:
        with np.load(path, allow_pickle=False) as data:
            if not hasattr(data, "files"):
                raise FemError(f"{what} {path}: holds a single .npy array, not an .npz archive of named arrays")
            names = list(data.files) if keys is None else list(keys)
            missing = [k for k in names if k not in data.files]
            if missing:
                raise FemError(f"{what} {path}: no array {missing[0]!r} inside (keys: {sorted(data.files)}); {fix}")
            return {k: np.asarray(data[k]) for k in names}
    except FemError:
        raise
    except _NPZ_ERRORS as exc:
        raise FemError(f"{what} {path}: {_npz_problem(exc)}; {fix}") from None


def read_npz_array(path: PathLike, key: str, what: str) -> np.ndarray:
    """One float array of an ``.npz`` file; a missing, truncated or corrupt file or key is a :class:`FemError`.

    The message names the file and what is wrong (see :func:`read_npz`); an array that is not numeric,
    or holds NaN or infinities, is refused too.
    """
    arr = read_npz(path, what, [key])[key]
    if arr.dtype.kind not in "biuf":
        raise FemError(f"{what} {path}: array {key!r} has dtype {arr.dtype}, not numbers")
    arr = np.array(arr, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise FemError(f"{what} {path}: array {key!r} holds {int(np.sum(~np.isfinite(arr)))} NaN or infinite "
                       "value(s); give a design with finite values")
    return arr


def read_text(path: PathLike, what: str) -> str:
    """A UTF-8 text file's contents; a missing, unreadable or non-UTF-8 file is a :class:`FemError`."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except IsADirectoryError:
        raise FemError(f"{what} {path} is a folder; give the path of a file") from None
    except OSError as exc:
        raise FemError(f"{what} {path} cannot be read: {describe_os_error(exc)}") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FemError(f"{what} {path} is not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}); "
                       "save it as UTF-8") from None


def read_json_object(path: PathLike, what: str, error: type[Exception] = FemError, fix: str = "") -> dict:
    """The JSON object in ``path``; an unreadable file, invalid JSON or another JSON value is one ``error``.

    The message starts with ``what`` and ends with ``fix`` (what the user should do), so each layer raises its
    own error type with its own advice through this one reader of the run folders' JSON files.
    """
    tail = f"; {fix}" if fix else ""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(f"{what}: not readable JSON ({exc}){tail}") from None
    if not isinstance(data, dict):
        raise error(f"{what}: must hold one JSON object, got {type(data).__name__}{tail}")
    return data


def read_toml(path: PathLike, what: str) -> dict:
    """Parse a TOML file; a missing, non-UTF-8 or malformed file is a :class:`FemError` naming ``what``."""
    path = Path(path)
    if not path.exists():
        raise FemError(f"{what} {path} does not exist; give the path of a .toml file")
    text = read_text(path, what)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FemError(f"{what} {path} is not valid TOML: {exc}") from None


def describe_os_error(exc: OSError) -> str:
    """``exc`` in words for one line: its path, its meaning and the errno's name (``ENOSPC``)."""
    code = errno.errorcode.get(exc.errno, "") if exc.errno is not None else ""
    meaning = exc.strerror or (os.strerror(exc.errno) if exc.errno else str(exc))
    where = f"{exc.filename}: " if exc.filename else ""
    return f"{where}{meaning}" + (f" ({code})" if code else "")


def _with_path(exc: OSError, path: Path) -> OSError:
    """The same kind of :class:`OSError` as ``exc``, naming ``path`` when it named no file."""
    if exc.filename or exc.errno is None:
        return exc
    new = OSError(exc.errno, exc.strerror or os.strerror(exc.errno), str(path))
    new.__cause__ = exc
    return new


def atomic_write_text(path: PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    if not isinstance(text, str):
        raise FemError(f"atomic_write_text needs a str for {path}, got {type(text).__name__}")
    with atomic_open(path, "w") as fh:
        fh.write(text)
    return Path(path)


def atomic_write_bytes(path: PathLike, data: bytes | bytearray | memoryview) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise FemError(f"atomic_write_bytes needs bytes for {path}, got {type(data).__name__}")
    with atomic_open(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def _json_key(key: Any, where: str) -> str:
    if isinstance(key, np.generic):
        key = key.item()
    if isinstance(key, str):
        return key
    if isinstance(key, bool) or not isinstance(key, int):
        raise FemError(f"{where}: JSON object keys must be str or int, got {key!r} ({type(key).__name__})")
    return str(key)


def _finite(value: float, where: str) -> float:
    if not math.isfinite(value):
        raise FemError(f"{where} is {value}: JSON has no NaN or Infinity; store None (null) or a finite number instead")
    return value


def to_jsonable(obj: Any, where: str = "value") -> Any:
    """Convert ``obj`` to plain JSON types, refusing NaN and infinities.

    Parameters
    ----------
    obj : object
        Mappings (keys str or int), lists, tuples, dataclass instances,
        numpy arrays and scalars, paths, str, int, float, bool and None.
    where : str, optional
        Name of ``obj`` in error messages; nested entries extend it
        (``result.metrics.cost``).

    Returns
    -------
    object
        Built from dict, list, str, int, float, bool and None only.

    Raises
    ------
    FemError
        On a NaN or infinite number (naming its place) or an unsupported type.
    """
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise FemError(f"{where}: numpy arrays of dtype {obj.dtype} cannot be written as JSON")
        if obj.dtype.kind == "f" and not np.all(np.isfinite(obj)):
            bad = tuple(int(i) for i in np.argwhere(~np.isfinite(obj))[0])
            _finite(float(obj[bad]), f"{where}{list(bad)}")
        return obj.tolist()
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item(), where)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return _finite(float(obj), where)
    if isinstance(obj, PurePath):
        return obj.as_posix()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        out: dict[str, Any] = {}
        for key, value in obj.items():
            name = _json_key(key, where)
            if name in out:
                raise FemError(f"{where}: key {name!r} appears twice after converting keys to str")
            out[name] = to_jsonable(value, f"{where}.{name}")
        return out
    if isinstance(obj, list | tuple):
        return [to_jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    raise FemError(f"{where}: cannot write a {type(obj).__name__} as JSON; convert it to numbers or str first")


def json_safe(value: Any) -> Any:
    """A copy of ``value`` (dicts, lists, tuples, numbers) with every non-finite float replaced by None.

    JSON has no NaN or Infinity; a failed run's cost (NaN) or an unstrained gripper's life (inf) is
    stored as ``null``.
    """
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def atomic_write_json(path: PathLike, obj: Any) -> Path:
    """Write ``obj`` as JSON (indent 2, sorted keys, trailing newline) atomically.

    Numpy scalars and arrays become numbers and nested lists; dataclass
    instances become objects; NaN and infinities are refused with a
    :class:`~fem.errors.FemError` naming the entry (JSON has no NaN).
    """
    data = to_jsonable(obj, where=Path(path).name)
    text = json.dumps(data, indent=2, sort_keys=True, allow_nan=False, ensure_ascii=False) + "\n"
    return atomic_write_text(path, text)


def atomic_save_npz(path: PathLike, **arrays: Any) -> Path:
    """Save ``arrays`` to a compressed ``.npz`` at exactly ``path``, atomically.

    Object arrays are refused: :func:`numpy.load` would need ``allow_pickle``.
    Read back with ``numpy.load(path)``.
    """
    converted = {}
    for name, value in arrays.items():
        arr = np.asarray(value)
        if arr.dtype.kind == "O":
            raise FemError(f"{Path(path).name}: array {name!r} has dtype object; store numbers or str")
        converted[name] = arr
    with atomic_open(path, "wb") as fh:
        np.savez_compressed(fh, **converted)
    return Path(path)


# --- CSV histories -------------------------------------------------------------


def _csv_cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # shortest string that round-trips exactly
    return str(value)


def _csv_line(cells: Sequence[str]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(cells)
    return buf.getvalue()


def append_csv_row(path: PathLike, header: Sequence[str], row: Mapping[str, Any] | Sequence[Any]) -> Path:
    """Append one row to a CSV history, writing ``header`` first if the file is new.

    Parameters
    ----------
    path : str or os.PathLike
        The CSV file; its folder must exist.
    header : sequence of str
        Column names. An existing file must have exactly this header.
    row : mapping or sequence
        Values by column name (every column, no others) or in column order.
        Floats are written with ``repr`` (exact round trip), None as an
        empty cell.

    Returns
    -------
    pathlib.Path
        The path written.

    Notes
    -----
    Each call writes the line with one ``write`` and ``fsync``'s it. If a
    previous writer was killed mid-line, the torn last line (no newline) is
    cut off before appending.
    """
    path = Path(path)
    header = [str(h) for h in header]
    if not header or len(set(header)) != len(header):
        raise FemError(f"{path.name}: header must be non-empty with distinct names, got {header}")
    if isinstance(row, Mapping):
        missing = [h for h in header if h not in row]
        extra = [k for k in row if k not in header]
        if missing or extra:
            raise FemError(f"{path.name}: row is missing columns {missing} and has unknown ones {extra}")
        values = [row[h] for h in header]
    else:
        values = list(row)
        if len(values) != len(header):
            raise FemError(f"{path.name}: row has {len(values)} values for {len(header)} columns {header}")
    line = _csv_line([_csv_cell(v) for v in values])

    _check_folder(path)
    try:
        return _append_line(path, header, line)
    except OSError as exc:
        raise _with_path(exc, path) from exc


def _append_line(path: Path, header: list[str], line: str) -> Path:
    """The body of :func:`append_csv_row`: cut a torn tail, check the header, append, fsync."""
    with open(path, "a+b") as fh:
        size = fh.seek(0, os.SEEK_END)
        if size:
            fh.seek(size - 1)
            if fh.read(1) != b"\n":  # torn last line from a killed writer: cut it off
                fh.seek(0)
                fh.truncate(fh.read().rfind(b"\n") + 1)
        fh.seek(0)
        first = fh.readline()
        if first:
            existing = next(csv.reader([first.decode("utf-8")]))
            if existing != header:
                raise FemError(
                    f"{path} has columns {existing} but the row has {header}; "
                    "append to a new file or use the same columns"
                )
            text = line
        else:
            text = _csv_line(header) + line
        fh.seek(0, os.SEEK_END)
        fh.write(text.encode("utf-8"))
        fh.flush()
        os.fsync(fh.fileno())
    return path


def _parse_cell(text: str) -> Any:
    if text == "":
        return None
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def read_csv_rows(path: PathLike, convert: bool = True) -> list[dict[str, Any]]:
    """Read a CSV history written by :func:`append_csv_row`.

    Parameters
    ----------
    path : str or os.PathLike
        The CSV file.
    convert : bool, optional
        Parse cells to int, then float (``nan`` included), empty cells to
        None, anything else stays str. With False every cell is a str.

    Returns
    -------
    list of dict
        One dict per data row, keyed by the header. A torn last line (no
        newline, from a killed writer) is skipped.
    """
    path = Path(path)
    if not path.is_file():
        raise FemError(f"CSV file {path} does not exist; check the run folder")
    text = read_text(path, "CSV file")
    if not text:
        return []
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.reader(io.StringIO(text))
    try:
        header = next(reader)
    except StopIteration:
        return []
    rows = []
    for n, cells in enumerate(reader, start=2):
        if len(cells) != len(header):
            raise FemError(f"{path}: line {n} has {len(cells)} cells for {len(header)} columns")
        rows.append({h: (_parse_cell(c) if convert else c) for h, c in zip(header, cells, strict=True)})
    return rows
