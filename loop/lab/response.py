"""The actuated response of a design, written to its run folder for the surrogate.

:class:`loop.lab.virtual.GraspModel` without any object: the thresholded
design mirrored to the whole gripper (:class:`loop.lab.mechanics.GripperMechanics`),
its Darcy leak ratio and the vacuum left at the gripper, the free response per
kPa, and the collapsed state (the free response at the gripper's vacuum, its
chamber stopped by the mounting plate), and the exposed surface of the whole
gripper, undeformed and in that collapsed state. These are what a simulation of the
printed gripper says before any object is involved; the grasp itself (contact
with the object, friction, pull-out, wear, noise) is left to the rig and to the
surrogate that learns it. :mod:`surrogate.response` documents the file and
turns it into model inputs.

A run folder's response is ``response.npz`` (the surface) and ``response.json``
(the scalars, written last: it marks the pair complete). It is current when the
json's version and settings (the vacuum set point and the lab settings the
mechanics uses) match and the npz is there; :func:`ensure_responses` rewrites
only the others, each file with an atomic write.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from fem.io import atomic_save_npz, atomic_write_json
from loop.errors import LoopError
from loop.lab.archive import ArchivedDesign, DesignArchive
from loop.lab.virtual_config import VirtualLabConfig
from surrogate.response import RESPONSE_FILE, RESPONSE_VERSION, SURFACE_FILE

__all__ = ["design_response", "ensure_responses", "response_settings"]

#: Lab settings the response depends on.
_SETTINGS = ("stiffness_scale", "collapse_contact", "max_collapse_nodes", "collapse_stroke_mm", "leak_half_ratio",
             "contact_stiffness_N_per_mm3", "contact_margin_mm", "relinearisations")


def response_settings(config: VirtualLabConfig, vacuum_set_kPa: float) -> dict:
    """The settings a response was computed with (a file with others is stale)."""
    cfg = asdict(config)
    return {"vacuum_set_kPa": float(vacuum_set_kPa), **{k: cfg[k] for k in _SETTINGS}}


def design_response(design: ArchivedDesign, config: VirtualLabConfig | None = None,
                    vacuum_set_kPa: float = -74.0) -> tuple[dict, dict[str, np.ndarray]]:
    """The actuated response of one design: the content of its ``response.json`` and ``response.npz``.

    Parameters
    ----------
    design : ArchivedDesign
    config : VirtualLabConfig, optional
        The lab settings of the mechanics (default the lab's defaults).
    vacuum_set_kPa : float
        Vacuum set point (negative gauge pressure, kPa).

    Returns
    -------
    summary : dict
        The scalars (:mod:`surrogate.response`).
    surface : dict of ndarray
        ``points_mm`` ``(n, 3)`` and ``displacement_mm`` ``(n, 3)`` (collapsed state) of the whole
        gripper's exposed surface nodes (the half model and its mirror image), their tributary
        ``area_mm2`` ``(n,)``, the gripper's ``axis_mm`` ``(x, y)`` and the grid's ``step_mm``.
    """
    from loop.lab.virtual import GraspModel

    if not vacuum_set_kPa < 0:
        raise LoopError(f"vacuum_set_kPa must be negative (gauge vacuum), got {vacuum_set_kPa}")
    cfg = config or VirtualLabConfig()
    model = GraspModel(design, cfg, {}, [float(vacuum_set_kPa)])
    mech = model.mech
    g = mech.grid
    surface = {"points_mm": np.zeros((0, 3)), "displacement_mm": np.zeros((0, 3)), "area_mm2": np.zeros(0),
               "axis_mm": np.asarray(model.axis, dtype=float), "step_mm": np.asarray(float(min(g.h)))}
    if mech.empty:
        stroke, leak = 0.0, 0.0
    else:
        u = model.u_state.reshape(-1, 3)[model.surf.nodes]
        stroke = float(np.linalg.norm(u, axis=1).max())
        leak = float(mech.leak_ratio)
        x, a = model.surf.coords, np.linalg.norm(model.surf.area_mm2, axis=1)
        if mech.mirrored:
            m = np.array([-1.0, 1.0, 1.0])
            x, u, a = np.vstack([x, x * m]), np.vstack([u, u * m]), np.concatenate([a, a])
        surface.update(points_mm=x, displacement_mm=u, area_mm2=a)
    summary = {"version": RESPONSE_VERSION, "vacuum_set_kPa": float(vacuum_set_kPa), "leak_ratio": leak,
            "vacuum_at_gripper_kPa": float(model.vacuum_at_gripper[float(vacuum_set_kPa)]),
            "stroke_per_kPa_mm": float(mech.stroke_per_kPa_mm) if not mech.empty else 0.0,
            "collapsed_stroke_mm": stroke, "collapse_nodes": int(model.n_collapse),
            "dropped_elements": int(mech.dropped_elements),
            "settings": response_settings(cfg, vacuum_set_kPa)}
    return summary, surface


def _current(path: Path, settings: dict) -> bool:
    if not (path.parent / SURFACE_FILE).is_file():
        return False
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(data, dict) and data.get("version") == RESPONSE_VERSION and data.get("settings") == settings


def ensure_responses(run_dirs: Sequence[str | Path], config: VirtualLabConfig | None = None,
                     vacuum_set_kPa: float = -74.0, progress: Callable[[int, int], None] | None = None) -> int:
    """Write the response into every run folder whose files are missing or stale; returns how many were written.

    Parameters
    ----------
    run_dirs : sequence of path
        Run folders (each with ``config.json`` and ``design.npz``).
    config, vacuum_set_kPa :
        As :func:`design_response`.
    progress : callable, optional
        Called as ``progress(done, total)`` after each folder.
    """
    cfg = config or VirtualLabConfig()
    settings = response_settings(cfg, vacuum_set_kPa)
    written = 0
    dirs = [Path(d) for d in run_dirs]
    for k, d in enumerate(dirs, start=1):
        if not _current(d / RESPONSE_FILE, settings):
            design = DesignArchive(d.parent).load(d.name)
            summary, surface = design_response(design, cfg, vacuum_set_kPa)
            atomic_save_npz(d / SURFACE_FILE, **surface)
            atomic_write_json(d / RESPONSE_FILE, summary)
            written += 1
        if progress is not None:
            progress(k, len(dirs))
    return written
