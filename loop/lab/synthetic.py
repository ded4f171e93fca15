"""Crisp synthetic gripper designs, for tests, benchmarks and demonstrations of the lab.

:func:`pinch_gripper` draws, on any half-model grid (x from the mirror plane),
a sealed vacuum gripper that works by a lever: a membrane (A-30) spans the
chamber under the port, clamped by a stiff mount and side walls (A-95) that
reach the top face; a finger (A-85) hangs from the membrane at ``finger_x_mm``.
The vacuum lifts the membrane most at the mirror plane, the membrane's slope
turns the finger, and its tip closes towards the mirror plane. A hole in the
membrane (``hole_mm``) makes the same design leak.

:func:`write_design_folder` writes a run folder the archive reads
(``config.json``, ``design.npz``, ``result.json`` with SE and D of the crisp
design as :class:`fem.analysis.Model` sees it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["cascade_variables", "pinch_gripper", "write_design_folder"]


def pinch_gripper(grid, finger_x_mm: float = 20.0, finger_t_mm: float = 6.0, membrane_z_mm: float | None = None,
                  membrane_t_mm: float = 6.0, wall_t_mm: float = 6.0, finger_y_mm: tuple[float, float] | None = None,
                  hole_mm: tuple[float, float, float, float] | None = None) -> np.ndarray:
    """Material map (grid-shaped; 1 A-30, 2 A-85, 3 A-95 in the paper's cascade) of a lever pinch gripper.

    Parameters
    ----------
    grid : fem.mesh.grid.Grid
        A 3D half-model grid.
    finger_x_mm, finger_t_mm : float
        Inner face of the finger (distance from the mirror plane) and its thickness.
    membrane_z_mm, membrane_t_mm : float
        Bottom of the membrane (default 60 % of the height) and its thickness.
    wall_t_mm : float
        Thickness of the mount (outer wall) and of the side walls that seal the chamber.
    finger_y_mm : (float, float), optional
        The finger's extent in depth (default: between the side walls).
    hole_mm : (x0, x1, y0, y1), optional
        A hole through the membrane (a leak).
    """
    c = grid.element_centres
    x, y, z = c[:, 0] - grid.origin[0], c[:, 1] - grid.origin[1], c[:, 2] - grid.origin[2]
    lx, ly, lz = grid.lengths
    hx, hy, hz = grid.h
    zb = 0.6 * lz if membrane_z_mm is None else membrane_z_mm

    def band(v, lo, hi, step):  # at least one element thick
        hi = max(hi, lo + step)
        return (v >= lo) & (v < hi)

    walls = (z >= zb) & ((x >= lx - max(wall_t_mm, hx)) | (y < max(wall_t_mm, hy)) | (y >= ly - max(wall_t_mm, hy)))
    membrane = band(z, zb, zb + membrane_t_mm, hz) & ~walls
    y0, y1 = finger_y_mm if finger_y_mm is not None else (max(wall_t_mm, hy), ly - max(wall_t_mm, hy))
    finger = band(x, finger_x_mm, finger_x_mm + finger_t_mm, hx) & (z < zb) & (y >= y0) & (y < y1)
    if hole_mm is not None:
        hx0, hx1, hy0, hy1 = hole_mm
        membrane &= ~(band(x, hx0, hx1, hx) & band(y, hy0, hy1, hy))
    mm = np.zeros(grid.n_elements, dtype=np.int32)
    mm[membrane] = 1
    mm[finger] = 2
    mm[walls] = 3
    return grid.to_field(mm)


def cascade_variables(material_map: np.ndarray, n_materials: int, lo: float = 0.0, hi: float = 1.0) -> np.ndarray:
    """Design variables ``(m, *shape)`` of the cascade that select ``material_map`` (``r_n = [map >= n]``)."""
    return np.stack([np.where(material_map >= n, hi, lo) for n in range(1, n_materials + 1)]).astype(float)


def write_design_folder(folder: str | Path, scene_dict: dict, material_map: np.ndarray, analyse: bool = True,
                        genome: dict | None = None) -> Path:
    """A run folder for a hand-made design (config.json, design.npz, result.json; genome.json if given)."""
    from fem.analysis import Model
    from fem.output.io import atomic_save_npz, atomic_write_json
    from fem.output.run_folder import sealing_report
    from fem.scene import scene_from_dict

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    scene = scene_from_dict(scene_dict)
    g = scene.grid
    x = cascade_variables(material_map, scene.n_materials)
    names = np.array([m.material.name for m in scene.materials])
    atomic_write_json(folder / "config.json", {"scene": scene_dict, "origin": "loop.lab.synthetic"})
    result: dict = {"scene": scene.name, "status": "synthetic", "reason": "hand-made design"}
    r = x
    if analyse:
        model = Model(scene, elastic_solver=("direct", {"precision": "double"}),
                      pressure_solver=("direct", {"precision": "double"}))
        flat = np.stack([g.to_flat(v) for v in x])
        ev = model.evaluate(np.clip(flat, 1e-3, 1.0), gradients=())
        r = np.stack([g.to_field(v) for v in ev.r])
        closing = scene.output.closing_sign if scene.output is not None else 1.0
        result.update({"strain_energy_mJ": ev.strain_energy_mJ,
                       "output_displacement_mm": ev.output_displacement_mm if scene.output else None,
                       "closing_displacement_mm": closing * ev.output_displacement_mm if scene.output else None,
                       "energy_loss": ev.energy_loss, "sealing": sealing_report(model, ev.r)})
    atomic_save_npz(folder / "design.npz", x=x, r=r, material_map=material_map.astype(np.int32), materials=names)
    atomic_write_json(folder / "result.json", result)
    if genome is not None:
        atomic_write_json(folder / "genome.json", genome)
    return folder
