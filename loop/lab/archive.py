"""The design archive: a folder of run folders, one per design, keyed by design id.

A design id is the name of its run folder (``fem.output.run_folder``). The lab reads

* ``config.json``: the resolved scene dictionary under ``"scene"`` (the design's grid, materials, BCs);
* ``design.npz``: ``material_map`` (grid-shaped, 0 void, k = material k of the cascade) or, without it,
  ``r`` (the filtered variables, thresholded at 0.5 by :func:`fem.cad.voxels.material_occupancy`),
  and ``materials`` (names, cascade order);
* ``result.json`` (optional): metrics with units (``strain_energy_mJ``, ``output_displacement_mm``, ...);
* ``genome.json`` (optional): the CPPN genome that seeded the design.

A folder holding ``config.json`` and ``design.npz`` whose name is a design id (letters, digits and
``. _ -``: :func:`surrogate.schema.design_id_problem`) is a design; other folders are ignored, so the
archive may share ``runs/`` with log stores, reports and plans.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from fem.errors import FemError
from fem.output.io import read_json_object, read_npz
from loop.errors import LoopError
from surrogate.schema import check_design_id, design_id_problem

__all__ = ["ArchivedDesign", "DesignArchive", "load_run_folder"]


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


def _read_json(path: Path, what: str) -> dict:
    return read_json_object(path, f"{path} ({what})", LoopError, "rerun the design or remove the folder")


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
        """Design ids (folder names holding ``config.json`` and ``design.npz``), sorted.

        Other folders (a log store, a report, a campaign folder under the same ``runs/``) and folders whose
        names are not design ids (:func:`surrogate.schema.design_id_problem`) are not designs and are skipped.
        """
        try:
            entries = list(self.root.iterdir())
        except OSError as exc:
            raise LoopError(f"--designs {self.root}: cannot list the folder ({exc.strerror or exc})") from None
        return sorted(p.name for p in entries
                      if design_id_problem(p.name) is None and _is_run_folder(p))

    def __contains__(self, design_id: object) -> bool:
        return design_id_problem(design_id) is None and _is_run_folder(self.root / str(design_id))

    def __iter__(self) -> Iterator[str]:
        return iter(self.ids())

    def load(self, design_id: str) -> ArchivedDesign:
        """Read one design; a bad id, or a missing or malformed folder, is a :class:`LoopError` naming it.

        ``design_id`` is a name (:func:`surrogate.schema.check_design_id`), never a path: an id such as
        ``d1/../../elsewhere`` is refused before anything is read.
        """
        check_design_id(design_id, f"design archive {self.root}", LoopError)
        path = self.root / design_id
        if design_id not in self:
            known = self.ids()
            more = " ..." if len(known) > 8 else ""
            raise LoopError(f"design {design_id!r}: no run folder {path} with config.json and design.npz "
                            f"(the archive {self.root} has {len(known)}: {known[:8]}{more})")
        return load_run_folder(path)


def _is_run_folder(path: Path) -> bool:
    try:
        return path.is_dir() and (path / "config.json").is_file() and (path / "design.npz").is_file()
    except OSError:
        return False


def load_run_folder(path: str | Path) -> ArchivedDesign:
    """Read the design of one run folder given by its path (its id is the folder's name).

    For a folder the user names directly (``gripforge lab respond RUN_DIR``); ids read from plans
    and logs go through :meth:`DesignArchive.load`, which checks them first.
    """
    path = Path(path)
    if not _is_run_folder(path):
        raise LoopError(f"{path}: not a run folder (needs config.json and design.npz); "
                        "give a folder written by gripforge optimize")
    config = _read_json(path / "config.json", "run config")
    if not isinstance(config.get("scene"), dict):
        raise LoopError(f"{path / 'config.json'}: no 'scene' table; write the run folder with fem.output.run_folder")
    scene_dict = config["scene"]
    try:
        arrays = read_npz(path / "design.npz", "design file", fix="rerun the design or remove the folder")
    except FemError as exc:
        raise LoopError(str(exc)) from None
    material_map = _material_map(arrays, path)
    metrics = _read_json(path / "result.json", "result") if (path / "result.json").is_file() else {}
    genome = _read_json(path / "genome.json", "genome") if (path / "genome.json").is_file() else None
    return ArchivedDesign(path.name, path, scene_dict, material_map, metrics, genome)


def _material_map(arrays: dict[str, np.ndarray], path: Path) -> np.ndarray:
    if "material_map" in arrays:
        mm = np.asarray(arrays["material_map"])
        if mm.dtype.kind not in "iu" or mm.ndim not in (2, 3) or mm.min() < 0:
            raise LoopError(f"{path / 'design.npz'}: material_map must be a grid of non-negative integers, "
                            f"got dtype {mm.dtype} shape {mm.shape}")
        return mm.astype(np.int32)
    if "r" in arrays:
        from fem.cad.voxels import material_occupancy

        occ = material_occupancy(list(arrays["r"]), 0.5)
        mm = np.zeros(occ[0].shape, dtype=np.int32)
        for k, o in enumerate(occ, start=1):
            mm[o] = k
        return mm
    raise LoopError(f"{path / 'design.npz'}: holds neither 'material_map' nor 'r'; write it with fem.output.run_folder")
