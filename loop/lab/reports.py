"""Grasp reports: pose heatmaps (paper Fig. 4d/e), durability (Fig. 4b2), force versus simulation (Fig. 4c).

Reports read grasp-log rows only (plus the design archive's ``result.json``
for the simulated SE and D). Within one design and object, rows are taken
in cycle order and cut into blocks (a block starts where ``repeat`` does
not grow), so a pose tested twice is two blocks. At the centre pose:

* the **fresh** block is the first centre block (the paper's pose 0);
* the **retest** block is the centre block that starts at cycle
  ``durability_cycles`` (250): the durability retest of :mod:`loop.lab.plan`
  starts exactly there;
* any other centre block is the rotation grid's pose 25.

Fig. 4c. Per design, the fresh centre force ``F`` on one object is fitted by
least squares to the simulated strain energy and output displacement,

.. math::  F \\approx \\beta_0 + \\beta_1\\,SE + \\beta_2\\,D, \\qquad
           R^2 = 1 - \\frac{\\sum (F - \\hat F)^2}{\\sum (F - \\bar F)^2}

(``numpy.linalg.lstsq``), which the paper reports as ``R^2 = 0.192``.
Figures are drawn on a bare Agg figure and written atomically.
"""

from __future__ import annotations

import io
import math
import os
import shutil
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from loop.errors import LoopError
from loop.lab.outputs import created_folders, writing
from loop.lab.plan import PAPER_POSES, ROTATIONS_DEG, TRANSLATIONS_MM
from surrogate.schema import check_design_id

__all__ = ["LinearFit", "block_means", "fit_force", "pose_table", "write_reports"]


@dataclass(frozen=True)
class LinearFit:
    """``F ~ beta . [1, SE, D]`` with its coefficient of determination."""

    beta: tuple[float, ...]
    r2: float
    n: int
    design_ids: tuple[str, ...]
    measured: tuple[float, ...]
    predicted: tuple[float, ...]


@dataclass
class Blocks:
    """Mean force per pose of one design and object."""

    pose_force_N: dict[tuple, list[float]] = field(default_factory=dict)
    fresh_N: float = math.nan
    retest_N: float = math.nan
    pose25_N: float = math.nan


def _pose(r: dict) -> tuple[float, float, float, float]:
    return (float(r["dx_mm"]), float(r["dy_mm"]), float(r["tx_deg"]), float(r["ty_deg"]))


def block_means(rows: Sequence[dict], durability_cycles: int = 250) -> Blocks:
    """Blocks of one design and object (see the module docstring)."""
    out = Blocks()
    by_pose: dict[tuple, list[dict]] = {}
    for r in sorted(rows, key=lambda r: (r["cycle"], r["repeat"])):
        by_pose.setdefault(_pose(r), []).append(r)
    for pose, rs in by_pose.items():
        blocks: list[list[dict]] = []
        for r in rs:
            if not blocks or r["repeat"] <= blocks[-1][-1]["repeat"]:
                blocks.append([])
            blocks[-1].append(r)
        means = [float(np.mean([r["force_N"] for r in b])) for b in blocks]
        if pose != (0.0, 0.0, 0.0, 0.0):
            out.pose_force_N[pose] = means
            continue
        out.fresh_N = means[0]
        retest = next((i for i, b in enumerate(blocks) if i > 0 and b[0]["cycle"] == durability_cycles), None)
        if retest is not None:
            out.retest_N = means[retest]
        others = [m for i, m in enumerate(means) if i not in (0, retest)]
        if others:
            out.pose25_N = others[0]
        out.pose_force_N[pose] = [means[0]] + others
    return out


def pose_table(table: pa.Table, durability_cycles: int = 250) -> dict[tuple[str, str], Blocks]:
    """``(design_id, object) -> Blocks`` of a log table."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in table.to_pylist():
        groups.setdefault((r["design_id"], r["object"]), []).append(r)
    return {k: block_means(v, durability_cycles) for k, v in sorted(groups.items())}


def paper_pose_vector(b: Blocks) -> np.ndarray:
    """Mean force at the 41 paper poses (NaN where untested); pose 0 fresh, pose 25 the rotation centre."""
    out = np.full(len(PAPER_POSES), np.nan)
    for p in PAPER_POSES:
        if p.is_centre:
            out[p.index] = b.fresh_N if p.index == 0 else b.pose25_N
        elif p.as_tuple() in b.pose_force_N:
            out[p.index] = float(np.mean(b.pose_force_N[p.as_tuple()]))
    return out


def fit_force(force: dict[str, float], metrics: dict[str, tuple[float, float]]) -> LinearFit:
    """Least-squares fit ``F ~ b0 + b1 SE + b2 D`` over the designs with both (R^2 NaN below 4 designs)."""
    ids = tuple(sorted(d for d in force if d in metrics and math.isfinite(force[d])
                       and all(math.isfinite(v) for v in metrics[d])))
    y = np.array([force[d] for d in ids])
    if len(ids) < 4:
        return LinearFit((), math.nan, len(ids), ids, tuple(y), tuple(np.full(len(ids), np.nan)))
    A = np.column_stack([np.ones(len(ids)), [metrics[d][0] for d in ids], [metrics[d][1] for d in ids]])
    beta, *_ = np.linalg.lstsq(A, y, rcond=None)
    pred = A @ beta
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum((y - pred) ** 2)) / ss_tot if ss_tot > 0 else math.nan
    return LinearFit(tuple(float(b) for b in beta), r2, len(ids), ids, tuple(float(v) for v in y),
                     tuple(float(v) for v in pred))


# --- figures -------------------------------------------------------------------------------
def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    from fem.output.io import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return atomic_write_bytes(path, buf.getvalue())


def _heatmap(obj: str, designs: list[str], matrix: np.ndarray, path: Path) -> Path:
    fig = _figure(1.2 + 0.45 * len(designs), 9.0)
    ax = fig.add_subplot()
    im = ax.imshow(np.ma.masked_invalid(matrix), aspect="auto", cmap="viridis", interpolation="nearest")
    ax.set_xticks(range(len(designs)), designs, rotation=90, fontsize=7)
    labels = [f"{p.index}: ({p.dx_mm:g}, {p.dy_mm:g}) mm" if p.index < 25 else
              f"{p.index}: ({p.tx_deg:g}, {p.ty_deg:g}) deg" for p in PAPER_POSES]
    ax.set_yticks(range(len(PAPER_POSES)), labels, fontsize=6)
    ax.set_title(f"{obj}: mean retention force per pose (N)")
    fig.colorbar(im, ax=ax, label="force (N)")
    return _save(fig, path)


def _pose_grids(design: str, per_object: dict[str, np.ndarray], path: Path) -> Path:
    fig = _figure(3.2 * len(per_object), 6.0)
    vmax = max([np.nanmax(v) for v in per_object.values() if np.isfinite(v).any()] + [1e-9])
    for col, (obj, vec) in enumerate(per_object.items()):
        for row, (block, ticks, unit) in enumerate(((vec[:25].reshape(5, 5), TRANSLATIONS_MM, "mm"),
                                                   (vec[25:].reshape(4, 4), ROTATIONS_DEG, "deg"))):
            ax = fig.add_subplot(2, len(per_object), row * len(per_object) + col + 1)
            im = ax.imshow(np.ma.masked_invalid(block), origin="lower", cmap="viridis", vmin=0, vmax=vmax)
            ax.set_xticks(range(len(ticks)), [f"{t:g}" for t in ticks], fontsize=7)
            ax.set_yticks(range(len(ticks)), [f"{t:g}" for t in ticks], fontsize=7)
            ax.set_xlabel(("dy" if unit == "mm" else "ty") + f" ({unit})", fontsize=8)
            ax.set_ylabel(("dx" if unit == "mm" else "tx") + f" ({unit})", fontsize=8)
            if row == 0:
                ax.set_title(obj, fontsize=9)
    fig.colorbar(im, ax=fig.axes, label="mean force (N)", shrink=0.8)
    fig.suptitle(f"design {design}: force over the translation and rotation grids")
    return _save(fig, path)


def _durability(obj: str, designs: list[str], fresh: list[float], retest: list[float], path: Path) -> Path:
    fig = _figure(1.5 + 0.5 * len(designs), 3.8)
    ax = fig.add_subplot()
    x = np.arange(len(designs))
    ax.bar(x - 0.2, fresh, 0.4, label="fresh (pose 0)")
    ax.bar(x + 0.2, np.nan_to_num(retest), 0.4, label="after the durability cycles")
    ax.set_xticks(x, designs, rotation=90, fontsize=7)
    ax.set_ylabel("centre force (N)")
    ax.set_title(f"{obj}: centre force before and after cycling")
    ax.legend(fontsize=8)
    return _save(fig, path)


def _scatter(obj: str, fit: LinearFit, path: Path) -> Path:
    fig = _figure(4.2, 4.0)
    ax = fig.add_subplot()
    if fit.n:
        pred = np.array(fit.predicted)
        ax.scatter(pred, fit.measured)
        for d, px, py in zip(fit.design_ids, pred, fit.measured, strict=True):
            ax.annotate(d, (px, py), fontsize=6)
        hi = max(np.nanmax(np.r_[pred, fit.measured]) if np.isfinite(np.r_[pred, fit.measured]).any() else 1, 1e-6)
        ax.plot([0, hi], [0, hi], "k--", lw=0.8)
    ax.set_xlabel("estimated force b0 + b1 SE + b2 D (N)")
    ax.set_ylabel("measured centre force (N)")
    ax.set_title(f"{obj}: R^2 = {fit.r2:.3f} (n = {fit.n}; paper 0.192)")
    return _save(fig, path)


def write_reports(table: pa.Table, out_dir: str | Path, metrics: dict[str, tuple[float, float]] | None = None,
                  objects: Iterable[str] | None = None, durability_cycles: int = 250,
                  fit_object: str = "sphere") -> dict[str, Any]:
    """Write the figures and ``report.json`` for a log table; returns the summary.

    Parameters
    ----------
    table : pyarrow.Table
        Grasp rows (:data:`loop.lab.schema.ARROW_SCHEMA`).
    out_dir : path
        Output folder (created).
    metrics : dict, optional
        ``design_id -> (SE mJ, D mm)`` for the force-versus-simulation fit.
    objects : iterable of str, optional
        Objects to report (default: those in the logs).
    durability_cycles : int
        Start cycle of the durability retest.
    fit_object : str
        Object of the Fig. 4c fit (the paper: the sphere).

    Notes
    -----
    Everything is written into a temporary folder beside ``out_dir`` and then moved in (``report.json``
    last), so a failed report (a full disk, a read-only folder: one :class:`LoopError` line) leaves
    ``out_dir`` as it was, and creates no empty folder. Every design id of the logs must be a design id
    (a file name: :func:`surrogate.schema.check_design_id`), since it names a figure.
    """
    if table.num_rows == 0:
        raise LoopError("reports: the logs hold no rows; import or emulate grasps first")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise LoopError(f"--out {out}: exists and is not a folder; choose a folder for the report")
    created = created_folders(out)
    with writing(out, "--out", created):
        out.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
        try:
            summary = _write_into(stage, out, table, metrics, objects, durability_cycles, fit_object)
            out.mkdir(exist_ok=True)
            names = sorted(p.name for p in stage.iterdir())
            for name in [n for n in names if n != "report.json"] + ["report.json"]:  # report.json last: complete
                os.replace(stage / name, out / name)
        finally:
            shutil.rmtree(stage, ignore_errors=True)
    return summary


def _write_into(stage: Path, out: Path, table: pa.Table, metrics: dict[str, tuple[float, float]] | None,
                objects: Iterable[str] | None, durability_cycles: int, fit_object: str) -> dict[str, Any]:
    """Write the figures and ``report.json`` into ``stage``; the summary names them as they will be in ``out``."""
    from fem.output.io import atomic_write_json

    blocks = pose_table(table, durability_cycles)
    designs = sorted({d for d, _ in blocks})
    for d in designs:
        check_design_id(d, "report: design_id of the logs", LoopError)
    objs = list(objects) if objects is not None else sorted({o for _, o in blocks})
    summary: dict[str, Any] = {"designs": designs, "objects": objs, "figures": [], "per_design": {}}

    def figure(path: Path) -> str:
        return str(out / path.name)

    vectors = {k: paper_pose_vector(b) for k, b in blocks.items()}
    for obj in objs:
        mat = np.column_stack([vectors.get((d, obj), np.full(41, np.nan)) for d in designs])
        summary["figures"].append(figure(_heatmap(obj, designs, mat, stage / f"heatmap_{obj}.png")))
        fresh = [blocks[(d, obj)].fresh_N if (d, obj) in blocks else math.nan for d in designs]
        retest = [blocks[(d, obj)].retest_N if (d, obj) in blocks else math.nan for d in designs]
        if any(math.isfinite(v) for v in retest):
            summary["figures"].append(figure(_durability(obj, designs, fresh, retest,
                                                         stage / f"durability_{obj}.png")))
    for d in designs:
        per_obj = {o: vectors[(d, o)] for o in objs if (d, o) in vectors}
        if per_obj:
            summary["figures"].append(figure(_pose_grids(d, per_obj, stage / f"poses_{d}.png")))
        summary["per_design"][d] = {
            o: {"fresh_centre_N": _num(blocks[(d, o)].fresh_N), "retest_centre_N": _num(blocks[(d, o)].retest_N),
                "best_pose_N": _num(np.nanmax(vectors[(d, o)]) if np.isfinite(vectors[(d, o)]).any() else math.nan),
                "pose_mean_N": [_num(v) for v in vectors[(d, o)]]}
            for o in objs if (d, o) in blocks}
    if metrics is not None:
        force = {d: blocks[(d, fit_object)].fresh_N for d in designs if (d, fit_object) in blocks}
        fit = fit_force(force, metrics)
        summary["figures"].append(figure(_scatter(fit_object, fit, stage / f"force_vs_simulation_{fit_object}.png")))
        summary["fit"] = {"object": fit_object, "beta": [_num(b) for b in fit.beta], "r2": _num(fit.r2), "n": fit.n,
                          "designs": list(fit.design_ids), "paper_r2": 0.192}
    atomic_write_json(stage / "report.json", summary)
    return summary


def _num(v: float) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None
