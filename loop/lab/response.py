"""The actuated response of a design, written to its run folder for the surrogate.

:class:`loop.lab.virtual.GraspModel` without any object: the thresholded
design mirrored to the whole gripper (:class:`loop.lab.mechanics.GripperMechanics`),
its Darcy leak ratio and the vacuum left at the gripper, the free response per
kPa, and the collapsed state (the free response at the gripper's vacuum, its
chamber stopped by the mounting plate), and the exposed surface of the whole
gripper, undeformed and in that collapsed state, with the normal compliance of
its patches: the surface nodes are merged into at most :data:`PATCHES` clusters
(as the lab merges contact candidates) and each gets
:math:`c = n^T Z^s n` (mm/N) at its representative node, :math:`n` the unit
area normal and :math:`Z^s` the symmetric half model's compliance (three
solves a patch with the existing factor), a node the value of its nearest
representative. These are what a simulation of the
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

from fem.output.io import atomic_save_npz, atomic_write_json
from loop.errors import LoopError
from loop.lab.archive import ArchivedDesign, load_run_folder
from loop.lab.outputs import writing
from loop.lab.virtual_config import VirtualLabConfig
from surrogate.response import RESPONSE_FILE, RESPONSE_VERSION, SURFACE_FILE

__all__ = ["PATCHES", "design_response", "ensure_responses", "response_settings"]

#: Largest number of surface patches whose compliance is computed.
PATCHES = 80

#: Lab settings the response depends on.
_SETTINGS = ("stiffness_scale", "collapse_contact", "max_collapse_nodes", "collapse_stroke_mm", "leak_half_ratio",
             "contact_stiffness_N_per_mm3", "contact_margin_mm", "relinearisations")


def response_settings(config: VirtualLabConfig, vacuum_set_kPa: float) -> dict:
    """The settings a response was computed with (a file with others is stale)."""
    cfg = asdict(config)
    return {"vacuum_set_kPa": float(vacuum_set_kPa), "patches": PATCHES, **{k: cfg[k] for k in _SETTINGS}}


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
        ``area_mm2`` ``(n,)``, their normal ``compliance_mm_per_N`` ``(n,)``, the gripper's ``axis_mm``
        ``(x, y)`` and the grid's ``step_mm``.
    """
    from loop.lab.virtual import GraspModel, cluster_nodes

    if not vacuum_set_kPa < 0:
        raise LoopError(f"vacuum_set_kPa must be negative (gauge vacuum), got {vacuum_set_kPa}")
    cfg = config or VirtualLabConfig()
    model = GraspModel(design, cfg, {}, [float(vacuum_set_kPa)])
    mech = model.mech
    g = mech.grid
    surface = {"points_mm": np.zeros((0, 3)), "displacement_mm": np.zeros((0, 3)), "area_mm2": np.zeros(0),
               "compliance_mm_per_N": np.zeros(0), "axis_mm": np.asarray(model.axis, dtype=float),
               "step_mm": np.asarray(float(min(g.h)))}
    patches = 0
    if mech.empty:
        stroke, leak = 0.0, 0.0
    else:
        u = model.u_state.reshape(-1, 3)[model.surf.nodes]
        stroke = float(np.linalg.norm(u, axis=1).max())
        leak = float(mech.leak_ratio)
        surf = model.surf
        x, a = surf.coords, np.linalg.norm(surf.area_mm2, axis=1)
        rep, _ = cluster_nodes(x, np.zeros(x.shape[0]), surf.area_mm2, PATCHES, float(min(g.h)))
        zs, _ = mech.half_compliance(surf.nodes[rep], antisymmetric=False)
        normal = surf.area_mm2[rep] / np.maximum(a[rep], 1e-12)[:, None]
        blocks = zs.reshape(rep.size, 3, rep.size, 3)[np.arange(rep.size), :, np.arange(rep.size), :]
        c_rep = np.abs(np.einsum("ia,iab,ib->i", normal, blocks, normal))
        nearest = np.argmin(((x[:, None, :] - x[rep][None, :, :]) ** 2).sum(axis=2), axis=1)
        c = c_rep[nearest]
        patches = int(rep.size)
        if mech.mirrored:
            m = np.array([-1.0, 1.0, 1.0])
            x, u, a, c = np.vstack([x, x * m]), np.vstack([u, u * m]), np.concatenate([a, a]), np.concatenate([c, c])
        surface.update(points_mm=x, displacement_mm=u, area_mm2=a, compliance_mm_per_N=c)
    summary = {"version": RESPONSE_VERSION, "vacuum_set_kPa": float(vacuum_set_kPa), "leak_ratio": leak,
            "vacuum_at_gripper_kPa": float(model.vacuum_at_gripper[float(vacuum_set_kPa)]),
            "stroke_per_kPa_mm": float(mech.stroke_per_kPa_mm) if not mech.empty else 0.0,
            "collapsed_stroke_mm": stroke, "collapse_nodes": int(model.n_collapse), "patches": patches,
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
            design = load_run_folder(d)
            summary, surface = design_response(design, cfg, vacuum_set_kPa)
            with writing(d, "run folder"):
                atomic_save_npz(d / SURFACE_FILE, **surface)
                atomic_write_json(d / RESPONSE_FILE, summary)  # last: marks the pair complete
            written += 1
        if progress is not None:
            progress(k, len(dirs))
    return written
