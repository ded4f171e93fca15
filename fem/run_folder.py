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
"""

from __future__ import annotations

import platform
import sys
from importlib import metadata
from pathlib import Path

import numpy as np

from fem.analysis import Model
from fem.geometry.voxels import material_occupancy
from fem.io import append_csv_row, atomic_save_npz, atomic_write_json, json_safe
from fem.plots import plot_convergence, plot_design_slices
from fem.sealing import check_sealing
from fem.vtk import write_grid_vti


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
    from fem.selectors import Face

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


def write_run(out_dir: str | Path, model: Model, design, settings, x_init: np.ndarray) -> Path:
    """Write the run folder of a finished :class:`fem.optimize.Design`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    g, scene, ev = model.grid, model.scene, design.evaluation
    fields = lambda a: np.stack([g.to_field(v) for v in a])  # noqa: E731
    mat_map, volumes = threshold_volumes(model, ev.r)
    sealing = sealing_report(model, ev.r)
    closing = scene.output.closing_sign if scene.output is not None else 1.0
    names = [m.material.name for m in scene.materials]
    atomic_write_json(out / "config.json", {
        "scene": scene.raw, "settings": settings.as_dict(), "cost": design.cost.parameters(),
    })
    pressure = ev.p if ev.p.size else np.zeros(g.n_nodes)
    atomic_save_npz(out / "design.npz", x=fields(design.x), r=fields(ev.r), material_map=mat_map,
                    x_init=fields(x_init), pressure_MPa=np.reshape(pressure, g.node_shape, order="F"),
                    materials=np.array(names))
    hist = out / "history.csv"
    hist.unlink(missing_ok=True)
    if design.history:
        header = list(design.history[0])
        for row in design.history:
            append_csv_row(hist, header, row)
        plot_convergence(design.history, out / "convergence.png", title=f"{scene.name}: {design.status}")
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
        "volume_fractions": {n: float(v) for n, v in zip(names, ev.volume_fractions, strict=True)},
        "threshold_volumes": volumes, "sealing": sealing, "iterations": design.iterations,
        "seconds": design.seconds, "seconds_per_iteration": design.seconds / max(design.iterations, 1),
        "seed": settings.seed, "versions": package_versions(),
    }
    atomic_write_json(out / "result.json", json_safe(result))  # a run that failed at once has a NaN cost
    return out
