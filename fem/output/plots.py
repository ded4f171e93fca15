"""Convergence and design plots for run folders (PNG, written atomically).

Figures are drawn on a bare :class:`matplotlib.figure.Figure` with the Agg
canvas, never through ``pyplot``: no display is needed, no backend is
switched and no global figure state is left behind. Each plot has a builder
that returns the figure (:func:`convergence_figure`, :func:`design_slices_figure`:
what tests and notebooks inspect) and a writer that saves it as a PNG
(:func:`plot_convergence`, :func:`plot_design_slices`).
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import BoundaryNorm, ListedColormap
from matplotlib.figure import Figure

from fem.errors import FemError
from fem.output.io import atomic_write_bytes

__all__ = ["CONVERGENCE_METRICS", "convergence_figure", "design_slices_figure", "material_map", "plot_convergence",
           "plot_design_slices"]

#: Panels of :func:`plot_convergence`, top to bottom: history key and axis label (strain energy in mJ,
#: output displacement in mm; the energy loss is in the Darcy model's own units).
CONVERGENCE_METRICS: tuple[tuple[str, str], ...] = (
    ("cost", "cost"),
    ("SE", "SE (mJ)"),
    ("D", "D (mm)"),
    ("EL", "EL"),
    ("change", "max change"),
)

_ITERATION_KEYS = ("iteration", "iter", "it")


def _save(fig: Figure, path: str | os.PathLike[str], dpi: int) -> Path:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return atomic_write_bytes(path, buf.getvalue())


def _columns(history: Mapping[str, Sequence[Any]] | Sequence[Mapping[str, Any]]) -> dict[str, list[Any]]:
    if isinstance(history, Mapping):
        cols = {str(k): list(v) for k, v in history.items()}
        lengths = {len(v) for v in cols.values()}
        if len(lengths) > 1:
            raise FemError(f"convergence history columns differ in length: { {k: len(v) for k, v in cols.items()} }")
        return cols
    rows = list(history)
    keys: list[str] = []
    for row in rows:
        keys += [str(k) for k in row if str(k) not in keys]
    return {k: [row.get(k) for row in rows] for k in keys}


def _floats(values: list[Any], name: str) -> np.ndarray:
    out = np.empty(len(values))
    for i, v in enumerate(values):
        if v is None or v == "":
            out[i] = np.nan
            continue
        try:
            out[i] = float(v)
        except (TypeError, ValueError):
            raise FemError(f"convergence history {name!r} entry {i} is {v!r}, not a number") from None
    return out


def _find(cols: Mapping[str, list[Any]], key: str) -> str | None:
    if key in cols:
        return key
    lower = {k.lower(): k for k in cols}
    return lower.get(key.lower())


def convergence_figure(
    history: Mapping[str, Sequence[float]] | Sequence[Mapping[str, Any]],
    metrics: Sequence[tuple[str, str]] = CONVERGENCE_METRICS,
    *,
    title: str | None = None,
) -> Figure:
    """The figure of cost, SE, D, EL and change against iteration, one panel each, shared x.

    Parameters
    ----------
    history : mapping of str to list, or list of mappings
        Columns (``{'cost': [...], ...}``) or rows (as from
        :func:`fem.output.io.read_csv_rows`). The x values are the ``iteration``
        column (or ``iter``, ``it``), else 1, 2, .... Keys match exactly,
        then case-insensitively; None or empty cells are gaps (NaN).
    metrics : sequence of (key, label)
        Panels to draw, top to bottom; keys missing from ``history`` are
        left out. Panels whose values are all positive and span over two
        decades use a log scale (typically ``change``).
    title : str, optional
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure
        One axes per panel (``fig.axes``, top to bottom), each with one line
        of the metric against iteration, the label as y label and the last
        finite value in its title; the bottom axes has the x label
        ``iteration``. 7 inches wide, 1.6 inches per panel plus 0.8.

    Raises
    ------
    FemError
        When none of the metrics is in the history, or the history is empty.
    """
    cols = _columns(history)
    n = max((len(v) for v in cols.values()), default=0)
    if n == 0:
        raise FemError("convergence history is empty; nothing to plot")
    it_key = next((k for k in (_find(cols, c) for c in _ITERATION_KEYS) if k), None)
    x = _floats(cols[it_key], it_key) if it_key else np.arange(1, n + 1, dtype=float)
    panels = [(k, label) for key, label in metrics if (k := _find(cols, key)) is not None]
    if not panels:
        raise FemError(f"convergence history has none of {[k for k, _ in metrics]}; its columns are {list(cols)}")

    fig = Figure(figsize=(7.0, 1.6 * len(panels) + 0.8), layout="constrained")
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (key, label) in zip(axes, panels, strict=True):
        y = _floats(cols[key], key)
        ax.plot(x, y, marker="." if n <= 60 else None, linewidth=1.2)
        finite = y[np.isfinite(y)]
        if finite.size and finite.min() > 0 and finite.max() / finite.min() > 100:
            ax.set_yscale("log")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        if finite.size:
            ax.set_title(f"{key}: last {finite[-1]:.4g}", fontsize=8, loc="right")
    axes[-1].set_xlabel("iteration")
    if title:
        fig.suptitle(title)
    return fig


def plot_convergence(
    history: Mapping[str, Sequence[float]] | Sequence[Mapping[str, Any]],
    path: str | os.PathLike[str],
    metrics: Sequence[tuple[str, str]] = CONVERGENCE_METRICS,
    *,
    title: str | None = None,
    dpi: int = 100,
) -> Path:
    """Write :func:`convergence_figure` of ``history`` to the PNG ``path`` (atomically); return the path.

    ``dpi`` is the resolution (the figure is 7 inches wide). ``history``, ``metrics``, ``title`` and the
    :class:`~fem.errors.FemError` raised for an empty or unknown history are those of
    :func:`convergence_figure`; nothing is written then.
    """
    return _save(convergence_figure(history, metrics, title=title), path, dpi)


def material_map(fields: Sequence[np.ndarray], threshold: float = 0.5) -> np.ndarray:
    """Material index per element from cascaded variables: 0 for void, ``k`` for material ``k``.

    Follows the multi-material cascade (:func:`fem.cad.voxels.material_occupancy`):
    ``r_1`` decides solid or void, each further variable switches to the next material.
    """
    from fem.cad.voxels import material_occupancy

    occupancy = material_occupancy(fields, threshold)
    out = np.zeros(occupancy[0].shape, dtype=np.int32)
    for k, occ in enumerate(occupancy, start=1):
        out[occ] = k
    return out


def _slice(field: np.ndarray, dim: int) -> np.ndarray:
    """The (x, z) array shown: the field itself in 2D, its mid-y slice in 3D."""
    return field if dim == 2 else field[:, field.shape[1] // 2, :]


def design_slices_figure(
    fields: Mapping[str, np.ndarray],
    *,
    materials: Sequence[str] | None = None,
    spacing_mm: Sequence[float] | None = None,
    threshold: float = 0.5,
    title: str | None = None,
) -> Figure:
    """The figure of each design field and a material map, x horizontal and z up.

    Parameters
    ----------
    fields : mapping of str to ndarray
        Element fields, all of shape ``(nx, nz)`` (2D, drawn as they are) or
        all ``(nx, ny, nz)`` (3D, drawn at the mid-y slice ``j = ny // 2``).
    materials : sequence of str, optional
        Fields that are material densities, for the material map; all by
        default.
    spacing_mm : sequence of float, optional
        Element sizes, one per axis, to draw in mm (with equal aspect);
        element indices otherwise.
    threshold : float, optional
        Density at or below which an element counts as void in the map.
    title : str, optional
        Figure title; by default it names the slice.

    Returns
    -------
    matplotlib.figure.Figure
        One image axes per field, in the order of ``fields``, then the
        material map (0 void, ``k`` the ``k``-th of ``materials``), each with
        a colour bar. Each image holds the (x, z) slice transposed (rows are
        z) with ``origin='lower'``, so z points up; its extent is the grid in
        mm (``spacing_mm``) or in elements. A field within [0, 1] has colour
        limits (0, 1), any other its own minimum and maximum. 3.2 inches per
        panel wide (at most 18).

    Raises
    ------
    FemError
        For no fields, fields of different shapes or of neither 2 nor 3
        axes, unknown ``materials``, or a ``spacing_mm`` of the wrong length
        or with a non-positive entry.
    """
    if not fields:
        raise FemError("plot_design_slices needs at least one field")
    arrays = {str(k): np.asarray(v, dtype=float) for k, v in fields.items()}
    shapes = {a.shape for a in arrays.values()}
    if len(shapes) != 1:
        raise FemError(f"design fields must share one shape, got { {k: a.shape for k, a in arrays.items()} }")
    shape = shapes.pop()
    dim = len(shape)
    if dim not in (2, 3):
        raise FemError(f"design fields must be 2D (nx, nz) or 3D (nx, ny, nz), got shape {shape}")
    names = list(arrays) if materials is None else list(materials)
    unknown = [m for m in names if m not in arrays]
    if unknown:
        raise FemError(f"materials {unknown} are not among the fields {list(arrays)}")
    if spacing_mm is not None and len(spacing_mm) != dim:
        raise FemError(f"spacing_mm needs {dim} entries, got {list(spacing_mm)}")
    if spacing_mm is not None and not all(math.isfinite(h) and h > 0 for h in spacing_mm):
        raise FemError(f"spacing_mm entries must be positive, got {list(spacing_mm)}")
    hx, hz = (1.0, 1.0) if spacing_mm is None else (spacing_mm[0], spacing_mm[-1])
    nx, nz = shape[0], shape[-1]
    extent = (0.0, nx * hx, 0.0, nz * hz)
    unit = "mm" if spacing_mm is not None else "element"

    panels = [(name, _slice(a, dim)) for name, a in arrays.items()]
    ncol = len(panels) + 1
    width = min(3.2 * ncol, 18.0)
    aspect_h = max(1.2, min(3.2 * (nz * hz) / (nx * hx), 6.0))
    fig = Figure(figsize=(width, aspect_h + 1.2), layout="constrained")
    axes = fig.subplots(1, ncol, squeeze=False)[0]
    for ax, (name, img) in zip(axes, panels, strict=False):
        lo, hi = np.nanmin(img), np.nanmax(img)
        vmin, vmax = (0.0, 1.0) if lo >= 0 and hi <= 1 else (lo, hi if hi > lo else lo + 1)
        im = ax.imshow(
            img.T,
            origin="lower",
            extent=extent,
            cmap="viridis",
            vmin=vmin,
            vmax=vmax,
            interpolation="nearest",
            aspect="equal",
        )
        fig.colorbar(im, ax=ax, shrink=0.8)
        ax.set_title(name)

    mats = material_map([_slice(arrays[m], dim) for m in names], threshold)
    colors = ["#ffffff"] + [f"C{i % 10}" for i in range(len(names))]
    cmap = ListedColormap(colors)
    norm = BoundaryNorm(np.arange(len(colors) + 1) - 0.5, cmap.N)
    ax = axes[-1]
    im = ax.imshow(mats.T, origin="lower", extent=extent, cmap=cmap, norm=norm, interpolation="nearest", aspect="equal")
    bar = fig.colorbar(im, ax=ax, shrink=0.8, ticks=np.arange(len(colors)))
    bar.ax.set_yticklabels(["void", *names])
    ax.set_title(f"material map (> {threshold:g})")
    for a in axes:
        a.set_xlabel(f"x ({unit})")
        a.set_ylabel(f"z ({unit})")
    if title is None:
        title = "2D design" if dim == 2 else f"mid-y slice j = {shape[1] // 2} of {shape[1]}"
    fig.suptitle(title)
    return fig


def plot_design_slices(
    fields: Mapping[str, np.ndarray],
    path: str | os.PathLike[str],
    *,
    materials: Sequence[str] | None = None,
    spacing_mm: Sequence[float] | None = None,
    threshold: float = 0.5,
    title: str | None = None,
    dpi: int = 100,
) -> Path:
    """Write :func:`design_slices_figure` of ``fields`` to the PNG ``path`` (atomically); return the path.

    ``dpi`` is the resolution. The other keywords, and the :class:`~fem.errors.FemError` raised for fields
    that cannot be drawn, are those of :func:`design_slices_figure`; nothing is written then.
    """
    fig = design_slices_figure(fields, materials=materials, spacing_mm=spacing_mm, threshold=threshold, title=title)
    return _save(fig, path, dpi)
