"""The model registry: numbered, immutable model versions and an atomically moved ``current`` pointer.

Layout of a registry folder::

    v1/ model.json      the model card (below)
        weights.pt      torch models: one flat state dict of tensors (torch.save)
        arrays.npz      other models: named numpy arrays (no object arrays)
        report/         the retrain report of this version (written after it)
    v2/ ...
    current.json        {"version": "v2", "history": [...]}: the model in use
    logs.json           the log stores and design archive retraining reads

The card records the kind, the parameters, the feature spec, the data
fingerprint with its row and design counts and log files (path, SHA-256),
the metrics, the code version (gripforge version, git commit), the seed, the
creation time, the fitted values that are not arrays, the interval scale
(:mod:`surrogate.calibration`; 1 on cards written before it) and the SHA-256
of every state file.

Rules:

* a version is written into a temporary folder and renamed to ``vN`` as a
  whole, ``N`` one above the highest number present; a name that exists is
  never written into, so a version, once there, never changes;
* loading reads only the files the card lists, after checking their SHA-256;
  torch files with ``torch.load(weights_only=True)`` (tensors and plain
  containers only, no pickled code) and ``.npz`` with ``allow_pickle=False``;
  the model is rebuilt from its kind's class (:data:`surrogate.base.MODEL_KINDS`),
  never from an importable name in the file;
* ``current.json`` and ``logs.json`` are replaced atomically
  (:func:`fem.output.io.atomic_write_json`).

Why arrays rather than pickles for the scikit-learn baselines: a pickle runs
code when it is loaded and ties a file to one scikit-learn version; the
linear fit is three numbers and a matrix, and the boosted trees are exported
from their public ``tree_`` arrays (:mod:`surrogate._trees`), so loading needs
neither pickle nor the training data (refitting would need both the data and
the same library versions).
"""

from __future__ import annotations

import datetime as _dt
import errno
import hashlib
import inspect
import io
import json
import os
import pickle  # only for its exception type: nothing is unpickled outside torch's weights-only mode
import re
import shutil
import subprocess
import tempfile
import zipfile
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fem.output.io import atomic_save_npz, atomic_write_bytes, atomic_write_json
from surrogate.errors import SurrogateError
from surrogate.features import FeatureSpec
from surrogate.metrics import finite_or_none
from surrogate.names import METRICS

if TYPE_CHECKING:  # the model classes (scikit-learn, torch) load with the first model saved or loaded
    from surrogate.base import SurrogateModel

__all__ = ["CARD", "FORMAT", "METRICS", "Registry", "code_version", "is_better"]

FORMAT = "gripforge.surrogate-model/1"
CARD = "model.json"
STATE_FILES = {"torch": "weights.pt", "npz": "arrays.npz"}
POINTER = "current.json"
LOGS = "logs.json"
_VERSION = re.compile(r"v([1-9][0-9]*)")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def code_version() -> dict:
    """Versions of gripforge (and its git commit when run from a checkout), torch, scikit-learn, numpy."""
    out: dict[str, Any] = {}
    for name in ("gripforge", "torch", "scikit-learn", "numpy"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    repo = Path(__file__).resolve().parent.parent
    out["git_commit"], out["git_dirty"] = None, None
    try:
        commit = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10, check=True).stdout
        out["git_commit"], out["git_dirty"] = commit or None, bool(status.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def is_better(new: Mapping[str, Any], old: Mapping[str, Any], metric: str = "rmse",
              min_gain: float = 0.0) -> tuple[bool, str]:
    """Whether metrics ``new`` beat ``old`` on ``metric`` by more than ``min_gain`` (relative).

    For a lower-is-better metric :math:`m` the rule is
    :math:`m_\\text{new} < m_\\text{old} - g |m_\\text{old}|`; for :math:`R^2`,
    :math:`R^2_\\text{new} > R^2_\\text{old} + g |R^2_\\text{old}|`. A tie is not
    better. Returns the verdict and a sentence saying why.
    """
    if metric not in METRICS:
        raise SurrogateError(f"promotion metric {metric!r}; choose one of {sorted(METRICS)}")
    key, lower = METRICS[metric]
    a, b = float(new[key]), float(old[key])
    if not np.isfinite(a):
        return False, f"the new model's {key} is {a}"
    if not np.isfinite(b):
        return True, f"the current model's {key} is {b}"
    margin = min_gain * abs(b)
    better = a < b - margin if lower else a > b + margin
    word = "lower" if lower else "higher"
    verdict = "better" if better else "not better"
    return better, f"{key} {a:.4g} vs {b:.4g}: {verdict} ({word} is better, required gain {min_gain:g})"


def _json_params(params: Mapping[str, Any]) -> dict:
    out = {}
    for k, v in params.items():
        v = list(v) if isinstance(v, tuple) else v
        if isinstance(v, np.generic):
            v = v.item()
        try:
            json.dumps(v, allow_nan=False)
        except (TypeError, ValueError):
            raise SurrogateError(f"model parameter {k} = {v!r} cannot be stored as JSON") from None
        out[k] = v
    return out


def _restore_params(cls: type, params: Mapping[str, Any]) -> dict:
    """JSON lists back to tuples where the ``__init__`` default is a tuple."""
    sig = inspect.signature(cls.__init__).parameters
    out = {}
    for k, v in params.items():
        if k not in sig:
            raise SurrogateError(f"stored parameter {k!r} is not a parameter of {cls.__name__}")
        out[k] = tuple(v) if isinstance(v, list) and isinstance(sig[k].default, tuple) else v
    return out


class Registry:
    """A folder of model versions.

    Parameters
    ----------
    root : path
        The registry folder.
    create : bool
        Create it when missing; otherwise a missing folder is an error.
    """

    def __init__(self, root: str | Path, create: bool = False) -> None:
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise SurrogateError(f"registry {self.root}: is a file; give a folder")
        if not self.root.is_dir():
            if not create:
                raise SurrogateError(f"registry {self.root}: no such folder; train a model first "
                                     "(gripforge surrogate retrain) or give --registry")
            self.root.mkdir(parents=True)

    # --- versions ----------------------------------------------------------------------
    def versions(self) -> list[str]:
        """Complete versions (folders ``vN`` with a card), in order."""
        found = [(int(m.group(1)), p.name) for p in self.root.iterdir()
                 if (m := _VERSION.fullmatch(p.name)) and (p / CARD).is_file()]
        return [name for _, name in sorted(found)]

    def _next_number(self) -> int:
        nums = [int(m.group(1)) for p in self.root.iterdir() if (m := _VERSION.fullmatch(p.name))]
        return max(nums, default=0) + 1

    def _folder(self, version: str) -> Path:
        if not isinstance(version, str) or not _VERSION.fullmatch(version):
            raise SurrogateError(f"registry version {version!r}; versions are named v1, v2, ...")
        folder = self.root / version
        if not (folder / CARD).is_file():
            raise SurrogateError(f"registry {self.root}: no version {version} (there are {self.versions() or 'none'})")
        return folder

    def card(self, version: str) -> dict:
        """The model card of ``version``."""
        path = self._folder(version) / CARD
        try:
            card = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SurrogateError(f"registry {path}: unreadable model card ({exc})") from None
        if not isinstance(card, dict) or card.get("format") != FORMAT or card.get("version") != version:
            raise SurrogateError(f"registry {path}: not a model card written by this registry "
                                 f"(format {FORMAT}, version {version})")
        return card

    # --- save --------------------------------------------------------------------------
    def save(self, model: SurrogateModel, dataset=None, *, metrics: Mapping[str, Any] | None = None,
             seed: int | None = None, notes: str = "", version: str | None = None) -> str:
        """Store a fitted model as the next version; returns its name (``"v3"``).

        Parameters
        ----------
        model : SurrogateModel
            Fitted.
        dataset : GraspDataset, optional
            The training data (fingerprint, counts, log files, design ids).
        metrics : mapping, optional
            JSON-able scores (cross-validation and others).
        seed : int, optional
            Default: the model's ``seed`` or ``random_state`` parameter.
        notes : str
            Free text.
        version : str, optional
            Ask for a specific name; refused when it exists (versions are never overwritten).
        """
        from surrogate.base import SurrogateModel

        if not isinstance(model, SurrogateModel) or not model.kind:
            raise SurrogateError(f"the registry stores surrogate models, got {type(model).__name__}")
        extras, arrays = model.export_state()
        params = _json_params(model.get_params(deep=False))
        if seed is None:
            seed = params.get("seed", params.get("random_state"))
        if version is not None and (self.root / str(version)).exists():
            raise SurrogateError(f"registry {self.root}: {version} exists; versions are never overwritten")
        if version is not None and not _VERSION.fullmatch(str(version)):
            raise SurrogateError(f"registry version {version!r}; versions are named v1, v2, ...")
        tmp = Path(tempfile.mkdtemp(prefix=".new-", dir=self.root))
        try:
            name = STATE_FILES[model.state_format]
            if model.state_format == "torch":
                import torch

                buf = io.BytesIO()
                torch.save({k: (v if isinstance(v, torch.Tensor) else torch.as_tensor(np.asarray(v)))
                            for k, v in arrays.items()}, buf)
                atomic_write_bytes(tmp / name, buf.getvalue())
            else:
                atomic_save_npz(tmp / name, **{k: np.asarray(v) for k, v in arrays.items()})
            data = None
            if dataset is not None:
                data = {**dataset.summary(), "design_ids": list(dataset.design_ids),
                        "log_files": list(dataset.log_files),
                        "vacuum_kPa_median": float(np.median(dataset.rows["vacuum_kPa"]))}
            card = {
                "format": FORMAT, "version": None, "kind": model.kind, "params": params,
                "feature_spec": model.spec_.to_dict(), "data": data, "metrics": dict(metrics or {}),
                "code_version": code_version(), "seed": seed,
                "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                "extras": extras, "files": {name: _sha256(tmp / name)}, "notes": notes,
                "interval_scale": float(getattr(model, "interval_scale_", 1.0)),
            }
            return self._commit(tmp, finite_or_none(card), version)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    def import_version(self, source: Registry, version: str, origin: str, notes: str = "") -> str:
        """Copy ``version`` of another registry in as this one's next version; returns its name.

        The weights are copied byte for byte (their SHA-256 is checked against the source card); the card
        keeps everything but its version name and gains ``imported_from`` (``origin``, as the caller names the
        source, and the source version).
        """
        card = source.card(version)
        folder = source._folder(version)
        tmp = Path(tempfile.mkdtemp(prefix=".new-", dir=self.root))
        try:
            for name, digest in (card.get("files") or {}).items():
                if _sha256(folder / name) != digest:
                    raise SurrogateError(f"registry {folder / name}: not the file its card lists (SHA-256 differs)")
                shutil.copyfile(folder / name, tmp / name)
            new = {**card, "imported_from": {"origin": origin, "version": version},
                   "notes": notes or f"imported from {origin} {version}"}
            return self._commit(tmp, new, None)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    def _commit(self, tmp: Path, card: dict, version: str | None) -> str:
        for _ in range(1000):
            name = version or f"v{self._next_number()}"
            card["version"] = name
            atomic_write_json(tmp / CARD, card)
            target = self.root / name
            if target.exists():
                if version is not None:
                    raise SurrogateError(f"registry {self.root}: {version} exists; versions are never overwritten")
                continue
            try:
                os.rename(tmp, target)  # atomic; fails on a non-empty target, so nothing is overwritten
            except OSError as exc:
                if exc.errno in (errno.EEXIST, errno.ENOTEMPTY) and version is None:
                    continue
                raise SurrogateError(f"registry {self.root}: cannot create {name} ({exc})") from None
            return name
        raise SurrogateError(f"registry {self.root}: could not claim a new version name")

    def recipe(self, version: str) -> SurrogateModel:
        """A new, unfitted model with the kind and parameters of ``version`` (to refit it on other data)."""
        from surrogate.base import model_class

        card = self.card(version)
        cls = model_class(str(card.get("kind")))
        return cls(**_restore_params(cls, card.get("params") or {}))

    # --- load --------------------------------------------------------------------------
    def load(self, version: str | None = None) -> tuple[SurrogateModel, dict]:
        """The model of ``version`` (default: the current one) and its card.

        Raises
        ------
        SurrogateError
            For an unknown version, a card this registry did not write, a state
            file that is missing or whose SHA-256 differs from the card's, or
            weights that do not fit the model's architecture.
        """
        if version is None:
            version = self.current()
            if version is None:
                raise SurrogateError(f"registry {self.root}: no current model; retrain, or give --version")
        from surrogate.base import model_class

        card = self.card(version)
        folder = self.root / version
        cls = model_class(str(card.get("kind")))
        name = STATE_FILES[cls.state_format]
        files = card.get("files") or {}
        if set(files) != {name}:
            raise SurrogateError(f"registry {folder}: the card lists files {sorted(files)}, a {cls.kind} needs {name}")
        path = folder / name
        if not path.is_file() or _sha256(path) != files[name]:
            raise SurrogateError(f"registry {path}: missing, or not the file this registry wrote (SHA-256 differs)")
        try:
            if cls.state_format == "torch":
                import torch

                arrays = torch.load(path, map_location="cpu", weights_only=True)
                if not isinstance(arrays, dict) or not all(isinstance(v, torch.Tensor) for v in arrays.values()):
                    raise SurrogateError(f"registry {path}: not a flat state dict of tensors")
            else:
                with np.load(path, allow_pickle=False) as data:
                    arrays = {k: data[k] for k in data.files}
            FeatureSpec.from_dict(card["feature_spec"])
            model = cls.from_state(_restore_params(cls, card["params"]), card["extras"], arrays)
            model.calibrate_intervals(card.get("interval_scale", 1.0))  # cards before the calibration: 1
        except SurrogateError:
            raise
        except (KeyError, RuntimeError, ValueError, TypeError, OSError, EOFError, pickle.UnpicklingError,
                zipfile.BadZipFile) as exc:
            raise SurrogateError(f"registry {folder}: cannot rebuild the {cls.kind} model ({exc})") from None
        return model, card

    # --- pointer and state -------------------------------------------------------------
    def current(self) -> str | None:
        """The version ``current.json`` points at, or None before the first promotion."""
        path = self.root / POINTER
        if not path.is_file():
            return None
        try:
            version = json.loads(path.read_text(encoding="utf-8"))["version"]
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as exc:
            raise SurrogateError(f"registry {path}: unreadable pointer ({exc}); promote a version again") from None
        self._folder(version)
        return version

    def promote(self, version: str, reason: str = "") -> None:
        """Point ``current`` at ``version`` (an atomic replace of ``current.json``)."""
        self._folder(version)
        path = self.root / POINTER
        history = []
        if path.is_file():
            try:
                history = list(json.loads(path.read_text(encoding="utf-8")).get("history", []))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
                history = []
        now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        history.append({"version": version, "time": now, "reason": reason})
        atomic_write_json(path, {"version": version, "history": history})

    def read_logs_state(self) -> dict:
        """``{"log_dirs": [...], "designs_dir": str | None}`` remembered for retraining."""
        path = self.root / LOGS
        if not path.is_file():
            return {"log_dirs": [], "designs_dir": None}
        try:
            state = json.loads(path.read_text(encoding="utf-8"))
            return {"log_dirs": [str(p) for p in state["log_dirs"]], "designs_dir": state.get("designs_dir")}
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as exc:
            raise SurrogateError(f"registry {path}: unreadable ({exc}); fix or delete it, then pass every --logs"
                                 ) from None

    def write_logs_state(self, log_dirs: list[str], designs_dir: str | None) -> None:
        atomic_write_json(self.root / LOGS, {"log_dirs": list(log_dirs), "designs_dir": designs_dir})
