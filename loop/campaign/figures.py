"""The figures of a campaign report, drawn from :func:`loop.campaign.report.campaign_status` (with trials).

Each figure has a ``*_series`` function that returns the data it plots (JSON-ready, the tests read it) and a
``*_figure`` function that draws that data on a bare matplotlib :class:`~matplotlib.figure.Figure` (Agg, no
pyplot state):

* :func:`history_figure`: per round, every screening trial's score (one panel per kind of score: the prior in
  its units, the surrogate's acquisition in N) and every tested design's measured force (N), with
  best-so-far lines;
* :func:`gallery_figure`: the tested designs, each drawn as the mid-y slice (x across, z up) of the material
  map of its ``design.npz``, titled with its id, round and measured force;
* :func:`scorer_figure`: for the first objective, the measured force of each tested design against the score
  that chose it for the lab (one panel per kind of score), with Spearman's rank correlation;
* :func:`pareto_figure`: with two or more objectives, the measured values of the tested designs pairwise
  and their Pareto front.

A best-so-far line of scores runs over consecutive rounds with the same scorer only (one prior, or one
surrogate version): scores of different scorers are on different scales. :func:`save_png` writes a figure
atomically.
"""

from __future__ import annotations

import io
import math
from itertools import combinations
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["gallery_figure", "gallery_series", "history_figure", "history_series", "pareto_figure",
           "pareto_series", "save_png", "scorer_figure", "scorer_series", "spearman"]

#: At most this many designs in the gallery (the best measured ones when there are more).
GALLERY_MAX = 48
#: Columns of the gallery.
GALLERY_COLUMNS = 6
#: Half the width (in rounds) over which the points of one round are spread.
SPREAD = 0.28


def _figure(size: tuple[float, float]) -> Any:
    from matplotlib.figure import Figure

    return Figure(figsize=size)


def save_png(fig: Any, path: Path, dpi: int = 100) -> Path:
    """Write ``fig`` as a PNG at ``path`` atomically (temporary file, then rename)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from fem.output.io import atomic_write_bytes

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return atomic_write_bytes(path, buf.getvalue())


def _ticks(ax: Any) -> None:
    """At most five ticks on the x axis (small forces have long tick labels)."""
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(5))


def _finite(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def _spread(k: int, i: int, n: int) -> float:
    """The x of the ``i``-th of ``n`` points of round ``k``."""
    return float(k) if n <= 1 else float(k) - SPREAD + 2 * SPREAD * i / (n - 1)


def spearman(x: list[float], y: list[float]) -> float | None:
    """Spearman's rank correlation of ``x`` and ``y`` (None with fewer than three pairs or a constant side)."""
    if len(x) < 3 or len(set(x)) < 2 or len(set(y)) < 2:
        return None
    from scipy.stats import spearmanr

    rho = float(spearmanr(x, y).statistic)
    return rho if math.isfinite(rho) else None


# --- history ------------------------------------------------------------------------------
def _best_so_far(points: list[dict], key: str) -> list[dict]:
    """Per round, the best value so far, restarting where ``key`` (the scorer) changes."""
    by_round: dict[int, list[dict]] = {}
    for p in points:
        by_round.setdefault(p["round"], []).append(p)
    out, best, last = [], None, object()
    for k in sorted(by_round):
        group = by_round[k]
        which = group[0].get(key)
        if which != last:
            best, last = None, which
        top = max(p["value"] for p in group)
        best = top if best is None else max(best, top)
        out.append({"round": k, "value": best, "scorer": which})
    return out


def _score_kinds(items: list[dict], key: str) -> list[tuple[str, Any, Any, list[dict]]]:
    """Per kind of score (``prior``, then ``surrogate``): its label, its unit and the items scored by it.

    ``item[key]`` is an item's score record (``kind``, ``label``, ``unit``, ...); label and unit are those of the
    last item of the kind (None when none has it).
    """
    out = []
    for kind in ("prior", "surrogate"):
        mine = [it for it in items if (it.get(key) or {}).get("kind") == kind]
        last = mine[-1][key] if mine else {}
        out.append((kind, last.get("label"), last.get("unit"), mine))
    return out


def history_series(status: dict) -> dict[str, Any]:
    """The data of :func:`history_figure`: ``panels``, each with ``points`` and ``best_so_far`` lines.

    A score panel (``kind`` ``prior`` or ``surrogate``) holds the round's screening trials scored by that kind,
    for the first objective; the ``measured`` panel the tested designs' measured force per objective.
    """
    objectives = status["objectives"]
    first = objectives[0]
    panels: list[dict] = []
    for kind, label, unit, rounds in _score_kinds(status["rounds"], "score_kind"):
        points = []
        for r in rounds:
            sk = r["score_kind"]
            trials = [t for t in r.get("screening") or [] if _finite((t.get("values") or {}).get(first)) is not None]
            for i, t in enumerate(trials):
                points.append({"round": r["round"], "x": _spread(r["round"], i, len(trials)), "trial": t["trial"],
                               "design_id": t.get("design_id"), "value": float(t["values"][first]),
                               "scorer": sk.get("scorer")})
        if points:
            panels.append({"kind": kind, "label": label, "unit": unit, "objective": first,
                           "title": f"screening trials scored by the {label}",
                           "ylabel": f"{kind} score ({unit})" if unit else "score",
                           "series": [{"name": f"{first}: screening trials", "points": points,
                                       "best_so_far": _best_so_far(points, "scorer")}]})
    series = []
    for o in objectives:
        by_round: dict[int, list[dict]] = {}
        for t in status["tested"]:
            v = _finite((t.get("measured") or {}).get(o))
            if v is not None:
                by_round.setdefault(t["round"], []).append({"round": t["round"], "design_id": t["design_id"],
                                                            "value": v})
        points = []
        for k in sorted(by_round):
            for i, p in enumerate(by_round[k]):
                points.append({**p, "x": _spread(k, i, len(by_round[k]))})
        series.append({"name": f"{o}: tested designs", "points": points, "best_so_far": _best_so_far(points, "-")})
    panels.append({"kind": "measured", "label": "measured retention force", "unit": "N", "objective": None,
                   "title": "tested designs: measured retention force (the lab's truth)",
                   "ylabel": "measured force (N)", "series": series})
    return {"rounds": [r["round"] for r in status["rounds"]], "panels": panels}


def history_figure(status: dict, series: dict | None = None) -> Any:
    """Per round: screening scores and measured forces, with best-so-far lines (module docstring)."""
    data = series or history_series(status)
    panels = data["panels"]
    fig = _figure((7.0, 2.6 * len(panels) + 0.8))
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    rounds = data["rounds"] or [1]
    for ax, panel in zip(axes, panels, strict=True):
        for j, s in enumerate(panel["series"]):
            colour = f"C{j}" if panel["kind"] == "measured" else ("C0" if panel["kind"] == "prior" else "C2")
            pts = s["points"]
            ax.scatter([p["x"] for p in pts], [p["value"] for p in pts], s=18, c=colour, alpha=0.75, label=s["name"])
            line = s["best_so_far"]
            # one line per run of one scorer (the prior, or one surrogate version)
            runs: list[list[dict]] = []
            for b in line:
                if runs and runs[-1][-1]["scorer"] == b["scorer"]:
                    runs[-1].append(b)
                else:
                    runs.append([b])
            for n, run in enumerate(runs):  # flat over each round's points, a jump between rounds
                xs = [x for b in run for x in (b["round"] - SPREAD - 0.08, b["round"] + SPREAD + 0.08)]
                ax.plot(xs, [b["value"] for b in run for _ in (0, 1)], c=colour, lw=1.5,
                        label=f"{s['name'].split(':')[0]}: best so far" if n == 0 else None)
        if panel.get("title"):
            ax.set_title(panel["title"], fontsize=8)
        ax.set_ylabel(panel["ylabel"], fontsize=8)
        if not any(s["points"] for s in panel["series"]):
            ax.text(0.5, 0.5, "nothing measured yet", transform=ax.transAxes, ha="center", va="center", c="0.4")
        ax.legend(fontsize=7, loc="best")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("round")
    axes[-1].set_xticks(rounds)
    fig.suptitle(f"campaign {status['name']} ({status['mode'].replace('_', ' ')}): screening scores and "
                 "measured forces per round", fontsize=10)
    fig.tight_layout()
    return fig


# --- gallery -----------------------------------------------------------------------------------
def _mid_slice(root: Path, run_dir: str | None) -> tuple[np.ndarray | None, tuple[float, float], list[str], str]:
    """The mid-y slice (x, z) of a run folder's material map, the element size (x, z), material names, a note."""
    import json
    import zipfile

    if not run_dir:
        return None, (1.0, 1.0), [], "no run folder recorded"
    folder = root / run_dir
    try:
        with np.load(folder / "design.npz") as data:
            mat = np.asarray(data["material_map"])
            names = [str(m) for m in data["materials"]] if "materials" in data.files else []
    except FileNotFoundError:
        return None, (1.0, 1.0), [], "no design.npz"
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        return None, (1.0, 1.0), [], f"unreadable design.npz ({type(exc).__name__})"
    if mat.ndim not in (2, 3):
        return None, (1.0, 1.0), names, f"material map of shape {mat.shape}"
    img = mat if mat.ndim == 2 else mat[:, mat.shape[1] // 2, :]
    h: tuple[float, float] = (1.0, 1.0)
    try:
        grid = json.loads((folder / "config.json").read_text(encoding="utf-8"))["scene"]["grid"]
        size = grid["element_size_mm"]
        sizes = [float(size)] * mat.ndim if isinstance(size, (int, float)) else [float(s) for s in size]
        if len(sizes) == mat.ndim and all(math.isfinite(s) and s > 0 for s in sizes):
            h = (sizes[0], sizes[-1])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return img, h, names, ""


def gallery_series(status: dict, root: str | Path) -> dict[str, Any]:
    """The data of :func:`gallery_figure`: one entry per design shown (id, round, force, slice shape, note)."""
    root = Path(root)
    first = status["objectives"][0]
    tested = list(status["tested"])
    left_out = 0
    if len(tested) > GALLERY_MAX:
        tested.sort(key=lambda t: -(_finite((t.get("measured") or {}).get(first)) or -math.inf))
        left_out = len(tested) - GALLERY_MAX
        tested = sorted(tested[:GALLERY_MAX], key=lambda t: t["round"])
    designs = []
    for t in tested:
        img, h, names, note = _mid_slice(root, t.get("run_dir"))
        designs.append({"design_id": t["design_id"], "round": t["round"], "objective": first,
                        "measured_N": _finite((t.get("measured") or {}).get(first)),
                        "slice_shape": None if img is None else list(img.shape), "element_mm": list(h),
                        "materials": names, "note": note, "_slice": img})
    return {"objective": first, "designs": designs, "left_out": left_out}


def gallery_figure(status: dict, root: str | Path, series: dict | None = None) -> Any:
    """The tested designs' material maps at mid-y, titled with id, round and measured force (module docstring)."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    data = series or gallery_series(status, root)
    designs = data["designs"]
    n = max(len(designs), 1)
    ncol = min(n, GALLERY_COLUMNS)
    nrow = math.ceil(n / ncol)
    fig = _figure((2.0 * ncol + 0.4, 2.9 * nrow + 0.9))
    axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
    names = next((d["materials"] for d in designs if d["materials"]), [])
    top = max([len(names)] + [int(d["_slice"].max()) for d in designs if d["_slice"] is not None and d["_slice"].size])
    cmap = ListedColormap(["white"] + [f"C{i % 10}" for i in range(max(top, 1))])
    for ax in axes:
        ax.set_axis_off()
    for ax, d in zip(axes, designs, strict=False):
        force = "not measured" if d["measured_N"] is None else f"{d['measured_N']:.4g} N"
        ax.set_title(f"{d['design_id']}\nround {d['round']}: {force}", fontsize=7)
        if d["_slice"] is None:
            ax.text(0.5, 0.5, d["note"], transform=ax.transAxes, ha="center", va="center", fontsize=7, c="0.4")
            continue
        img = d["_slice"]
        hx, hz = d["element_mm"]
        ax.set_axis_on()
        ax.imshow(img.T, origin="lower", extent=(0.0, img.shape[0] * hx, 0.0, img.shape[1] * hz), cmap=cmap,
                  vmin=-0.5, vmax=max(top, 1) + 0.5, interpolation="nearest")
        ax.tick_params(labelsize=6)
        ax.set_xlabel("x (mm)", fontsize=6)
        ax.set_ylabel("z (mm)", fontsize=6)
    if not designs:
        axes[0].text(0.5, 0.5, "no design tested yet", transform=axes[0].transAxes, ha="center", va="center")
    extra = f"; {data['left_out']} more not shown" if data["left_out"] else ""
    fig.suptitle(f"campaign {status['name']}: tested designs, material map at mid-y, measured {data['objective']} "
                 f"force{extra}", fontsize=9)
    if names:
        fig.legend(handles=[Patch(color=cmap(i + 1), label=m) for i, m in enumerate(names)],
                   loc="lower center", ncol=min(len(names), 6), fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.05 if names else 0, 1, 0.95))
    return fig


# --- scorer vs measured ----------------------------------------------------------------------------
def scorer_series(status: dict) -> dict[str, Any]:
    """The data of :func:`scorer_figure`: per kind of score, the tested designs' (score, measured) pairs and rho.

    The score is the one that chose the design for the lab (its promotion score, by its round's scorer);
    ``spearman`` is None with fewer than three designs or constant values.
    """
    first = status["objectives"][0]
    groups = []
    for kind, label, unit, tested in _score_kinds(status["tested"], "score"):
        pts = []
        for t in tested:
            s = _finite((t["score"].get("values") or {}).get(first))
            m = _finite((t.get("measured") or {}).get(first))
            if s is not None and m is not None:
                pts.append({"design_id": t["design_id"], "round": t["round"], "score": s, "measured_N": m})
        if pts:
            rho = spearman([p["score"] for p in pts], [p["measured_N"] for p in pts])
            groups.append({"kind": kind, "label": label, "unit": unit, "n": len(pts), "spearman": rho,
                           "points": pts})
    return {"objective": first, "groups": groups}


def _rho(rho: float | None, n: int) -> str:
    return f"Spearman rho = {rho:.2f} (n = {n})" if rho is not None else f"Spearman rho: n/a (n = {n})"


def scorer_figure(status: dict, series: dict | None = None) -> Any:
    """Measured force against the score that chose each tested design (first objective; module docstring)."""
    data = series or scorer_series(status)
    groups = data["groups"]
    ncol = max(len(groups), 1)
    fig = _figure((4.6 * ncol, 4.0))
    axes = fig.subplots(1, ncol, squeeze=False)[0]
    first = data["objective"]
    for ax, g in zip(axes, groups, strict=False):
        rounds = sorted({p["round"] for p in g["points"]})
        for r in rounds:
            pts = [p for p in g["points"] if p["round"] == r]
            ax.scatter([p["score"] for p in pts], [p["measured_N"] for p in pts], s=24, label=f"round {r}")
        _ticks(ax)
        ax.set_xlabel(f"score that chose the design ({g['unit']})\n{g['label']}", fontsize=7)
        ax.set_ylabel(f"measured {first} retention force (N)", fontsize=8)
        ax.set_title(f"{g['kind']}: {_rho(g['spearman'], g['n'])}", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if not groups:
        axes[0].text(0.5, 0.5, "no tested design with a score and a measurement yet", transform=axes[0].transAxes,
                     ha="center", va="center", fontsize=8)
    fig.suptitle(f"campaign {status['name']}: how well the scorer ranked\nthe tested designs ({first})", fontsize=10)
    fig.tight_layout()
    return fig


# --- Pareto front -------------------------------------------------------------------------------
def pareto_series(status: dict) -> dict[str, Any]:
    """The data of :func:`pareto_figure`: per pair of objectives (of the first three), points and front."""
    from loop.campaign.selection import pareto_ranks

    objectives = status["objectives"][:3]
    pairs = []
    for a, b in combinations(objectives, 2):
        pts = []
        for t in status["tested"]:
            m = t.get("measured") or {}
            va, vb = _finite(m.get(a)), _finite(m.get(b))
            if va is not None and vb is not None:
                pts.append({"design_id": t["design_id"], "round": t["round"], "x": va, "y": vb})
        front: list[dict] = []
        if pts:
            ranks = pareto_ranks(np.array([(p["x"], p["y"]) for p in pts]))
            front = sorted((p for p, r in zip(pts, ranks, strict=True) if r == 0), key=lambda p: p["x"])
        pairs.append({"x": a, "y": b, "points": pts, "front": front})
    return {"objectives": list(status["objectives"]), "pairs": pairs}


def pareto_figure(status: dict, series: dict | None = None) -> Any:
    """The measured objectives of the tested designs, pairwise, with their Pareto front (two or more objectives)."""
    data = series or pareto_series(status)
    pairs = data["pairs"]
    fig = _figure((4.6 * len(pairs), 4.0))
    axes = fig.subplots(1, len(pairs), squeeze=False)[0]
    for ax, p in zip(axes, pairs, strict=True):
        ids = {q["design_id"] for q in p["front"]}
        rest = [q for q in p["points"] if q["design_id"] not in ids]
        ax.scatter([q["x"] for q in rest], [q["y"] for q in rest], c="0.6", s=20, label="tested")
        ax.plot([q["x"] for q in p["front"]], [q["y"] for q in p["front"]], "o-", c="C3",
                label="Pareto front (measured)")
        _ticks(ax)
        ax.set_xlabel(f"measured {p['x']} (N)")
        ax.set_ylabel(f"measured {p['y']} (N)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        if not p["points"]:
            ax.text(0.5, 0.5, "nothing measured yet", transform=ax.transAxes, ha="center", va="center", c="0.4")
    fig.suptitle(f"campaign {status['name']}: measured objectives of the tested designs", fontsize=10)
    fig.tight_layout()
    return fig
