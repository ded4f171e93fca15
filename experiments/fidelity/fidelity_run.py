"""One design of the fidelity study: a CPPN start optimised on one level, measured, then tested in the virtual lab.

Runs in its own process (``study.py one ...``), so that its peak memory is its own:
``resource.getrusage(RUSAGE_SELF).ru_maxrss`` after the optimisation (before the lab)
is the level's peak; the RSS after the imports is recorded beside it.

Run folder ``<runs>/<level>/seed_<dd>/``: :func:`fem.output.run_folder.write_run`'s files,
``genome.json``, ``fidelity.json`` (time, memory, settings) and ``lab.json`` (the
retention force). A folder with ``result.json`` and ``fidelity.json`` is finished and
its optimisation skipped; without them the optimiser resumes its ``checkpoint.npz``.
2D designs are extruded to the 3D level of their element size for the lab, in
``seed_<dd>/lab3d/`` (a run folder the design archive reads). The 2D section assumes
end caps that seal (:mod:`fem.fidelity.section`); a plain extrusion has none, so its chamber,
which reaches the faces y = 0 and y = L_y, would leak into the atmosphere there. With
``end_caps`` (the default) the extrusion gets the caps the section assumes: in the
layers of elements at y = 0 and y = L_y, the chamber (the void of the thresholded
section connected to the vacuum face) becomes the first material of the cascade (the
membrane's, A-30), one element thick; everything else is the plain extrusion.
"""

from __future__ import annotations

import json
import resource
import time
from pathlib import Path
from typing import Any

import numpy as np

GENOME_RULE = "genome_for_design(stride * d, numpy.random.default_rng([set_seed, d]))"


def rss_mb() -> float:
    """Peak resident memory of this process so far (MiB; ``ru_maxrss`` is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_dir(runs: Path, level_name: str, d: int) -> Path:
    return Path(runs) / level_name / f"seed_{d:02d}"


def run_key(settings_table: dict, set_seed: int, stride: int, base: str) -> dict[str, Any]:
    """What a finished folder must match to be reused (settings, genome rule, base scene)."""
    return {"settings": dict(sorted(settings_table.items())), "set_seed": set_seed, "stride": stride,
            "base": str(Path(base).resolve())}


def finished(folder: Path) -> bool:
    return (folder / "result.json").is_file() and (folder / "fidelity.json").is_file()


def lab_done(folder: Path, end_caps: bool) -> bool:
    """``lab.json`` is there, made with the same end-cap choice (which only 2D designs have)."""
    path = folder / "lab.json"
    if not path.is_file():
        return False
    made = json.loads(path.read_text()).get("end_caps")
    return made is None or made == end_caps


def optimise(level_name: str, d: int, base: str, runs: Path, settings_table: dict, set_seed: int, stride: int
             ) -> dict[str, Any]:
    """Optimise design ``d`` on ``level_name`` into its run folder (or resume it); returns ``fidelity.json``."""
    rss_start = rss_mb()
    from fem.analysis import Model
    from fem.fidelity.levels import level
    from fem.optim.optimize import optimize
    from fem.output.io import atomic_write_json, atomic_write_text
    from fem.output.run_folder import write_run
    from loop.design.cppn import genome_for_design, initial_design

    folder = run_dir(runs, level_name, d)
    folder.mkdir(parents=True, exist_ok=True)
    setup = level(level_name, base, settings_table)
    scene = setup.scene
    genome = genome_for_design(stride * d, np.random.default_rng([set_seed, d]))
    atomic_write_text(folder / "genome.json", genome.to_json(indent=2) + "\n")
    x0 = np.stack([scene.grid.to_flat(v) for v in initial_design(genome, scene.grid.shape, scene.limits)])
    rss_ready = rss_mb()
    t0 = time.perf_counter()
    model = Model(scene)
    build_s = time.perf_counter() - t0
    design = optimize(scene, x0, setup.settings, out_dir=folder, progress=False, model=model)
    rss_peak = rss_mb()
    write_run(folder, model, design, setup.settings, x0)
    (folder / "checkpoint.npz").unlink(missing_ok=True)
    record = {
        "level": level_name, "design": d, "genome_rule": GENOME_RULE, "status": design.status,
        "reason": design.reason, "iterations": design.iterations,
        "seconds": build_s + design.seconds, "build_seconds": build_s, "optimize_seconds": design.seconds,
        "seconds_per_iteration": design.seconds / max(design.iterations, 1),
        "peak_rss_MB": rss_peak, "rss_after_imports_MB": rss_ready, "rss_at_start_MB": rss_start,
        "level_setup": setup.summary(), "key": run_key(settings_table, set_seed, stride, base),
    }
    atomic_write_json(folder / "fidelity.json", record)
    return record


def chamber(section_map: np.ndarray) -> np.ndarray:
    """Void cells of a 2D material map ``(nx, nz)`` connected (by faces) to the vacuum face z = L_z."""
    from scipy import ndimage

    labels, _ = ndimage.label(section_map == 0)
    top = np.unique(labels[:, -1])
    return np.isin(labels, top[top > 0])


def _lab_folder(folder: Path, level_name: str, base: str, end_caps: bool = True) -> tuple[Path, str]:
    """The design archive and id the lab reads: the run folder itself (3D), or its 3D extrusion (2D)."""
    from fem.cad.voxels import material_occupancy
    from fem.fidelity.levels import extrusion_level, get_level, level_scene_dict, resample_design
    from fem.output.io import atomic_save_npz, atomic_write_json
    from fem.scene import scene_from_dict

    if get_level(level_name).dimension == 3:
        return folder.parent, folder.name
    out = folder / "lab3d"
    made = json.loads((out / "config.json").read_text()).get("end_caps") if (out / "config.json").is_file() else None
    if made != end_caps or not (out / "design.npz").is_file():
        scene3 = scene_from_dict(level_scene_dict(extrusion_level(level_name).name, base))
        with np.load(folder / "design.npz") as data:
            r2, names = np.array(data["r"]), np.array(data["materials"])
        r3 = resample_design(r2, r2.shape[1:], scene3.grid, flat=False)
        mat_map = np.zeros(scene3.grid.shape, dtype=np.int32)
        for k, occ in enumerate(material_occupancy(list(r3), 0.5), start=1):
            mat_map[occ] = k
        capped = 0
        if end_caps:
            open_chamber = chamber(mat_map[:, 0, :])  # the extrusion: every y-layer has the same section
            for j in (0, mat_map.shape[1] - 1):
                mat_map[:, j, :][open_chamber] = 1
            capped = int(open_chamber.sum())
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "config.json", {"scene": scene3.raw, "extruded_from": str(folder),
                                                "end_caps": end_caps, "end_cap_cells_per_end": capped})
        atomic_save_npz(out / "design.npz", r=r3, material_map=mat_map, materials=names)
    return folder, out.name


def lab(level_name: str, d: int, base: str, runs: Path, repeats: int, seed: int, end_caps: bool = True
        ) -> dict[str, Any]:
    """The virtual lab's retention force of the sphere at the centre pose (``repeats`` grasps); writes ``lab.json``."""
    from fem.output.io import atomic_write_json
    from loop.lab.archive import DesignArchive
    from loop.lab.plan import build_plan
    from loop.lab.virtual import emulate
    from loop.lab.virtual_config import VirtualLabConfig

    folder = run_dir(runs, level_name, d)
    t0 = time.perf_counter()
    root, design_id = _lab_folder(folder, level_name, base, end_caps)
    plan = build_plan([design_id], ["sphere"], repeats, "centre", durability_cycles=None,
                      plan_id=f"fidelity-{level_name}-{d:02d}")
    table, reports = emulate(plan, DesignArchive(root), VirtualLabConfig(), seed=seed)
    rows = table.to_pylist()
    rep = reports[0]
    model_force = [float(v[0]) for v in rep.pose_force_N.values()]
    record = {
        "object": "sphere", "pose": "centre", "repeats": repeats, "seed": seed,
        "force_model_N": model_force[0] if model_force else 0.0,
        "force_mean_N": float(np.mean([r["force_N"] for r in rows])),
        "forces_N": [float(r["force_N"]) for r in rows], "held": int(sum(not r["failed"] for r in rows)),
        "failure_modes": [r["failure_mode"] for r in rows],
        "vacuum_at_gripper_kPa": float(min(rep.vacuum_at_gripper_kPa.values())), "leak_ratio": rep.leak_ratio,
        "contact_nodes": rep.contact_nodes, "design_id": design_id, "archive": str(root),
        "end_caps": end_caps if root == folder else None,
        "seconds": time.perf_counter() - t0,
    }
    atomic_write_json(folder / "lab.json", record)
    return record


def main_one(level_name: str, d: int, base: str, runs: Path, settings_table: dict, set_seed: int, stride: int,
             lab_repeats: int, lab_seed: int, with_lab: bool, end_caps: bool = True) -> int:
    """The child process's work: optimise (unless finished), then the lab (unless done). Errors go to error.json."""
    from fem.output.io import atomic_write_json

    folder = run_dir(runs, level_name, d)
    try:
        if not finished(folder):
            optimise(level_name, d, base, runs, settings_table, set_seed, stride)
        if with_lab and not lab_done(folder, end_caps):
            status = json.loads((folder / "result.json").read_text())["status"]
            if status != "failed":
                lab(level_name, d, base, runs, lab_repeats, lab_seed, end_caps)
        (folder / "error.json").unlink(missing_ok=True)
        return 0
    except Exception as exc:  # one design's failure must not stop the study
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_json(folder / "error.json", {"level": level_name, "design": d,
                                                  "error": f"{type(exc).__name__}: {exc}"})
        return 1
