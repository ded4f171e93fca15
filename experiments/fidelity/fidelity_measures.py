"""The fidelity study's measures: errors against the reference level, IoU, rank correlation, the recommendation.

For design ``d`` on level ``L`` against the reference (finest) level ``R``:

* relative errors ``|v_L - v_R| / |v_R|`` of SE (mJ), D (mm) and EL;
* the retention force's absolute error ``|F_L - F_R|`` (N; the lab's noise-free model
  force, so repeat noise does not count as a level's error; a relative error is
  undefined where the reference holds nothing);
* the IoU of the thresholded designs on the reference grid: the filtered fields ``r``
  of ``L`` are resampled to ``R``'s grid (:func:`fem.fidelity.levels.resample_design`: cell
  averages; 2D sections extruded along y), both are thresholded at 0.5 through the
  material cascade, and

  .. math:: \\mathrm{IoU} = |S_L \\cap S_R| / |S_L \\cup S_R|

  of the solid (any material), and its mean over the materials (each label's IoU);

and over the designs of a level, Spearman's rank correlation ``rho`` of each value with
the reference's (:func:`scipy.stats.spearmanr`): what screening needs is the order of the
designs, not their values. The recommended screening level is the cheapest (median
seconds per design) whose ``rho`` reaches the threshold in every screening metric.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np

#: Quantities whose rank correlation is measured: name -> how to read it from a run's row.
RANKED = ("cost", "closing_mm", "SE", "EL", "force")


def load_run(folder: Path) -> dict[str, Any] | None:
    """One finished run's numbers (None when it is not finished); ``error`` when it failed to run."""
    if (folder / "error.json").is_file() and not (folder / "result.json").is_file():
        return {"error": json.loads((folder / "error.json").read_text())["error"]}
    if not ((folder / "result.json").is_file() and (folder / "fidelity.json").is_file()):
        return None
    res = json.loads((folder / "result.json").read_text())
    fid = json.loads((folder / "fidelity.json").read_text())
    lab = json.loads((folder / "lab.json").read_text()) if (folder / "lab.json").is_file() else {}
    with np.load(folder / "design.npz") as data:
        r = np.array(data["r"])
    return {
        "status": res["status"], "iterations": res["iterations"], "cost": res["cost"],
        "SE": res["strain_energy_mJ"], "D": res["output_displacement_mm"],
        "closing_mm": res["closing_displacement_mm"], "EL": res["energy_loss"],
        "sealed": res.get("sealing", {}).get("sealed"), "seconds": fid["seconds"],
        "seconds_per_iteration": fid["seconds_per_iteration"], "peak_rss_MB": fid["peak_rss_MB"],
        "rss_after_imports_MB": fid["rss_after_imports_MB"],
        "force": lab.get("force_model_N"), "force_mean_N": lab.get("force_mean_N"), "held": lab.get("held"),
        "lab_seconds": lab.get("seconds"), "r": r,
    }


def iou(r_level: np.ndarray, r_ref: np.ndarray) -> tuple[float, float]:
    """Solid IoU and mean per-material IoU of two cascaded field stacks of one grid (threshold 0.5)."""
    from fem.cad.voxels import material_occupancy

    a, b = material_occupancy(list(r_level), 0.5), material_occupancy(list(r_ref), 0.5)
    sa, sb = np.logical_or.reduce(a), np.logical_or.reduce(b)
    union = np.logical_or(sa, sb).sum()
    solid = float(np.logical_and(sa, sb).sum() / union) if union else 1.0
    per = [float(np.logical_and(x, y).sum() / np.logical_or(x, y).sum()) for x, y in zip(a, b, strict=True)
           if np.logical_or(x, y).any()]
    return solid, float(np.mean(per)) if per else 1.0


def rel_error(v: float | None, ref: float | None) -> float | None:
    if v is None or ref is None or not (math.isfinite(v) and math.isfinite(ref)) or ref == 0:
        return None
    return abs(v - ref) / abs(ref)


def spearman(a: list[float | None], b: list[float | None]) -> tuple[float | None, int]:
    """Spearman's rho over the pairs where both values exist (None when undefined: < 3 pairs or a constant)."""
    from scipy.stats import spearmanr

    pairs = [(x, y) for x, y in zip(a, b, strict=True) if x is not None and y is not None
             and math.isfinite(x) and math.isfinite(y)]
    if len(pairs) < 3:
        return None, len(pairs)
    x, y = np.array(pairs).T
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return None, len(pairs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rho = spearmanr(x, y).statistic
    return (float(rho) if math.isfinite(rho) else None), len(pairs)


def _median(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.median(vals)) if vals else None


def _max(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.max(vals)) if vals else None


def compare(runs: dict[str, dict[int, dict | None]], reference: str, grids: dict[str, tuple[int, ...]]
            ) -> tuple[list[dict], dict[str, dict]]:
    """Per-design rows and per-level aggregates of every level against ``reference``.

    ``runs[level][d]`` is :func:`load_run`'s dict; ``grids[level]`` the level's element shape.
    """
    from fem.fidelity.levels import resample_design

    ref_runs = runs[reference]
    rows, levels = [], {}
    ref_ok = {d: r for d, r in ref_runs.items() if r and "error" not in r}
    ref_seconds = _median([r["seconds"] for r in ref_ok.values()])
    for name, by_design in runs.items():
        level_rows = []
        for d, run in sorted(by_design.items()):
            row: dict[str, Any] = {"level": name, "design": d}
            if run is None:
                row["status"] = "missing"
            elif "error" in run:
                row.update(status="error", error=run["error"])
            else:
                row.update({k: v for k, v in run.items() if k != "r"})
                ref = ref_ok.get(d)
                if ref is not None:
                    for key in ("SE", "D", "EL"):
                        row[f"err_{key}"] = rel_error(run[key], ref[key])
                    row["err_force_N"] = (abs(run["force"] - ref["force"])
                                          if run["force"] is not None and ref["force"] is not None else None)
                    r_on_ref = resample_design(run["r"], grids[name], grids[reference], flat=False)
                    row["iou_solid"], row["iou_materials"] = iou(r_on_ref, ref["r"])
            level_rows.append(row)
        rows += level_rows
        ok = [r for r in level_rows if r.get("status") not in ("missing", "error")]
        paired = sorted(d for d in ref_ok if any(r["design"] == d for r in ok))
        mine = {r["design"]: r for r in ok}
        rho = {}
        for key in RANKED:
            value, n = spearman([mine[d].get(key) for d in paired], [ref_ok[d].get(key) for d in paired])
            rho[key] = {"rho": value, "n": n}
        seconds = _median([r["seconds"] for r in ok])
        levels[name] = {
            "designs": len(level_rows), "finished": len(ok), "failed": sum(r.get("status") == "failed" for r in ok),
            "errors": sum(r.get("status") == "error" for r in level_rows),
            "missing": sum(r.get("status") == "missing" for r in level_rows),
            "seconds_median": seconds, "seconds_max": _max([r["seconds"] for r in ok]),
            "seconds_per_iteration_median": _median([r["seconds_per_iteration"] for r in ok]),
            "iterations_median": _median([r["iterations"] for r in ok]),
            "peak_rss_MB_median": _median([r["peak_rss_MB"] for r in ok]),
            "peak_rss_MB_max": _max([r["peak_rss_MB"] for r in ok]),
            "speedup": (ref_seconds / seconds) if ref_seconds and seconds else None,
            "time_saved_fraction": (1.0 - seconds / ref_seconds) if ref_seconds and seconds else None,
            **{f"err_{k}_median": _median([r.get(f"err_{k}") for r in ok]) for k in ("SE", "D", "EL", "force_N")},
            **{f"err_{k}_max": _max([r.get(f"err_{k}") for r in ok]) for k in ("SE", "D", "EL", "force_N")},
            "iou_solid_median": _median([r.get("iou_solid") for r in ok]),
            "iou_materials_median": _median([r.get("iou_materials") for r in ok]),
            "sealed": sum(bool(r.get("sealed")) for r in ok),
            "force_median_N": _median([r.get("force") for r in ok]),
            "rho": rho,
        }
    return rows, levels


def recommend(levels: dict[str, dict], reference: str, order: list[str], metrics: list[str], min_rho: float
              ) -> dict[str, Any]:
    """The cheapest level whose rank correlation with ``reference`` reaches ``min_rho`` in every metric."""
    candidates = sorted((n for n in order if n != reference and levels[n]["seconds_median"] is not None),
                        key=lambda n: levels[n]["seconds_median"])
    checked = []
    for name in candidates:
        rhos = {m: levels[name]["rho"][m]["rho"] for m in metrics}
        n = min(levels[name]["rho"][m]["n"] for m in metrics)
        ok = all(v is not None and v >= min_rho for v in rhos.values())
        checked.append({"level": name, "rho": rhos, "n": n, "ok": ok})
        if ok:
            lv = levels[name]
            speed = f"{lv['speedup']:.1f}x faster" if lv["speedup"] else "faster"
            said = ", ".join(f"rho({m}) = {v:.2f}" for m, v in rhos.items())
            return {"level": name, "checked": checked,
                    "reason": (f"{name} is the cheapest level whose ranking of the {n} designs agrees with "
                               f"{reference}'s ({said}, all >= {min_rho:g}); it runs {speed} than {reference} "
                               f"({lv['seconds_median']:.1f} s against {levels[reference]['seconds_median']:.1f} s "
                               "per design, medians)")}
    best = max(checked, key=lambda c: min((v for v in c["rho"].values() if v is not None), default=-2), default=None)
    why = "no cheaper level was run" if best is None else (
        "no cheaper level ranks the designs with rho >= {:g} in {} (best: {}, {})".format(
            min_rho, ", ".join(metrics), best["level"],
            ", ".join(f"rho({m}) = " + ("undefined" if v is None else f"{v:.2f}") for m, v in best["rho"].items())))
    return {"level": reference, "checked": checked, "reason": f"{why}; screen on {reference} itself"}
