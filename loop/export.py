"""Printable geometry from a run folder: threshold, cuboid cover, STL / 3MF / STEP / VTI.

``export_run(run_dir, formats)`` reads a run folder written by
:func:`fem.output.run_folder.write_run` (``config.json`` for the scene,
``design.npz`` for the filtered fields ``r``), thresholds the fields into one
occupancy grid per material (:func:`fem.cad.material_occupancy`, the
cascade of docs/method.md, section 2), covers each with cuboids (section 7) and
writes, into ``out_dir`` (default ``RUN_DIR/export``):

========  ==========================================================
``stl``   ``{stem}_{material}.stl``: one watertight body per material
``3mf``   ``{stem}.3mf``: every material as a named, coloured object
``step``  ``{stem}.step``: one multi-body STEP (optional extra ``step``)
``vti``   ``{stem}.vti``: filtered fields and the material map (ParaView)
========  ==========================================================

plus ``{stem}_export.json`` with the cover report (voxels, boxes, volumes).

Half or full model: by default the export is the optimised domain itself
(``stem = 'design'``), as ``design.npz`` and ``design.vti`` hold it, so every
voxel ``(i, j, k)`` occupies ``origin + h * [i, i+1) x [j, j+1) x [k, k+1)`` mm.
``full=True`` (``--full``) mirrors the half model at its symmetry plane
``x = 0`` (``stem = 'design_full'``): the printable gripper, twice the volume,
material touching the plane fused across it. It needs a scene whose symmetry
list names ``'xmin'`` and whose grid starts at ``x = 0``.

2D scenes (``(nx, nz)``) are exported as a one-element-deep slab of the
scene's thickness along y.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fem.errors import FemError
from fem.output.io import describe_os_error, read_npz_array, read_text
from loop.errors import LoopError

if TYPE_CHECKING:  # the scene (scipy) loads with the first run folder, not with the command line
    from fem.scene import Scene

__all__ = ["FORMATS", "ExportReport", "MaterialExport", "RunDesign", "export_run", "load_run"]

#: Formats :func:`export_run` writes.
FORMATS = ("stl", "3mf", "step", "vti")


@dataclass(frozen=True)
class RunDesign:
    """The parts of a run folder that geometry needs.

    Attributes
    ----------
    scene : Scene
        Rebuilt from ``config.json``'s ``scene``.
    r : ndarray, shape (m, *grid.shape)
        Filtered variables ``r_1 .. r_m``.
    names : tuple of str
        Material names in cascade order.
    """

    scene: Scene
    r: np.ndarray
    names: tuple[str, ...]


def load_run(run_dir: str | os.PathLike[str]) -> RunDesign:
    """Read scene and filtered fields of a run folder; user mistakes raise :class:`LoopError`."""
    run = Path(run_dir)
    if not run.is_dir():
        raise LoopError(f"run folder {run} does not exist; give a folder written by gripforge optimize or baseline")
    cfg_path, npz_path = run / "config.json", run / "design.npz"
    for p in (cfg_path, npz_path):
        if not p.is_file():
            raise LoopError(f"{p} is missing; {run} is not a finished run folder (run the optimisation first)")
    try:
        config = json.loads(read_text(cfg_path, "run configuration"))
    except json.JSONDecodeError as exc:
        raise LoopError(f"{cfg_path} is not valid JSON ({exc}); rerun the optimisation") from None
    if not isinstance(config, dict) or not isinstance(config.get("scene"), dict):
        raise LoopError(f"{cfg_path} has no 'scene' table; it was not written by gripforge")
    from fem.scene import scene_from_dict

    scene = scene_from_dict(config["scene"])
    r = read_npz_array(npz_path, "r", "design file")
    expected = (scene.n_materials, *scene.grid.shape)
    if r.shape != expected:
        raise LoopError(f"{npz_path}: 'r' has shape {r.shape}, the run's scene needs {expected}")
    return RunDesign(scene, r, tuple(m.material.name for m in scene.materials))


@dataclass(frozen=True)
class MaterialExport:
    """Cover report of one material (volumes of the exported part, mirrored if full)."""

    name: str
    n_voxels: int
    n_boxes: int
    box_voxels: int
    exact: bool
    volume_mm3: float


@dataclass(frozen=True)
class ExportReport:
    """What :func:`export_run` wrote."""

    run_dir: Path
    out_dir: Path
    full: bool
    materials: tuple[MaterialExport, ...]
    files: dict[str, list[Path]] = field(default_factory=dict)

    def lines(self) -> list[str]:
        """Human-readable cover report, one line per material, then the files."""
        half = "full gripper (mirrored at x = 0)" if self.full else "half model (the optimised domain)"
        out = [f"{self.run_dir}: {half}"]
        for m in self.materials:
            per = m.n_voxels / m.n_boxes if m.n_boxes else 0.0
            out.append(f"  {m.name:>8}: {m.n_voxels} voxels in {m.n_boxes} boxes ({per:.1f} voxels/box, "
                       f"{'exact' if m.exact else 'NOT exact'}), {m.volume_mm3:.6g} mm^3")
        for fmt, paths in self.files.items():
            out += [f"  {fmt:>8}: {p}" for p in paths]
        return out


def _voxels(design: RunDesign, threshold: float) -> tuple[list[np.ndarray], tuple[float, ...], tuple[float, ...]]:
    """Occupancy per material as 3D arrays, element sizes and origin (mm)."""
    from fem.cad import material_occupancy

    g, scene = design.scene.grid, design.scene
    occ = material_occupancy(list(design.r), threshold)
    if g.dim == 3:
        return occ, g.h, g.origin
    return ([o[:, None, :] for o in occ], (g.h[0], scene.thickness_mm, g.h[1]), (g.origin[0], 0.0, g.origin[1]))


def _check_full(scene: Scene) -> None:
    if "xmin" not in scene.symmetry:
        raise LoopError(f"--full mirrors the half model at its symmetry plane x = 0, but scene {scene.name!r} "
                        "declares no symmetry = ['xmin']; export without --full")
    if scene.grid.origin[0] != 0.0:
        raise LoopError(f"--full needs the grid to start at the symmetry plane x = 0; scene {scene.name!r} "
                        f"starts at x = {scene.grid.origin[0]}")


def _write_vti(path: Path, design: RunDesign, threshold: float, full: bool) -> Path:
    from fem.output.plots import material_map
    from fem.output.vtk import write_vti

    g = design.scene.grid
    cells = {f"r_{n}": ri for n, ri in zip(design.names, design.r, strict=True)}
    cells["material"] = material_map(list(design.r), threshold)
    origin = list(g.origin)
    if full:
        cells = {k: np.concatenate([v[::-1], v], axis=0) for k, v in cells.items()}
        origin[0] -= g.lengths[0]
    return write_vti(path, g.h, origin, cells)


def export_run(
    run_dir: str | os.PathLike[str],
    formats: Sequence[str] = ("stl",),
    out_dir: str | os.PathLike[str] | None = None,
    full: bool = False,
    threshold: float = 0.5,
    seed: int = 0,
) -> ExportReport:
    """Export a run folder's design as printable geometry.

    Parameters
    ----------
    run_dir : path-like
        A run folder (``config.json`` and ``design.npz``).
    formats : sequence of {'stl', '3mf', 'step', 'vti'}
        What to write (see the module docstring).
    out_dir : path-like, optional
        Target folder; ``run_dir/export`` by default.
    full : bool
        Mirror at ``x = 0`` into the full gripper (see the module docstring).
    threshold : float
        Density above which an element is solid (the paper: 0.5).
    seed : int
        Seed of the cuboid cover's random seed order (the geometry does not
        depend on it, only the boxes do).

    Returns
    -------
    ExportReport
        The cover report per material and the files written.

    Raises
    ------
    LoopError, FemError
        On a missing or foreign run folder, an unknown format, ``full`` on a
        scene without the symmetry plane, an empty design, or ``'step'``
        without OpenCASCADE (checked before anything is written).
    """
    unknown = sorted(set(formats) - set(FORMATS))
    if unknown or not formats:
        raise LoopError(f"--format {', '.join(unknown) or '(none)'}: choose from {', '.join(FORMATS)}")
    formats = list(dict.fromkeys(formats))
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise LoopError(f"--seed {seed}: the cover's seed must be a non-negative integer (default 0)")
    if "step" in formats:
        from fem.cad import step_available
        from fem.cad.step import INSTALL_HINT, StepUnavailableError

        if not step_available():
            raise StepUnavailableError(f"STEP export needs OpenCASCADE (module OCP); {INSTALL_HINT}")
    design = load_run(run_dir)
    if full:
        _check_full(design.scene)
    from fem.cad import cover_report, cuboid_cover
    from fem.cad.meshes import boxes_to_mesh, write_3mf, write_stl

    occ, h, origin = _voxels(design, threshold)
    if not any(o.any() for o in occ):
        raise LoopError(f"the design in {run_dir} has no element above the threshold {threshold}; nothing to export")
    out = Path(out_dir) if out_dir is not None else Path(run_dir) / "export"
    stem = "design_full" if full else "design"
    rng = np.random.default_rng(seed)
    element_volume = float(np.prod(h))
    boxes, meshes, reports = {}, {}, []
    for name, o in zip(design.names, occ, strict=True):
        b = cuboid_cover(o, rng)
        rep = cover_report(b, o)
        factor = 2 if full else 1
        reports.append(MaterialExport(name, factor * rep.n_voxels, factor * rep.n_boxes, factor * rep.box_voxels,
                                      rep.exact, factor * rep.n_voxels * element_volume))
        if len(b):
            boxes[name] = b
            meshes[name] = boxes_to_mesh(b, h, origin, mirror_x=full)
    files: dict[str, list[Path]] = {}
    created = _make_folder(out)
    planned = [out / f"{stem}_{name}.stl" for name in meshes] if "stl" in formats else []
    planned += [out / f"{stem}.{fmt}" for fmt in ("3mf", "step", "vti") if fmt in formats]
    planned.append(out / f"{stem}_export.json")
    existed = {p for p in planned if p.exists()}
    try:
        if "stl" in formats:
            files["stl"] = [write_stl(m, out / f"{stem}_{name}.stl") for name, m in meshes.items()]
        if "3mf" in formats:
            files["3mf"] = [write_3mf(meshes, out / f"{stem}.3mf")]
        if "step" in formats:
            from fem.cad import write_step

            files["step"] = [write_step(boxes, out / f"{stem}.step", h, origin, mirror_x=full)]
        if "vti" in formats:
            files["vti"] = [_write_vti(out / f"{stem}.vti", design, threshold, full)]
        report = ExportReport(Path(run_dir), out, full, tuple(reports), files)
        _write_report(out / f"{stem}_export.json", report, threshold, seed)
    except (OSError, FemError) as exc:
        # every file is written atomically; take back the new ones of this export so no partial set is left
        for p in planned:
            if p not in existed:
                p.unlink(missing_ok=True)
        _remove_empty(created)
        why = describe_os_error(exc) if isinstance(exc, OSError) else str(exc)
        raise LoopError(f"--out {out}: cannot write the export ({why}); free space or choose a writable --out "
                        "(nothing new was left there)") from None
    return report


def _make_folder(out: Path) -> list[Path]:
    """Create ``out`` and its missing parents; return the folders created, deepest first."""
    if out.exists() and not out.is_dir():
        raise LoopError(f"--out {out} is a file; choose a folder")
    missing = [p for p in [out, *out.parents] if not p.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        _remove_empty(missing)
        raise LoopError(f"--out {out}: cannot create the folder ({describe_os_error(exc)}); "
                        "choose a writable --out") from None
    return missing


def _remove_empty(folders: list[Path]) -> None:
    """Remove the folders an export created, deepest first, where they are still empty."""
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:
            return


def _write_report(path: Path, report: ExportReport, threshold: float, seed: int) -> None:
    from fem.output.io import atomic_write_json

    atomic_write_json(path, {
        "run_dir": str(report.run_dir), "full": report.full, "threshold": threshold, "cover_seed": seed,
        "materials": [asdict(m) for m in report.materials],
        "files": {k: [p.name for p in v] for k, v in report.files.items()},
    })
