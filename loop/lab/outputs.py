"""Writing the lab's outputs: one line for a folder that cannot be written, and no empty folder left behind.

The lab commands write below :data:`loop.defaults.RUNS_ROOT` unless told otherwise, creating the folders
they need. When a write fails (a read-only folder, a full disk) the user gets one :class:`LoopError` line
that names the path and what to do, each file is either whole or absent (:mod:`fem.output.io` writes atomically),
and folders the command created for the write are removed again when they are empty.
"""

from __future__ import annotations

import contextlib
import errno
from collections.abc import Iterator, Sequence
from pathlib import Path

from loop.errors import LoopError

__all__ = ["created_folders", "make_folder", "os_reason", "remove_if_empty", "writing"]


def os_reason(exc: OSError) -> str:
    """What an :class:`OSError` says, in words a user acts on, with the path it names."""
    if exc.errno == errno.ENOSPC:
        what = "no space left on the device"
    elif exc.errno == errno.EDQUOT:
        what = "disk quota exceeded"
    elif exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        what = "permission denied (read-only folder?)"
    else:
        what = exc.strerror or str(exc) or type(exc).__name__
    name = f": {exc.filename}" if exc.filename else ""
    return f"{what}{name}"


def created_folders(*folders: Path) -> list[Path]:
    """Those of ``folders`` and their parents that do not exist yet, deepest first (what a write would create)."""
    out: list[Path] = []
    for folder in folders:
        for f in (Path(folder), *Path(folder).parents):
            if f.exists() or f in out or f == Path(""):
                break
            out.append(f)
    return sorted(out, key=lambda p: len(p.parts), reverse=True)


def remove_if_empty(folders: Sequence[Path]) -> None:
    """Remove each folder that is empty (deepest first, as :func:`created_folders` lists them)."""
    for f in folders:
        with contextlib.suppress(OSError):
            f.rmdir()


def make_folder(folder: Path, what: str) -> None:
    """``mkdir -p`` with one :class:`LoopError` line when it cannot be made."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LoopError(f"{what} {folder}: cannot create the folder ({os_reason(exc)}); choose a writable "
                        "place") from None
    if not folder.is_dir():
        raise LoopError(f"{what} {folder}: exists and is not a folder")


@contextlib.contextmanager
def writing(target: Path, what: str, cleanup: Sequence[Path] = ()) -> Iterator[None]:
    """Turn an :class:`OSError` of the block into one :class:`LoopError` line naming ``what`` and ``target``.

    Parameters
    ----------
    target : Path
        The file or folder being written.
    what : str
        The option or role of the target in the message (``--out``, ``--store``).
    cleanup : sequence of Path
        Folders the block may have created (:func:`created_folders`), removed when empty on any error.
    """
    try:
        yield
    except OSError as exc:
        remove_if_empty(cleanup)
        raise LoopError(f"{what} {target}: cannot write ({os_reason(exc)}); free space or choose a writable "
                        "place; nothing was written") from None
    except BaseException:
        remove_if_empty(cleanup)
        raise
