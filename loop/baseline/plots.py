"""Pictures of a baseline set: pattern, per-design overview, the set's sheet, the Pareto plot.

The overview follows the paper's Table 1 (initial CPPN pattern, optimised
topology, reconstructed design), drawn at the mid-y slice with x horizontal
and z up, in mm. Colours follow the paper's Figure 2: grey A-30, light blue
A-85, dark blue A-95 (:data:`fem.cad.meshes.PALETTE`, in cascade order).
The topology panel tints each element with the colour of the material its
selector variables pick, faded to white by ``1 - r1``, so grey
intermediate densities stay visible; the reconstruction is the thresholded
material map. Figures use a bare :class:`matplotlib.figure.Figure` (no pyplot).
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure

from fem.output.io import atomic_write_bytes
from loop.errors import LoopError

__all__ = ["material_colors", "plot_overview", "plot_pareto", "plot_pattern", "plot_sheet", "tinted_topology"]

#: The paper's material colours (Figure 2), one per material in cascade order.
_PAPER_COLORS = ("#A0A0A0", "#8CC8F0", "#1E50A0", "#E0A040", "#60B060", "#C05050")
SUCCESS = ("converged", "max_iter", "stalled")


def _save(fig: Figure, path: str | os.PathLike[str], dpi: int = 100) -> Path:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return atomic_write_bytes(path, buf.getvalue())


def material_colors(n: int) -> np.ndarray:
    """RGB rows of the first ``n`` material colours."""
    return np.array([to_rgb(_PAPER_COLORS[k % len(_PAPER_COLORS)]) for k in range(n)])


def _mid(a: np.ndarray) -> np.ndarray:
    """The (x, z) slice shown: the field itself in 2D, the mid-y slice in 3D."""
    return a if a.ndim == 2 else a[:, a.shape[1] // 2, :]


def tinted_topology(r: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """RGB image ``(nx, nz, 3)`` of a 2D slice of ``r`` (``(m, nx, nz)``): material colour faded by ``r1``."""
    m = r.shape[0]
    k = np.zeros(r.shape[1:], dtype=int)  # material picked by the selectors, ignoring r1
    chain = np.ones(r.shape[1:], dtype=bool)
    for n in range(1, m):
        chain &= r[n] > threshold
        k += chain
    rgb = material_colors(m)[k]
    r1 = np.clip(r[0], 0.0, 1.0)[..., None]
    return 1.0 - r1 * (1.0 - rgb)


def _map_rgb(material_map: np.ndarray, m: int) -> np.ndarray:
    colors = np.vstack([np.ones(3), material_colors(m)])
    return colors[np.clip(material_map, 0, m)]


def _extent(shape: tuple[int, int], spacing: Sequence[float]) -> tuple[float, float, float, float]:
    return (0.0, shape[0] * spacing[0], 0.0, shape[1] * spacing[-1])


def plot_pattern(pat: np.ndarray, path: str | os.PathLike[str], grid: Any, title: str = "") -> Path:
    """The initial 2D pattern ``(nx, nz)`` in grey (black = 1, solid), x horizontal, z up."""
    pat = np.asarray(pat, dtype=float)
    fig = Figure(figsize=(3.2, 4.6), layout="constrained")
    ax = fig.subplots()
    im = ax.imshow(pat.T, origin="lower", extent=_extent(pat.shape, grid.h), cmap="gray_r", vmin=0.0,
                   vmax=max(1.0, float(pat.max())), interpolation="nearest")
    fig.colorbar(im, ax=ax, shrink=0.8)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    if title:
        ax.set_title(title, fontsize=9)
    return _save(fig, path)


def _design_images(ddir: Path) -> tuple[list[np.ndarray], list[str], dict, tuple[float, ...]]:
    npz, res, cfg = ddir / "design.npz", ddir / "result.json", ddir / "config.json"
    if not (npz.is_file() and res.is_file() and cfg.is_file()):
        raise LoopError(f"{ddir} is not a finished run folder (design.npz, result.json, config.json)")
    with np.load(npz) as data:
        x_init, r, mat = data["x_init"], data["r"], data["material_map"]
        names = [str(n) for n in data["materials"]]
    h = json.loads(cfg.read_text())["scene"]["grid"]["element_size_mm"]
    spacing = tuple(float(v) for v in h) if isinstance(h, list) else (float(h),) * mat.ndim
    m = r.shape[0]
    r_mid = np.stack([_mid(v) for v in r])
    images = [_mid(x_init[0]), tinted_topology(r_mid), _map_rgb(_mid(mat), m)]
    return images, names, json.loads(res.read_text()), spacing


def _draw_row(axes: Sequence[Any], images: list[np.ndarray], spacing: Sequence[float]) -> None:
    ext = _extent(images[0].shape[:2], spacing)
    axes[0].imshow(images[0].T, origin="lower", extent=ext, cmap="gray_r", vmin=0.0,  # black: its maximum
                   vmax=max(float(images[0].max()), 1e-12), interpolation="nearest")
    for ax, img in zip(axes[1:], images[1:], strict=True):
        ax.imshow(np.transpose(img, (1, 0, 2)), origin="lower", extent=ext, interpolation="nearest")


def plot_overview(ddir: str | os.PathLike[str], path: str | os.PathLike[str]) -> Path:
    """Initial pattern, optimised topology ``r1`` (tinted by material) and the thresholded material map."""
    ddir = Path(ddir)
    images, names, res, spacing = _design_images(ddir)
    fig = Figure(figsize=(7.5, 4.8), layout="constrained")
    axes = fig.subplots(1, 3)
    _draw_row(axes, images, spacing)
    titles = (f"initial x_1 (0 to {images[0].max():.2g})", "topology r_1", "reconstructed (> 0.5)")
    for ax, t in zip(axes, titles, strict=True):
        ax.set_title(t, fontsize=9)
        ax.set_xlabel("x (mm)")
    axes[0].set_ylabel("z (mm)")
    handles = [_patch(c, n) for c, n in zip(material_colors(len(names)), names, strict=True)]
    axes[2].legend(handles=handles, fontsize=7, loc="upper right")
    d = res.get("output_displacement_mm")
    fig.suptitle(f"{ddir.name}: {res['status']}, SE {res['strain_energy_mJ']:.4g} mJ, "
                 f"D {'-' if d is None else format(d, '.4g')} mm, EL {res['energy_loss']:.4g}", fontsize=10)
    return _save(fig, path)


def _patch(color: Any, label: str) -> Any:
    from matplotlib.patches import Patch

    return Patch(facecolor=color, edgecolor="k", label=label)


def plot_sheet(set_dir: str | os.PathLike[str], designs: Sequence[int], path: str | os.PathLike[str],
               title: str = "", per_band: int = 10) -> Path | None:
    """All finished designs of a set, the paper's Table 1 turned sideways: one column per design.

    Rows: initial pattern, topology, reconstruction; bands of ``per_band`` designs.
    Returns None when no design is finished.
    """
    set_dir = Path(set_dir)
    items = []
    for d in designs:
        ddir = set_dir / f"design_{d:02d}"
        if (ddir / "result.json").is_file() and (ddir / "design.npz").is_file():
            items.append((d, *_design_images(ddir)))
    if not items:
        return None
    ncol = min(per_band, len(items))
    bands = -(-len(items) // ncol)
    nx, nz = items[0][1][0].shape
    spacing = items[0][4]
    cell_h = 1.0 * (nz * spacing[-1]) / (nx * spacing[0])
    fig = Figure(figsize=(1.1 * ncol + 0.6, bands * 3 * (1.1 * min(max(cell_h, 0.4), 3.0) + 0.25) + 0.5),
                 layout="constrained")
    axes = fig.subplots(3 * bands, ncol, squeeze=False)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    for n, (d, images, _names, res, sp) in enumerate(items):
        band, col = divmod(n, ncol)
        column = [axes[3 * band + row, col] for row in range(3)]
        _draw_row(column, images, sp)
        column[0].set_title(f"{d}: {res['status']}", fontsize=7)
    for col in range(len(items) - (bands - 1) * ncol, ncol):  # empty cells of the last band
        for row in range(3):
            axes[3 * (bands - 1) + row, col].set_axis_off()
    for band in range(bands):
        for row, label in enumerate(("initial", "topology", "reconstr.")):
            axes[3 * band + row, 0].set_ylabel(label, fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path, dpi=90)


def plot_pareto(summaries: Sequence[dict], path: str | os.PathLike[str], title: str = "") -> Path | None:
    """SE against D of every design of every set, coloured by set (the paper's Figure 2d).

    Filled markers: succeeded designs; crosses: failed ones. The line joins the
    non-dominated succeeded designs over all sets (least SE, most closing).
    Returns None when no set has a point.
    """
    pts = [(s, p) for s in summaries for p in s.get("points", []) if p.get("SE_mJ") is not None
           and p.get("D_mm") is not None]
    if not pts:
        return None
    fig = Figure(figsize=(6.4, 4.6), layout="constrained")
    ax = fig.subplots()
    for c, s in enumerate(summaries):
        ok = [p for p in s.get("points", []) if p["status"] in SUCCESS and p.get("D_mm") is not None]
        bad = [p for p in s.get("points", []) if p["status"] not in SUCCESS and p.get("D_mm") is not None]
        color = f"C{c % 10}"
        if ok:
            ax.scatter([p["SE_mJ"] for p in ok], [p["D_mm"] for p in ok], color=color, s=28,
                       label=f"{s['label']} ({len(ok)})", edgecolor="k", linewidth=0.4)
        if bad:
            ax.scatter([p["SE_mJ"] for p in bad], [p["D_mm"] for p in bad], color=color, marker="x", s=24,
                       label=None if ok else f"{s['label']} (0)")
    front = _front([p for _s, p in pts if p["status"] in SUCCESS])
    if len(front) > 1:
        ax.plot([p["SE_mJ"] for p in front], [p["D_mm"] for p in front], color="k", lw=0.8, ls="--",
                label="non-dominated")
    se = np.array([p["SE_mJ"] for _s, p in pts], dtype=float)
    if se.min() > 0 and se.max() / se.min() > 20:
        from matplotlib.ticker import NullFormatter

        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("strain energy SE (mJ)")
    ax.set_ylabel("output displacement D (mm; negative closes)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title or "SE against D by set (x: failed)", fontsize=10)
    return _save(fig, path)


def _front(points: list[dict]) -> list[dict]:
    """Non-dominated points: no other has less SE and more closing displacement, sorted by SE."""
    pts = sorted((p for p in points if p.get("closing_mm") is not None), key=lambda p: (p["SE_mJ"], -p["closing_mm"]))
    out, best = [], -np.inf
    for p in pts:
        if p["closing_mm"] > best:
            out.append(p)
            best = p["closing_mm"]
    return out
