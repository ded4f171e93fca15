"""The design archive: a folder of run folders, one per design, keyed by design id.

A design id is the name of its run folder (``fem.run_folder``). The lab reads

* ``config.json``: the resolved scene dictionary under ``"scene"`` (the design's grid, materials, BCs);
* ``design.npz``: ``material_map`` (grid-shaped, 0 void, k = material k of the cascade) or, without it,
  ``r`` (the filtered variables, thresholded at 0.5 by :func:`fem.geometry.voxels.material_occupancy`),
  and ``materials`` (names, cascade order);
* ``result.json`` (optional): metrics with units (``strain_energy_mJ``, ``output_displacement_mm``, ...);
* ``genome.json`` (optional): the CPPN genome that seeded the design.

A folder holding ``config.json`` and ``design.npz`` is a design; other folders are ignored.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from loop.errors import LoopError

__all__ = ["ArchivedDesign", "DesignArchive"]


@dataclass(frozen=True, eq=False)
class ArchivedDesign:
    """One design of the archive.

    Attributes
    ----------
    design_id : str
        Run-folder name.
    path : Path
        The run folder.
    scene_dict : dict
        The resolved scene (``config.json['scene']``).
    material_map : ndarray of int
        Grid-shaped; 0 void, ``k`` the k-th material of the scene's cascade.
    metrics : dict
        ``result.json`` (empty when absent).
    genome : dict or None
        ``genome.json``.
    """

    design_id: str
    path: Path
    scene_dict: dict
    material_map: np.ndarray = field(repr=False)
    metrics: dict = field(default_factory=dict)
    genome: dict | None = None

    @cached_property
    def scene(self):
        """The validated :class:`fem.scene.Scene` (a bad scene is a :class:`LoopError` naming the file)."""
        from fem.errors import FemError
        from fem.scene import scene_from_dict

        try:
            return scene_from_dict(self.scene_dict)
        except FemError as exc:
            raise LoopError(f"design {self.design_id}: {self.path / 'config.json'} scene: {exc}") from None

    def metric(self, name: str) -> float | None:
        """A numeric metric of ``result.json`` or None."""
        value = self.metrics.get(name)
        return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise LoopError(f"{path}: cannot read the {what} ({exc}); rerun the design or remove the folder") from None


class DesignArchive:
    """A folder of run folders.

    Parameters
    ----------
    root : str or Path
        The archive folder; it must exist.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise LoopError(f"--designs {self.root}: no such folder; give the folder that holds the run folders")

    def ids(self) -> list[str]:
        """Design ids (folder names holding ``config.json`` and ``design.npz``), sorted."""
        return sorted(p.name for p in self.root.iterdir()
                      if p.is_dir() and (p / "config.json").is_file() and (p / "design.npz").is_file())

    def __contains__(self, design_id: str) -> bool:
        p = self.root / design_id
        return (p / "config.json").is_file() and (p / "design.npz").is_file()

    def __iter__(self) -> Iterator[str]:
        return iter(self.ids())

    def load(self, design_id: str) -> ArchivedDesign:
        """Read one design; a missing or malformed folder is a :class:`LoopError` naming the file."""
        path = self.root / design_id
        if design_id not in self:
            known = self.ids()
            more = " ..." if len(known) > 8 else ""
            raise LoopError(f"design {design_id!r}: no run folder {path} with config.json and design.npz "
                            f"(the archive {self.root} has {len(known)}: {known[:8]}{more})")
        config = _read_json(path / "config.json", "run config")
        if not isinstance(config, dict) or not isinstance(config.get("scene"), dict):
            raise LoopError(f"{path / 'config.json'}: no 'scene' table; write the run folder with fem.run_folder")
        scene_dict = config["scene"]
        try:
            with np.load(path / "design.npz") as data:
                arrays = {k: np.array(data[k]) for k in data.files if k in ("material_map", "r", "materials")}
        except (OSError, ValueError) as exc:
            raise LoopError(f"{path / 'design.npz'}: not a readable .npz ({exc})") from None
        material_map = _material_map(arrays, path)
        metrics = _read_json(path / "result.json", "result") if (path / "result.json").is_file() else {}
        genome = _read_json(path / "genome.json", "genome") if (path / "genome.json").is_file() else None
        return ArchivedDesign(design_id, path, scene_dict, material_map, metrics if isinstance(metrics, dict) else {},
                              genome)


def _material_map(arrays: dict[str, np.ndarray], path: Path) -> np.ndarray:
    if "material_map" in arrays:
        mm = np.asarray(arrays["material_map"])
        if mm.dtype.kind not in "iu" or mm.ndim not in (2, 3) or mm.min() < 0:
            raise LoopError(f"{path / 'design.npz'}: material_map must be a grid of non-negative integers, "
                            f"got dtype {mm.dtype} shape {mm.shape}")
        return mm.astype(np.int32)
    if "r" in arrays:
        from fem.geometry.voxels import material_occupancy

        occ = material_occupancy(list(arrays["r"]), 0.5)
        mm = np.zeros(occ[0].shape, dtype=np.int32)
        for k, o in enumerate(occ, start=1):
            mm[o] = k
        return mm
    raise LoopError(f"{path / 'design.npz'}: holds neither 'material_map' nor 'r'; write it with fem.run_folder")
