"""Tables and summaries of a baseline set (the paper's Table 1), and of every set of a level.

Per set (``out/<level>/<set>/``):

* ``table.csv`` / ``table.md``: one row per finished design: design number,
  CPPN layers, status, cost, SE (mJ), D (mm, negative closes), EL (the Darcy
  model's units), sealed, volume fraction per material after the 0.5
  threshold, iterations, seconds (and the reason, CSV only);
* ``summary.json``: counts by status, sealed designs, ranges of SE, D and EL
  over the succeeded designs (status converged, max_iter or stalled),
  seconds per design, the diversity (:mod:`loop.design.diversity`) of all finished
  and of the succeeded designs, and the (SE, D) points of the Pareto plot;
* ``sheet.png`` and a missing ``overview.png`` per design.

Per level (``out/<level>/``): ``sets.md`` (one row per set present) and
``pareto.png`` (all sets present, coloured by set).
"""

from __future__ import annotations

import csv
import io
import json
import statistics
from pathlib import Path
from typing import Any

import numpy as np

from fem.output.io import atomic_write_json, atomic_write_text
from loop.baseline.config import SetConfig, set_scene
from loop.baseline.plots import SUCCESS, plot_overview, plot_pareto, plot_sheet
from loop.design.diversity import set_diversity

__all__ = ["collect_rows", "design_row", "level_summaries", "write_level_reports", "write_reports"]


def _json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def design_row(cfg: SetConfig, d: int, names: list[str]) -> dict[str, Any] | None:
    """The table row of design ``d``: from ``result.json``, else ``error.json``; None if neither."""
    ddir = cfg.design_dir(d)
    origin = _json(ddir / "baseline.json") or {}
    row: dict[str, Any] = {"design": d, "layers": origin.get("layers") if cfg.init == "cppn" else "uniform"}
    res = _json(ddir / "result.json")
    if res is None:
        err = _json(ddir / "error.json")
        if err is None:
            return None
        return {**row, "status": "error", "cost": None, "SE_mJ": None, "D_mm": None, "closing_mm": None,
                "EL": None, "sealed": None, **{f"vol_{n}": None for n in names}, "iterations": None,
                "seconds": None, "wall_s": err.get("seconds"), "reason": err.get("error", "")}
    sealing = res.get("sealing", {})
    vols = res.get("threshold_volumes", {})
    return {**row, "status": res["status"], "cost": res["cost"], "SE_mJ": res["strain_energy_mJ"],
            "D_mm": res.get("output_displacement_mm"), "closing_mm": res.get("closing_displacement_mm"),
            "EL": res["energy_loss"], "sealed": sealing.get("sealed") if sealing.get("checked") else None,
            **{f"vol_{n}": vols.get(n, {}).get("fraction") for n in names},
            "iterations": res["iterations"], "seconds": res["seconds"], "wall_s": origin.get("wall_seconds"),
            "reason": res.get("reason", "")}


def collect_rows(cfg: SetConfig, names: list[str]) -> list[dict[str, Any]]:
    """Rows of every design ``0 .. designs-1`` that finished or failed with an error."""
    return [row for d in range(cfg.designs) if (row := design_row(cfg, d, names)) is not None]


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _csv(rows: list[dict], columns: list[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow(["" if r.get(c) is None else r[c] for c in columns])
    return buf.getvalue()


def _diversity(cfg: SetConfig, rows: list[dict]) -> dict[str, Any]:
    maps, r1, ok = [], [], []
    for row in rows:
        npz = cfg.design_dir(row["design"]) / "design.npz"
        if row["status"] == "error" or not npz.is_file():
            continue
        with np.load(npz) as data:
            maps.append(np.array(data["material_map"]))
            r1.append(np.array(data["r"][0]))
        ok.append(row["status"] in SUCCESS)
    sel = [i for i, good in enumerate(ok) if good]
    return {"all": set_diversity(maps, r1).as_dict(),
            "succeeded": set_diversity([maps[i] for i in sel], [r1[i] for i in sel]).as_dict()}


def _range(rows: list[dict], key: str) -> list[float] | None:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return [min(vals), max(vals)] if vals else None


def _summary(cfg: SetConfig, rows: list[dict], diversity: dict) -> dict[str, Any]:
    ok = [r for r in rows if r["status"] in SUCCESS]
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    secs = [r["seconds"] for r in rows if r.get("seconds") is not None and r["status"] != "error"]
    its = [r["iterations"] for r in rows if r.get("iterations")]
    walls = [r["wall_s"] for r in rows if r.get("wall_s") is not None and r["status"] != "error"]
    return {
        "set": cfg.name, "label": cfg.label, "level": cfg.level, "init": cfg.init, "designs": cfg.designs,
        "finished": len(rows), "counts": counts, "succeeded": len(ok),
        "sealed_succeeded": sum(1 for r in ok if r["sealed"]), "sealed_all": sum(1 for r in rows if r["sealed"]),
        "ranges_succeeded": {k: _range(ok, k) for k in ("SE_mJ", "D_mm", "EL", "cost")},
        "seconds_per_design": {"mean": statistics.fmean(secs) if secs else None,
                               "median": statistics.median(secs) if secs else None, "total": sum(secs)},
        "seconds_per_iteration": (sum(secs) / sum(its)) if secs and its else None,
        "wall_seconds_per_design": statistics.fmean(walls) if walls else None,
        "diversity": diversity,
        "points": [{k: r[k] for k in ("design", "status", "SE_mJ", "D_mm", "closing_mm", "EL")} for r in rows
                   if r["status"] != "error"],
        "config": cfg.as_dict(),
    }


def _markdown(cfg: SetConfig, rows: list[dict], names: list[str], summary: dict) -> str:
    s = cfg.settings
    head = ["design", "layers", "status", "cost", "SE (mJ)", "D (mm)", "EL", "sealed", *[f"V {n}" for n in names],
            "iter", "s", "wall s"]
    keys = ["design", "layers", "status", "cost", "SE_mJ", "D_mm", "EL", "sealed", *[f"vol_{n}" for n in names],
            "iterations", "seconds", "wall_s"]
    lines = [f"# {cfg.name}: {cfg.label} (level {cfg.level})", "",
             f"Scene `{cfg.scene_path.name}`; cost `{s.cost}`, n = {s.n:g}, optimiser {s.optimizer}, "
             f"max_iter {s.max_iter}, move {s.move:g}; seed {cfg.seed}, start `{cfg.init}`, "
             f"{cfg.designs} designs (genome of design d: `genome_for_design({cfg.stride} d, "
             f"default_rng([{cfg.seed}, d]))`).", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(_fmt(r.get(k)) for k in keys) + " |" for r in rows]
    counts = ", ".join(f"{k} {v}" for k, v in sorted(summary["counts"].items()))
    sec = summary["seconds_per_design"]
    lines += ["", f"Finished {summary['finished']} of {cfg.designs}; succeeded {summary['succeeded']} ({counts}); "
              f"sealed {summary['sealed_succeeded']} of the succeeded.",
              f"Optimiser seconds per design: mean {_fmt(sec['mean'])}, median {_fmt(sec['median'])}; per "
              f"iteration {_fmt(summary['seconds_per_iteration'])}; wall seconds per design (with set-up, files "
              f"and pictures, in a worker) {_fmt(summary['wall_seconds_per_design'])}.", ""]
    for which, words in (("all", "all finished designs"), ("succeeded", "the succeeded designs")):
        dv = summary["diversity"][which]
        lines.append(f"Diversity of {words} (n = {dv['n_designs']}, mean pairwise): Hamming "
                     f"{_fmt(dv['hamming'])}, Jaccard {_fmt(dv['jaccard'])}, r1 RMS {_fmt(dv['r1_rms'])}.")
    lines += ["", "SE in mJ; D is the output edge's mean x displacement in mm (negative closes); EL in the Darcy "
              "model's units; V is the volume fraction after the 0.5 threshold.", ""]
    return "\n".join(lines)


def write_reports(cfg: SetConfig) -> tuple[list[dict], dict, dict[str, Path]]:
    """Write the set's table, summary and sheet, then the level's Pareto plot and set table."""
    names = [m.material.name for m in set_scene(cfg.scene_path).materials]
    rows = collect_rows(cfg, names)
    for r in rows:
        ddir = cfg.design_dir(r["design"])
        if r["status"] != "error" and not (ddir / "overview.png").is_file():
            plot_overview(ddir, ddir / "overview.png")
    diversity = _diversity(cfg, rows)
    summary = _summary(cfg, rows, diversity)
    columns = ["design", "layers", "status", "cost", "SE_mJ", "D_mm", "EL", "sealed",
               *[f"vol_{n}" for n in names], "iterations", "seconds", "wall_s", "reason"]
    files = {"table.csv": atomic_write_text(cfg.set_dir / "table.csv", _csv(rows, columns)),
             "table.md": atomic_write_text(cfg.set_dir / "table.md", _markdown(cfg, rows, names, summary)),
             "summary.json": atomic_write_json(cfg.set_dir / "summary.json", summary)}
    sheet = plot_sheet(cfg.set_dir, [r["design"] for r in rows], cfg.set_dir / "sheet.png",
                       title=f"{cfg.name}: {cfg.label} ({cfg.level})")
    if sheet is not None:
        files["sheet.png"] = sheet
    files.update(write_level_reports(cfg.level_dir))
    return rows, diversity, files


def level_summaries(level_dir: Path) -> list[dict]:
    """The ``summary.json`` of every set under a level folder, by set name."""
    out = [s for p in sorted(Path(level_dir).glob("*/summary.json")) if (s := _json(p)) is not None]
    return sorted(out, key=lambda s: s["set"])


def write_level_reports(level_dir: Path) -> dict[str, Path]:
    """``pareto.png`` and ``sets.md`` over every set present under ``level_dir``."""
    sums = level_summaries(level_dir)
    files: dict[str, Path] = {}
    pareto = plot_pareto(sums, Path(level_dir) / "pareto.png", title=f"SE against D, level {Path(level_dir).name} "
                         "(x: failed)")
    if pareto is not None:
        files["pareto.png"] = pareto
    head = ["set", "label", "start", "finished", "succeeded", "sealed", "SE range (mJ)", "D range (mm)",
            "Hamming", "Jaccard", "r1 RMS", "s/design"]
    lines = [f"# Sets at level {Path(level_dir).name}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in sums:
        rng = s["ranges_succeeded"]
        dv = s["diversity"]["all"]
        span = lambda v: "-" if v is None else f"{v[0]:.4g} to {v[1]:.4g}"  # noqa: E731
        lines.append("| " + " | ".join([
            s["set"], s["label"], s["init"], f"{s['finished']}/{s['designs']}", str(s["succeeded"]),
            str(s["sealed_succeeded"]), span(rng["SE_mJ"]), span(rng["D_mm"]), _fmt(dv["hamming"]),
            _fmt(dv["jaccard"]), _fmt(dv["r1_rms"]), _fmt(s["seconds_per_design"]["mean"])]) + " |")
    lines += ["", "Diversity: mean pairwise distance over all finished designs of the set "
              "(loop/design/diversity.py).", ""]
    files["sets.md"] = atomic_write_text(Path(level_dir) / "sets.md", "\n".join(lines))
    return files
