"""One design of a campaign: a genome optimised on a fidelity level into its run folder.

The run folder is ``designs/<prefix>-<digest>`` with the prefix ``scr``
(screening) or ``full`` and the digest the SHA-256 of the trial's parameters,
the scene file's bytes and the resolved optimiser settings. So the same
genome on the same level always lands in the same folder: a re-asked trial
resumes the checkpoint its failed twin left, and a folder with
``result.json`` is reused, never optimised again. Workers take the folder's
lock (``.lock``, ``fcntl.flock``) while they optimise into it.

Besides :func:`fem.output.run_folder.write_run`'s files a folder holds
``genome.json`` (the CPPN genome: the design archive reads it) and
``campaign.json`` (which campaign, round, trial and level made it).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from loop.campaign.config import Fidelity
from loop.campaign.space import TrialDesign

__all__ = ["RunOutcome", "design_id", "read_result", "run_design"]

PREFIX = {"screening": "scr", "full": "full"}


@dataclass(frozen=True)
class RunOutcome:
    """A finished run folder: its design id, status (the optimiser's), reason and result metrics."""

    design_id: str
    run_dir: Path
    status: str
    reason: str
    metrics: dict
    reused: bool
    seconds: float

    @property
    def ok(self) -> bool:
        return self.status != "failed"


@lru_cache(maxsize=16)
def _file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def design_id(fidelity: Fidelity, params: Mapping[str, Any]) -> str:
    """The run-folder name of trial parameters on a fidelity level (see the module docstring)."""
    blob = json.dumps({"params": dict(params), "scene": _file_digest(fidelity.scene_path),
                       "settings": fidelity.settings.as_dict(), **fidelity.identity()}, sort_keys=True, default=str)
    return f"{PREFIX[fidelity.name]}-{hashlib.sha256(blob.encode()).hexdigest()[:12]}"


@lru_cache(maxsize=8)
def _scene(fidelity: Fidelity, limits: tuple[tuple[str, float], ...]) -> Any:
    """The scene of ``fidelity`` with the volume limits of the named materials replaced (cached)."""
    from fem.scene import scene_from_dict

    scene = fidelity.load_scene()
    if not limits:
        return scene
    raw = json.loads(json.dumps(scene.raw))
    wanted = dict(limits)
    for m in raw.get("materials", []):
        if m.get("name") in wanted:
            m["limit"] = wanted[m["name"]]
    return scene_from_dict(raw)


@contextlib.contextmanager
def folder_lock(folder: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``folder/.lock`` (created with the folder) for the ``with`` block."""
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / ".lock", os.O_CREAT | os.O_RDWR, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def read_result(run_dir: Path) -> dict:
    """``result.json`` of a run folder (empty when absent or unreadable)."""
    try:
        data = json.loads((Path(run_dir) / "result.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {}
    return data if isinstance(data, dict) else {}


def _metrics(result: dict) -> dict:
    keys = ("cost", "initial_cost", "strain_energy_mJ", "output_displacement_mm", "closing_displacement_mm",
            "energy_loss", "iterations", "seconds")
    out = {k: result.get(k) for k in keys}
    out["sealed"] = (result.get("sealing") or {}).get("sealed")
    return out


def run_design(fidelity: Fidelity, design: TrialDesign, run_dir: str | Path, origin: Mapping[str, Any]) -> RunOutcome:
    """Optimise ``design`` on ``fidelity`` into ``run_dir``, or reuse the folder when it is finished.

    Parameters
    ----------
    fidelity : Fidelity
        Scene and settings (the trial's ``cost_n``, when drawn, replaces ``settings.n``).
    design : TrialDesign
        Genome, and the optional cost exponent and volume limits.
    run_dir : path
        The run folder (named by :func:`design_id`).
    origin : mapping
        Written to ``campaign.json`` (campaign, round, trial, level).

    Raises
    ------
    fem.errors.FemError, loop.errors.LoopError
        For a design the optimiser refuses (the caller records the trial as failed).
    """
    from fem.analysis import Model
    from fem.optim import optimize as fem_optimize
    from fem.output.io import atomic_write_json, atomic_write_text
    from fem.output.run_folder import write_run
    from loop.design.cppn import initial_design

    run_dir = Path(run_dir)
    t0 = time.perf_counter()
    with folder_lock(run_dir):
        result = read_result(run_dir)
        if result:
            return RunOutcome(run_dir.name, run_dir, str(result.get("status")), str(result.get("reason", "")),
                              _metrics(result), True, 0.0)
        scene = _scene(fidelity, tuple(sorted(design.limits.items())))
        settings = fidelity.settings if design.cost_n is None else replace(fidelity.settings, n=design.cost_n)
        x0 = np.stack(initial_design(design.genome, scene.grid.shape, scene.limits))
        atomic_write_text(run_dir / "genome.json", design.genome.to_json(indent=2) + "\n")
        atomic_write_json(run_dir / "campaign.json", {**dict(origin), "level": fidelity.name,
                                                      "scene": str(fidelity.scene_path), **fidelity.identity(),
                                                      "cost_n": design.cost_n, "limits": design.limits})
        model = Model(scene)
        result_design = fem_optimize.optimize(scene, x0, settings, out_dir=run_dir, progress=False, model=model)
        write_run(run_dir, model, result_design, settings, x0)
        (run_dir / "checkpoint.npz").unlink(missing_ok=True)
        result = read_result(run_dir)
    return RunOutcome(run_dir.name, run_dir, str(result.get("status")), str(result.get("reason", "")),
                      _metrics(result), False, time.perf_counter() - t0)
