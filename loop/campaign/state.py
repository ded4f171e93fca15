"""A campaign's folder and the round records that make it resumable.

Layout of ``<out>/<name>/``::

    campaign.json    the resolved config (written once; a rerun must match it, see check_config)
    rounds.json      one record per round, replaced atomically after every step of a round
    designs/         the design archive: run folders scr-<digest> (screening) and full-<digest>
    lab/             plans and virtual-lab logs per round (r01-plan.csv, r01.log.parquet)
    rig/outbox, rig/inbox   the rig backend's plan files out and log files in (configurable)
    store/           the grasp-log store (loop.lab.store)
    registry/        the surrogate registry (surrogate.registry)
    report/          gripforge campaign report
    optuna.journal   the default Optuna storage
    .lock            the campaign lock (fcntl.flock: released by the kernel when its holder dies)

A round record (``rounds.json["rounds"][k - 1]``) moves through the steps
``trials -> promoted -> selected -> tested -> imported -> done``; each step
writes what it made (``scorer``, ``seeded``, ``promoted``, ``batch``, ``plan``, ``logs``, ``import``,
``measured``, ``surrogate``)
before the status moves on, so a rerun skips every step whose result is recorded.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from loop.errors import LoopError

__all__ = ["FORMAT", "STEPS", "CampaignPaths", "check_config"]

FORMAT = "gripforge.campaign-rounds/1"
STEPS = ("trials", "promoted", "selected", "tested", "imported", "done")
#: Config entries that may change between runs of one campaign (more rounds extend it; files may move,
#: the scenes' content is compared by its SHA-256).
MUTABLE = ("rounds", "source", "out", "description", "screening.scene", "full.scene", "lab.poll_s", "lab.wait_s")
#: Entries added after campaigns were first recorded, with the value that reproduces what a campaign recorded
#: without them did, and the config line that gives that value.
ADDED: dict[str, tuple[Any, str]] = {}


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def check_config(old: dict, new: dict) -> None:
    """Refuse to resume a campaign with a config that changes what was computed.

    Raises
    ------
    LoopError
        Naming the keys that differ (other than :data:`MUTABLE`).
    """
    a, b = _flatten(json.loads(json.dumps(old))), _flatten(json.loads(json.dumps(new)))
    for key, (value, _) in ADDED.items():
        a.setdefault(key, value)
    differ = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and not any(
        k == m or k.startswith(m + ".") for m in MUTABLE))
    if differ:
        hints = [ADDED[k][1] for k in differ if k in ADDED]
        raise LoopError(f"the config differs from the one campaign {new.get('name')!r} was started with in "
                        f"{differ[:6]}; restore them" + (f" ({'; '.join(hints)})" if hints else "")
                        + ", or give the campaign another name")


class CampaignPaths:
    """The folders and files of one campaign.

    Parameters
    ----------
    root : path
        The campaign folder ``<out>/<name>``.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self._depth = 0
        self._fd: int | None = None

    designs = property(lambda self: self.root / "designs")
    lab = property(lambda self: self.root / "lab")
    store = property(lambda self: self.root / "store")
    registry = property(lambda self: self.root / "registry")
    report = property(lambda self: self.root / "report")
    config_file = property(lambda self: self.root / "campaign.json")
    rounds_file = property(lambda self: self.root / "rounds.json")

    def create(self) -> None:
        for folder in (self.root, self.designs, self.lab):
            try:
                folder.mkdir(parents=True, exist_ok=True)
            except OSError as exc:  # a file in the way, a read-only or full disk: one line naming the folder
                raise LoopError(f"campaign folder {folder}: cannot create it ({exc.strerror or exc}); give the "
                                "config another out, or free that path") from None

    def exists(self) -> bool:
        return self.config_file.is_file()

    def run_dir(self, design_id: str) -> Path:
        return self.designs / design_id

    def relative(self, path: str | Path) -> str:
        """``path`` relative to the campaign folder (as trial attributes and records keep it)."""
        try:
            return str(Path(path).resolve().relative_to(self.root.resolve()))
        except ValueError:
            return str(path)

    # --- the lock -----------------------------------------------------------------------
    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        """Hold the campaign lock (re-entrant within this object; other processes wait)."""
        if self._depth == 0:
            try:
                self.root.mkdir(parents=True, exist_ok=True)
                fd = os.open(self.root / ".lock", os.O_CREAT | os.O_RDWR, 0o644)
            except OSError as exc:
                raise LoopError(f"campaign folder {self.root}: cannot take its lock ({exc.strerror or exc}); the "
                                "folder must be writable") from None
            fcntl.flock(fd, fcntl.LOCK_EX)
            self._fd = fd
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
            if self._depth == 0 and self._fd is not None:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
                os.close(self._fd)
                self._fd = None

    # --- records ------------------------------------------------------------------------
    def read_config(self) -> dict:
        """``campaign.json``; one whose recorded storage URL holds a password (an older gripforge wrote it) is
        refused, so that no command prints or uses it."""
        from loop.campaign.secrets import SECRET_HINT, url_secrets

        data = _read(self.config_file, "campaign config record")
        if not isinstance(data, dict) or not isinstance(data.get("config"), dict) or not all(
                k in data["config"] for k in ("name", "mode", "rounds", "storage", "acquisition")):
            raise LoopError(f"{self.config_file}: not a campaign config record (no 'config' object with name, mode, "
                            "rounds, storage, acquisition); restore it from a backup, or rerun gripforge campaign "
                            "run CONFIG after deleting it")
        storage = data["config"].get("storage")
        if isinstance(storage, str) and url_secrets(storage):
            raise LoopError(f"{self.config_file}: config.storage holds a database password; delete it from there "
                            f"and from the campaign config, and {SECRET_HINT}")
        return data

    def read_rounds(self) -> list[dict]:
        """Every round record (empty before the first round)."""
        if not self.rounds_file.is_file():
            return []
        data = _read(self.rounds_file, "round records")
        if not isinstance(data, dict) or data.get("format") != FORMAT or not isinstance(data.get("rounds"), list):
            raise LoopError(f"{self.rounds_file}: not a round record of format {FORMAT}; restore it from a backup")
        for i, rec in enumerate(data["rounds"], start=1):
            if not isinstance(rec, dict) or rec.get("round") != i or rec.get("status") not in STEPS:
                raise LoopError(f"{self.rounds_file}: round record {i} is damaged (it needs round = {i} and a status "
                                f"in {list(STEPS)}); restore the file from a backup")
        return data["rounds"]

    def write_rounds(self, rounds: list[dict]) -> None:
        from fem.output.io import atomic_write_json

        with self.locked():
            atomic_write_json(self.rounds_file, {"format": FORMAT, "rounds": rounds})

    def round(self, k: int) -> dict:
        """The record of round ``k`` (1-based), created (status ``trials``) when missing."""
        with self.locked():
            rounds = self.read_rounds()
            while len(rounds) < k:
                n = len(rounds) + 1
                rounds.append({"round": n, "status": "trials"})
            if not self.rounds_file.is_file() or len(self.read_rounds()) < k:
                self.write_rounds(rounds)
            return rounds[k - 1]

    def update_round(self, k: int, **changes: Any) -> dict:
        """Merge ``changes`` into round ``k``'s record and write the records atomically."""
        with self.locked():
            rounds = self.read_rounds()
            while len(rounds) < k:
                rounds.append({"round": len(rounds) + 1, "status": "trials"})
            rounds[k - 1].update(changes)
            self.write_rounds(rounds)
            return rounds[k - 1]


def _read(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LoopError(f"{path}: no {what}; is this a campaign folder (gripforge campaign run CONFIG)?") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise LoopError(f"{path}: unreadable {what} ({exc})") from None
