"""What an optimisation run leaves behind, in one folder.

* ``config.json``: the resolved scene and settings, and the cost with its
  resolved parameters;
* ``result.json``: status, reason, final cost, SE (mJ), D (mm, with its sign:
  negative closes the paper's gripper), closing displacement, EL, volume
  fractions, per-material volume after the 0.5 threshold, sealing, iterations,
  seconds, seed and package versions;
* ``design.npz``: ``x`` (variables per material, grid-shaped), ``r`` (filtered
  fields), ``material_map`` (0 void, k material k), ``pressure_MPa`` (nodal);
* ``history.csv``: one row per iteration;
* ``design.vti``: ParaView image data, one cell array per material (filtered),
  the material map, and the nodal pressure and displacement;
* ``convergence.png`` and ``design.png``.

Every file is written atomically.

:class:`RunFolder` guards a folder before a run writes into it: a folder whose
recorded scene, settings or initial design (``config.json``, written when the
run starts) differ from the new run's is refused, naming the keys that differ,
unless the caller asks to overwrite it; the same run resumes (``max_iter`` may
grow: the run continues to the new cap); a folder the run could not even
start in is removed again.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import platform
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from fem.analysis import Model
from fem.cad.voxels import material_occupancy
from fem.errors import FemError
from fem.output.io import append_csv_row, atomic_save_npz, atomic_write_json, json_safe, read_npz, to_jsonable
from fem.output.plots import plot_convergence, plot_design_slices
from fem.output.vtk import write_grid_vti
from fem.physics.costs import PAPER_D_OVER_SE, paper_cost
from fem.physics.sealing import check_sealing


def package_versions() -> dict[str, str]:
    """Versions of Python and the packages a result depends on."""
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in ("gripforge", "numpy", "scipy", "pyamg", "nlopt", "pypardiso", "mkl"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def pressure_faces(model: Model) -> tuple[list[str], list[str]]:
    """Faces held at the source (largest |p|) and at the sink pressure, from the prescribed nodes.

    A face counts as a source (vacuum) or sink (atmosphere) face when most of
    its nodes carry that prescribed value; other faces are walls (no flux).
    """
    from fem.mesh.selectors import Face

    g = model.grid
    prescribed = ~model.free_p
    if not prescribed.any():
        return [], []
    values = model.p_bar[prescribed]
    source = values[np.argmax(np.abs(values))]
    sources, sinks = [], []
    for axis in g.axes:
        for side in ("min", "max"):
            nodes = Face(axis + side).nodes(g)
            is_fixed = prescribed[nodes]
            if is_fixed.mean() <= 0.5:
                continue
            at_source = np.isclose(model.p_bar[nodes][is_fixed], source)
            (sources if at_source.mean() > 0.5 else sinks).append(axis + side)
    return sources, sinks


def sealing_report(model: Model, r: np.ndarray) -> dict:
    """Whether solid (``r_1 > 0.5``) separates every source face from every sink face."""
    if model.darcy is None:
        return {"checked": False, "reason": "the scene has no pressure load"}
    sources, sinks = pressure_faces(model)
    if not sources or not sinks:
        return {"checked": False, "reason": "the scene lacks a source or a sink face"}
    solid = model.grid.to_field(r[0]) > 0.5
    rep = check_sealing(solid, sources, sinks)
    return {"checked": True, "sealed": bool(rep.sealed), "leak_paths": int(rep.leak_paths),
            "largest_leak_voxels": int(rep.largest_leak_voxels), "vacuum_faces": sources,
            "atmosphere_faces": sinks}


def threshold_volumes(model: Model, r: np.ndarray) -> tuple[np.ndarray, dict]:
    """Material map (grid-shaped) and per-material volume after the 0.5 threshold."""
    g = model.grid
    occupancy = material_occupancy([g.to_field(ri) for ri in r], 0.5)
    mat_map = np.zeros(g.shape, dtype=np.int32)
    volumes = {}
    for k, (occ, sm) in enumerate(zip(occupancy, model.scene.materials, strict=True), start=1):
        mat_map[occ] = k
        volumes[sm.material.name] = {"fraction": float(occ.mean()),
                                     "volume_mm3": float(occ.sum() * g.element_volume)}
    return mat_map, volumes


def save_design_npz(path: Path, model: Model, x: np.ndarray, ev, x_init: np.ndarray, mat_map: np.ndarray) -> None:
    """A run's ``design.npz``: the variables ``x``, the filtered densities ``r``, the material map, the start
    ``x_init`` (all grid-shaped) and the pressure of the evaluation ``ev`` of ``x``."""
    g = model.grid
    fields = lambda a: np.stack([g.to_field(v) for v in a])  # noqa: E731  (flat or grid-shaped per material)
    pressure = ev.p if ev.p.size else np.zeros(g.n_nodes)
    atomic_save_npz(path, x=fields(x), r=fields(ev.r), material_map=mat_map, x_init=fields(x_init),
                    pressure_MPa=np.reshape(pressure, g.node_shape, order="F"),
                    materials=np.array([m.material.name for m in model.scene.materials]))


def write_run(out_dir: str | Path, model: Model, design, settings, x_init: np.ndarray) -> Path:
    """Write the run folder of a finished :class:`fem.optim.optimize.Design`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    g, scene, ev = model.grid, model.scene, design.evaluation
    mat_map, volumes = threshold_volumes(model, ev.r)
    sealing = sealing_report(model, ev.r)
    closing = scene.output.closing_sign if scene.output is not None else 1.0
    names = [m.material.name for m in scene.materials]
    atomic_write_json(out / "config.json", {
        **run_record(scene, settings, x_init), "cost": design.cost.parameters(),
    })
    save_design_npz(out / "design.npz", model, design.x, ev, x_init, mat_map)
    pressure = ev.p if ev.p.size else np.zeros(g.n_nodes)
    hist = out / "history.csv"
    hist.unlink(missing_ok=True)
    if design.history:
        header = list(design.history[0])
        for row in design.history:
            append_csv_row(hist, header, row)
        # the rows hold the design each step began from; the last point is the design returned (the summary's)
        final = {"iteration": design.iterations, "cost": design.cost_value, "SE": ev.strain_energy_mJ,
                 "D": ev.output_displacement_mm, "EL": ev.energy_loss}
        plot_convergence([*design.history, final], out / "convergence.png",
                         title=convergence_title(scene.name, design))
    disp = ev.u.reshape(g.n_nodes, g.dim)
    cell = {f"r_{n}": g.to_field(v) for n, v in zip(names, ev.r, strict=True)}
    cell["material"] = mat_map
    write_grid_vti(out / "design.vti", g, cell, {
        "pressure_MPa": np.reshape(pressure, g.node_shape, order="F"),
        "displacement_mm": np.stack([np.reshape(disp[:, c], g.node_shape, order="F") for c in range(g.dim)], -1),
    })
    plot_design_slices({n: g.to_field(v) for n, v in zip(names, ev.r, strict=True)}, out / "design.png",
                       spacing_mm=g.h, title=f"{scene.name}: filtered fields, mid-y slice")
    result = {
        "scene": scene.name, "status": design.status, "reason": design.reason,
        "cost": design.cost_value, "initial_cost": design.initial_cost, "cost_function": design.cost.parameters(),
        "strain_energy_mJ": ev.strain_energy_mJ,
        "output_displacement_mm": None if scene.output is None else ev.output_displacement_mm,
        "closing_displacement_mm": None if scene.output is None else closing * ev.output_displacement_mm,
        "energy_loss": ev.energy_loss,
        "energy_loss_W": ev.energy_loss_W,
        "structural_strain_energy_mJ": ev.structural_strain_energy_mJ, "spring_energy_mJ": ev.spring_energy_mJ,
        "paper": paper_terms(model, design, x_init),
        "volume_fractions": {n: float(v) for n, v in zip(names, ev.volume_fractions, strict=True)},
        "threshold_volumes": volumes, "sealing": sealing, "iterations": design.iterations,
        "seconds": design.seconds, "seconds_per_iteration": design.seconds / max(design.iterations, 1),
        "seed": settings.seed, "versions": package_versions(),
    }
    atomic_write_json(out / "result.json", json_safe(result))  # a run that failed at once has a NaN cost
    return out


#: A run "returned the initial topology" (the paper's failure) when its topology differs from its start's in fewer
#: than this share of the elements (:func:`topology_change`), or when it is no better than its start (status
#: ``failed``).
RETURNED_INITIAL_BELOW = 0.05


def topology_change(start: np.ndarray, end: np.ndarray) -> float:
    """The share of elements whose topology differs between a start and a design (flat ``x_1``, one order).

    The design's topology is ``x_1 > 0.5``, ``k`` solid elements. A CPPN start is scaled to the volume limit, so
    its values mostly lie below 0.5 (the paper's black-and-white pattern is its shape, not its level): its
    topology is the ``k`` elements of largest ``x_1`` (ties in element order), so that both have ``k`` solid
    elements and the measure is ``2 (k - overlap) / nel``, 0 when the design kept the pattern's shape, about
    ``2 f (1 - f)`` for an unrelated one of solid fraction ``f``. For a uniform start it has no meaning.
    """
    solid = np.asarray(end) > 0.5
    kept = np.zeros(solid.size, dtype=bool)
    kept[np.argsort(-np.asarray(start), kind="stable")[:int(solid.sum())]] = True
    return float(np.mean(kept != solid))


def paper_terms(model: Model, design, x_init: np.ndarray) -> dict:
    """A finished run's design in the paper's terms (:func:`design_paper_terms` of its final analysis, cost kind,
    status, start and history)."""
    return design_paper_terms(model, design.evaluation, design.cost.kind, design.cost.n, design.status, design.x,
                              x_init, design.history)


def design_paper_terms(model: Model, ev, kind: str, n: float, status: str, x: np.ndarray, x_init: np.ndarray,
                       history: list[dict] = ()) -> dict:
    """A design in the paper's terms: its cost (:func:`fem.physics.costs.paper_cost` of the cost ``kind`` and
    exponent ``n``), ``|D| / SE`` of the structure alone, its topology change from the start ``x_init``
    (:func:`topology_change`; both grid-shaped or flat), whether it "returned the initial topology" in the paper's
    sense (:data:`RETURNED_INITIAL_BELOW`, or ``status`` failed), and the first row of ``history`` whose
    ``|D| / SE`` lies in the paper's range (Table 1), with its SE and D (None when none did)."""
    scene = model.scene
    change = topology_change(model.check_design(x_init, "initial design")[0], model.check_design(x)[0])
    out: dict[str, Any] = {"cost": None, "D_over_SE_mm_per_mJ": None, "topology_change": change,
                           "returned_initial_topology": bool(change < RETURNED_INITIAL_BELOW or status == "failed"),
                           "first_in_paper_range": None}
    if scene.output is None:
        return out
    closing = scene.output.closing_sign * ev.output_displacement_mm
    se = ev.structural_strain_energy_mJ
    out["cost"] = paper_cost(kind, n, closing, se, ev.energy_loss_W)
    out["D_over_SE_mm_per_mJ"] = abs(ev.output_displacement_mm) / se if se > 0 else None
    lo, hi = PAPER_D_OVER_SE
    for row in history:
        se_row = row.get("SE_struct")
        if se_row and se_row > 0 and lo <= abs(row["D"]) / se_row <= hi:
            out["first_in_paper_range"] = {"iteration": row["iteration"], "SE_mJ": se_row, "D_mm": row["D"],
                                           "D_over_SE_mm_per_mJ": abs(row["D"]) / se_row}
            break
    return out


#: What each status means, for titles and messages.
STATUS_WORDS = {
    "converged": "converged",
    "max_iter": "stopped at the iteration cap",
    "stalled": "stalled (the cost stopped improving)",
    "diverged": "diverged (the cost kept rising)",
    "failed": "failed",
}

#: The files a run leaves in its folder (:func:`write_run`) and the checkpoint; ``--overwrite`` removes these only.
RUN_FILES = ("config.json", "result.json", "design.npz", "history.csv", "design.vti", "convergence.png",
             "design.png", "checkpoint.npz")


def convergence_title(scene_name: str, design) -> str:
    """``'gripper, cost lin (n = 2): stopped at the iteration cap after 200 iterations'``."""
    cost = design.cost
    words = STATUS_WORDS.get(design.status, design.status)
    return f"{scene_name}, cost {cost.kind} (n = {cost.n:g}): {words} after {design.iterations} iterations"


def design_digest(x: np.ndarray) -> str:
    """A short hash of a design's variables (float64, shape ``(m, nel)``): which start a run took."""
    arr = np.ascontiguousarray(np.asarray(x, dtype=float))
    h = hashlib.sha256(str(arr.shape).encode())
    h.update(arr.tobytes())
    return h.hexdigest()[:16]


def run_record(scene, settings, x_init: np.ndarray) -> dict:
    """What identifies a run: the scene's dictionary, the settings and the initial design's digest."""
    return {"scene": scene.raw, "settings": settings.as_dict(),
            "initial_design": {"sha256": design_digest(x_init), "shape": list(np.shape(x_init))}}


def _differences(old: Any, new: Any, key: str, out: list[tuple[str, Any, Any]]) -> None:
    if isinstance(old, dict) and isinstance(new, dict):
        for k in sorted(set(old) | set(new)):
            _differences(old.get(k, "<absent>"), new.get(k, "<absent>"), f"{key}.{k}" if key else k, out)
    elif old != new:
        out.append((key, old, new))


def _short(value: Any) -> str:
    text = json.dumps(value) if not isinstance(value, str) or value == "<absent>" else repr(value)
    text = text if value != "<absent>" else "absent"
    return text if len(text) <= 40 else text[:37] + "..."


class RunFolder:
    """The folder a run writes to, guarded against overwriting another run.

    Parameters
    ----------
    path : str or Path
        The run folder (created by :meth:`start` if missing).
    overwrite : bool
        Replace a run of other settings (its :data:`RUN_FILES` are removed by :meth:`start`)
        instead of refusing it.
    option : str
        How the folder is named in messages (the command's option).
    """

    def __init__(self, path: str | Path, overwrite: bool = False, option: str = "--out") -> None:
        self.path = Path(path)
        self.overwrite = overwrite
        self.option = option
        self.created: list[Path] = []
        self.started = False
        if self.path.exists() and not self.path.is_dir():
            raise FemError(f"{option} {self.path} is a file, not a folder; give a folder for the run")

    def recorded(self) -> dict | None:
        """The recorded ``config.json``, or None when there is none (a new folder)."""
        cfg = self.path / "config.json"
        if not cfg.is_file():
            return None
        try:
            data = json.loads(cfg.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise FemError(f"{cfg} cannot be read ({type(exc).__name__}: {exc}), so it is unknown which run the "
                           f"folder holds; give a new {self.option}, or --overwrite to replace it") from None
        if not isinstance(data, dict):
            raise FemError(f"{cfg} is not a run's config (not a JSON object); give a new {self.option}, or "
                           "--overwrite to replace it")
        return data

    def check(self, scene, settings, x_init: np.ndarray | None = None) -> None:
        """Refuse a folder that holds another run (scene, settings but ``max_iter``, initial design).

        ``x_init`` None skips the initial design (call again with it once it is known). With
        ``overwrite`` nothing is refused.
        """
        if self.overwrite or not self.path.is_dir():
            return
        recorded = self.recorded()
        new = to_jsonable(run_record(scene, settings, x_init if x_init is not None else np.zeros(0)))
        new = json.loads(json.dumps(new))
        diffs: list[tuple[str, Any, Any]] = []
        if recorded is not None:
            from fem.optim.optimize import comparable_settings

            old = {k: recorded.get(k, "<absent>") for k in ("scene", "settings")}
            if isinstance(old["settings"], dict):
                old["settings"] = comparable_settings(old["settings"])
            _differences(old, {"scene": new["scene"], "settings": comparable_settings(new["settings"])}, "", diffs)
            diffs = [d for d in diffs if d[0] != "settings.max_iter"]  # a larger cap continues the run
            if x_init is not None and isinstance(recorded.get("initial_design"), dict):
                if recorded["initial_design"].get("sha256") != new["initial_design"]["sha256"]:
                    diffs.append(("initial_design", "the recorded start", "another start (--init)"))
        if diffs:
            listed = ", ".join(f"{k} ({_short(a)} -> {_short(b)})" for k, a, b in diffs[:6])
            more = f" and {len(diffs) - 6} more" if len(diffs) > 6 else ""
            raise FemError(f"run folder {self.path} holds another run: {listed}{more} differ; give a new "
                           f"{self.option} for this run, or add --overwrite to replace that one")
        ckpt = self.path / "checkpoint.npz"
        if x_init is not None and settings.optimizer == "mma" and ckpt.is_file():
            from fem.optim.optimize import CORRUPT_CHECKPOINT_FIX, run_fingerprint

            stored = str(read_npz(ckpt, "checkpoint", ["fingerprint"], fix=CORRUPT_CHECKPOINT_FIX)["fingerprint"])
            if stored != run_fingerprint(scene, settings, np.asarray(x_init, dtype=float)):
                raise FemError(f"run folder {self.path} holds the checkpoint of another run (other scene, settings "
                               f"or initial design); give a new {self.option} for this run, or add --overwrite "
                               "to replace that one")

    def finished_result(self, settings) -> dict | None:
        """``result.json`` of a finished run that ``settings`` would not continue, else None.

        A run continues when it stopped at a smaller iteration cap than ``settings.max_iter``;
        NLopt runs keep no checkpoint and always run again.
        """
        ckpt, res = self.path / "checkpoint.npz", self.path / "result.json"
        if settings.optimizer != "mma" or not (ckpt.is_file() and res.is_file()):
            return None
        from fem.optim.optimize import CORRUPT_CHECKPOINT_FIX

        data = read_npz(ckpt, "checkpoint", ["finished", "iteration"], fix=CORRUPT_CHECKPOINT_FIX)
        finished = json.loads(str(data["finished"]))
        if not finished or (finished[0] == "max_iter" and int(data["iteration"]) < settings.max_iter):
            return None
        try:
            return json.loads(res.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return None  # a damaged result: write it again

    def start(self, scene, settings, x_init: np.ndarray) -> None:
        """Create the folder (remembering what was created), clear it with ``overwrite``, record the run."""
        missing = []
        p = self.path
        while not p.exists():
            missing.append(p)
            if p.parent == p:
                break
            p = p.parent
        self.path.mkdir(parents=True, exist_ok=True)
        self.created = list(missing)  # deepest first
        if self.overwrite:
            for name in RUN_FILES:
                (self.path / name).unlink(missing_ok=True)
        self.started = True
        atomic_write_json(self.path / "config.json", run_record(scene, settings, x_init))

    def discard(self) -> None:
        """Undo :meth:`start` for a run that could not start: no checkpoint and no result yet.

        Removes the ``config.json`` it wrote and the folders it created, if they are empty now.
        """
        if not self.started or any((self.path / n).exists() for n in ("checkpoint.npz", "result.json")):
            return
        with contextlib.suppress(OSError):
            (self.path / "config.json").unlink(missing_ok=True)
        for folder in self.created:
            with contextlib.suppress(OSError):
                folder.rmdir()  # only when empty
