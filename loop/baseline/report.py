"""Tables and summaries of a baseline set (the paper's Table 1), and of every set of a level.

Per set (``out/<level>/<set>/``):

* ``table.csv`` / ``table.md``: one row per finished design, in the form of
  the paper's Table 1: design number, CPPN layers, status, whether it
  returned the initial topology (the paper's failure), the optimiser's cost
  and the paper's (:func:`fem.physics.costs.paper_cost`), SE of the structure
  and the output spring's share (mJ), D (mm, negative closes), D / SE, EL (W;
  the CSV also in the Darcy model's units), sealed, volume fraction per
  material after the 0.5 threshold, iterations, seconds (the CSV adds the
  first iterate in the paper's D / SE range and the reason);
* ``summary.json``: counts by status, sealed designs, designs that returned
  the initial topology, ranges of SE, D, EL, the costs and D / SE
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
from fem.physics.darcy import ENERGY_LOSS_W_PER_MODEL_UNIT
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
        return {**row, "status": "error", **dict.fromkeys(PAPER_COLUMNS), "cost": None, "SE_mJ": None,
                "D_mm": None, "closing_mm": None, "EL": None, "sealed": None, **{f"vol_{n}": None for n in names},
                "iterations": None, "seconds": None, "wall_s": err.get("seconds"), "reason": err.get("error", "")}
    sealing = res.get("sealing", {})
    vols = res.get("threshold_volumes", {})
    paper = res.get("paper") or {}  # runs written before the paper's terms were recorded lack them
    first = paper.get("first_in_paper_range") or {}
    return {**row, "status": res["status"], "returned_initial": paper.get("returned_initial_topology"),
            "topology_change": paper.get("topology_change"), "cost": res["cost"], "paper_cost": paper.get("cost"),
            "SE_mJ": res["strain_energy_mJ"], "SE_struct_mJ": res.get("structural_strain_energy_mJ"),
            "spring_mJ": res.get("spring_energy_mJ"),
            "D_mm": res.get("output_displacement_mm"), "closing_mm": res.get("closing_displacement_mm"),
            "D_over_SE": paper.get("D_over_SE_mm_per_mJ"),
            "EL": res["energy_loss"],
            "EL_W": res.get("energy_loss_W", res["energy_loss"] * ENERGY_LOSS_W_PER_MODEL_UNIT),
            "first_paper_iteration": first.get("iteration"), "first_paper_SE_mJ": first.get("SE_mJ"),
            "first_paper_D_mm": first.get("D_mm"),
            "sealed": sealing.get("sealed") if sealing.get("checked") else None,
            **{f"vol_{n}": vols.get(n, {}).get("fraction") for n in names},
            "iterations": res["iterations"], "seconds": res["seconds"], "wall_s": origin.get("wall_seconds"),
            "reason": res.get("reason", "")}


#: the columns of a row in the paper's terms (:func:`fem.output.run_folder.paper_terms`)
PAPER_COLUMNS = ("returned_initial", "topology_change", "paper_cost", "SE_struct_mJ", "spring_mJ", "D_over_SE",
                 "EL_W", "first_paper_iteration", "first_paper_SE_mJ", "first_paper_D_mm")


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
        "returned_initial_topology": sum(1 for r in rows if r.get("returned_initial")),
        "returned_initial_known": sum(1 for r in rows if r.get("returned_initial") is not None),
        "ranges_succeeded": {k: _range(ok, k) for k in ("SE_mJ", "SE_struct_mJ", "D_mm", "EL", "EL_W", "cost",
                                                         "paper_cost", "D_over_SE")},
        "seconds_per_design": {"mean": statistics.fmean(secs) if secs else None,
                               "median": statistics.median(secs) if secs else None, "total": sum(secs)},
        "seconds_per_iteration": (sum(secs) / sum(its)) if secs and its else None,
        "wall_seconds_per_design": statistics.fmean(walls) if walls else None,
        "diversity": diversity,
        "points": [{k: r.get(k) for k in ("design", "status", "SE_mJ", "SE_struct_mJ", "D_mm", "closing_mm", "EL",
                                          "EL_W", "returned_initial")} for r in rows if r["status"] != "error"],
        "config": cfg.as_dict(),
    }


def _markdown(cfg: SetConfig, rows: list[dict], names: list[str], summary: dict) -> str:
    s = cfg.settings
    head = ["design", "layers", "status", "returned initial", "cost", "paper cost", "SE (mJ)", "D (mm)", "EL (W)",
            "D/SE (mm/mJ)", "spring (mJ)", "sealed", *[f"V {n}" for n in names], "iter", "s", "wall s"]
    keys = ["design", "layers", "status", "returned_initial", "cost", "paper_cost", "SE_struct_mJ", "D_mm", "EL_W",
            "D_over_SE", "spring_mJ", "sealed", *[f"vol_{n}" for n in names], "iterations", "seconds", "wall_s"]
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
              f"sealed {summary['sealed_succeeded']} of the succeeded; returned the initial topology (the paper's "
              f"failure) {summary['returned_initial_topology']} of the {summary['returned_initial_known']} that "
              "record it.",
              f"Optimiser seconds per design: mean {_fmt(sec['mean'])}, median {_fmt(sec['median'])}; per "
              f"iteration {_fmt(summary['seconds_per_iteration'])}; wall seconds per design (with set-up, files "
              f"and pictures, in a worker) {_fmt(summary['wall_seconds_per_design'])}.", ""]
    for which, words in (("all", "all finished designs"), ("succeeded", "the succeeded designs")):
        dv = summary["diversity"][which]
        lines.append(f"Diversity of {words} (n = {dv['n_designs']}, mean pairwise): Hamming "
                     f"{_fmt(dv['hamming'])}, Jaccard {_fmt(dv['jaccard'])}, r1 RMS {_fmt(dv['r1_rms'])}.")
    lines += ["", "In the form of the paper's Table 1. SE is the structure's strain energy u^T K u in mJ, without the "
              "output spring's share (spring, mJ); D is the output nodes' mean x displacement in mm (negative "
              "closes); EL in W; the paper cost is the paper's phi of the set's kind with L u = 5 D, B = 1 W, "
              "E_id = 0 (none for the exponential penalty, whose A and B the paper does not give); cost is the "
              "optimiser's own. Returned initial: fewer than 5 % of the elements changed between solid and void "
              "(x_1 at 0.5) from the start, or no better than the start. V is the volume fraction after the 0.5 "
              "threshold.", ""]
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
    columns = ["design", "layers", "status", "cost", "SE_mJ", "D_mm", "EL", "sealed", *PAPER_COLUMNS,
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
