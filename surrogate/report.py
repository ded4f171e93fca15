"""Evaluation reports: ``report.json``, ``report.md`` and ``parity.png`` in one folder.

A report dict holds a title, the data summary, the split, a list of scored
models (``models``: ``{"name", "metrics"}`` with :func:`surrogate.metrics.summarize`
output), and free sections (a promotion decision). The Markdown shows one
table of every model's scores (R^2, RMSE, MAE, NLL and the coverage of the
50/80/90/95 % central intervals), the per-object errors of the first model and
the figure: predicted against measured force with 1-sigma bars, coloured by
object, and the observed coverage of central intervals against their nominal
level (on the diagonal when calibrated).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy.stats import norm

from fem.output.io import atomic_write_bytes, atomic_write_json, atomic_write_text
from surrogate.metrics import LEVELS, finite_or_none

__all__ = ["parity_plot", "write_report"]

_COLOURS = {"sphere": "tab:blue", "cube": "tab:orange", "coin": "tab:green"}


def parity_plot(path: str | Path, y: np.ndarray, mean: np.ndarray, std: np.ndarray, objects: np.ndarray,
                title: str = "") -> Path:
    """Parity and calibration panels as a PNG (written atomically)."""
    ok = np.isfinite(mean) & np.isfinite(std)
    y, mean, std, objects = y[ok], mean[ok], std[ok], np.asarray(objects)[ok]
    fig = Figure(figsize=(10, 4.6))
    FigureCanvasAgg(fig)
    ax, cal = fig.subplots(1, 2)
    for o in sorted(set(objects.tolist())):
        m = objects == o
        ax.errorbar(y[m], mean[m], yerr=std[m], fmt="o", ms=3, alpha=0.5, elinewidth=0.6,
                    color=_COLOURS.get(o), label=o)
    lim = [float(min(y.min(), mean.min(), 0.0)), float(max(y.max(), mean.max())) * 1.05 + 1e-9]
    ax.plot(lim, lim, "k--", lw=1)
    ax.set(xlim=lim, ylim=lim, xlabel="measured force (N)", ylabel="predicted force (N), mean +- 1 sd",
           title=title or "parity")
    ax.legend(loc="upper left")
    levels = np.linspace(0.05, 0.95, 19)
    z = norm.ppf(0.5 + levels / 2)
    observed = [(np.abs(y - mean) <= zq * std).mean() for zq in z]
    cal.plot([0, 1], [0, 1], "k--", lw=1)
    cal.plot(levels, observed, "o-", ms=3)
    cal.set(xlim=(0, 1), ylim=(0, 1), xlabel="nominal central-interval level", ylabel="observed coverage",
            title="calibration of the intervals")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return atomic_write_bytes(path, buf.getvalue())


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def _metric_table(models: list[dict]) -> list[str]:
    cov = [f"{round(100 * q)}" for q in LEVELS]
    head = "| model | n | R^2 | RMSE (N) | MAE (N) | NLL | " + " | ".join(f"cov {c} %" for c in cov) + " |"
    lines = [head, "|" + "---|" * (6 + len(cov))]
    for m in models:
        s = m.get("metrics")
        if not s:
            lines.append(f"| {m['name']} | " + " | ".join(["-"] * (5 + len(cov))) + f" | {m.get('error', '')}")
            continue
        c = s.get("coverage", {})
        lines.append(f"| {m['name']} | {s['n']} | {_fmt(s['r2'])} | {_fmt(s['rmse_N'])} | {_fmt(s['mae_N'])} | "
                     f"{_fmt(s['nll'])} | " + " | ".join(_fmt(c.get(k)) for k in cov) + " |")
    return lines


def _object_table(metrics: dict) -> list[str]:
    lines = ["| object | n | mean force (N) | R^2 | RMSE (N) | MAE (N) | cov 90 % |", "|---|---|---|---|---|---|---|"]
    for o, s in metrics.get("per_object", {}).items():
        lines.append(f"| {o} | {s['n']} | {_fmt(s['mean_force_N'])} | {_fmt(s['r2'])} | {_fmt(s['rmse_N'])} | "
                     f"{_fmt(s['mae_N'])} | {_fmt(s['coverage'].get('90'))} |")
    return lines


def write_report(folder: str | Path, report: dict, y: np.ndarray | None = None, mean: np.ndarray | None = None,
                 std: np.ndarray | None = None, objects: np.ndarray | None = None) -> Path:
    """Write ``report.json``, ``report.md`` and (given predictions) ``parity.png`` into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    report = finite_or_none(report)
    has_plot = y is not None and mean is not None and std is not None and objects is not None
    if has_plot:
        parity_plot(folder / "parity.png", np.asarray(y, float), np.asarray(mean, float), np.asarray(std, float),
                    np.asarray(objects), report.get("models", [{}])[0].get("name", ""))
        report["figure"] = "parity.png"
    atomic_write_json(folder / "report.json", report)
    md = [f"# {report.get('title', 'surrogate report')}", ""]
    data = report.get("dataset")
    if data:
        md += [f"Data: {data['rows']} grasps of {data['designs']} designs "
               f"({', '.join(f'{k} {v}' for k, v in data['rows_per_object'].items())}); rounds "
               f"{', '.join(data['rounds'])}; fingerprint `{data['fingerprint'][:16]}`.", ""]
    split = report.get("split")
    if split:
        md += [f"Split: {split.get('description', split)}.", ""]
    models = report.get("models", [])
    if models:
        md += ["## Scores on held-out designs" if split else "## Scores", ""] + _metric_table(models) + [""]
        md += ["Coverage: share of measured forces inside the central 50/80/90/95 % Gaussian interval "
               "(calibrated: equal to the level).", ""]
        first = models[0].get("metrics")
        if first and first.get("per_object"):
            md += [f"## Per object: {models[0]['name']}", ""] + _object_table(first) + [""]
    decision = report.get("decision")
    if decision:
        md += ["## Decision", "", decision.get("summary", ""), ""]
    for line in report.get("notes", []):
        md.append(f"- {line}")
    if has_plot:
        md += ["", "![parity and calibration](parity.png)", ""]
    atomic_write_text(folder / "report.md", "\n".join(md).rstrip() + "\n")
    return folder
