"""The fidelity study's report: ``report.md`` (tables, the recommendation), ``report.json`` and the error-time plot."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def machine_text(machine: dict | str) -> str:
    """The machine of a report's metadata in words (older reports recorded a string)."""
    if isinstance(machine, str):
        return machine
    return (f"{machine['cpu']}, {machine['cores']} cores, load {machine['load_average_1min']}, "
            f"Python {machine['python']}, commit {machine['commit']}")


def _f(v: Any, fmt: str = ".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    return format(v, fmt)


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _rule(n: int) -> str:
    return "|" + "---|" * n


def plot(levels: dict[str, dict], reference: str, path: Path) -> Path:
    """Median errors (SE, D, EL, 1 - IoU) and rank correlations against the speed-up over the reference level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
    series = [("err_SE_median", "SE", "o"), ("err_D_median", "D", "s"), ("err_EL_median", "EL", "^"),
              ("iou_solid_median", "1 - IoU (solid)", "D")]
    names = [n for n in levels if n != reference and levels[n]["speedup"]]
    for key, label, marker in series:
        pts = [(levels[n]["speedup"], (1 - levels[n][key]) if key.startswith("iou") else levels[n][key], n)
               for n in names if levels[n][key] is not None]
        if pts:
            ax.plot([p[0] for p in pts], [max(p[1], 1e-4) for p in pts], marker, label=label, ms=7, alpha=0.8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    for n in names:
        ax.annotate(n, (levels[n]["speedup"], 0.0), xycoords=("data", "axes fraction"), textcoords="offset points",
                    xytext=(0, 4), ha="center", fontsize=8)
    ax.set_xlabel(f"speed-up over {reference} (median seconds per design)")
    ax.set_ylabel("median relative error against " + reference)
    ax.set_title("error against time saved")
    ax.grid(True, which="both", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    for key, marker in (("cost", "o"), ("closing_mm", "s"), ("force", "^"), ("SE", "v")):
        pts = [(levels[n]["speedup"], levels[n]["rho"][key]["rho"], n) for n in names
               if levels[n]["rho"][key]["rho"] is not None]
        if pts:
            bx.plot([p[0] for p in pts], [p[1] for p in pts], marker, label=f"rho({key})", ms=7, alpha=0.8)
    for n in names:
        bx.annotate(n, (levels[n]["speedup"], -1.0), textcoords="offset points", xytext=(0, 4), ha="center",
                    fontsize=8)
    bx.axhline(0.7, color="grey", lw=0.8, ls="--")
    bx.set_xscale("log")
    bx.set_ylim(-1.05, 1.05)
    bx.set_xlabel(f"speed-up over {reference}")
    bx.set_ylabel(f"Spearman rho with {reference}")
    bx.set_title("rank agreement (what screening needs)")
    bx.grid(True, which="both", alpha=0.3)
    if bx.get_legend_handles_labels()[0]:
        bx.legend(fontsize=8)
    else:
        bx.text(0.5, 0.5, "rank correlations undefined\n(fewer than 3 designs, or constant values)",
                transform=bx.transAxes, ha="center", va="center", fontsize=9, color="grey")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def markdown(meta: dict, setups: dict[str, dict], levels: dict[str, dict], rows: list[dict], reference: str,
             recommendation: dict, plot_name: str | None) -> str:
    """The report's Markdown text."""
    out = [f"# Fidelity study: {meta['base_name']}", "",
           f"Command: `{meta['command']}`", "",
           f"{meta['designs']} CPPN starts ({meta['genome_rule']}, set seed {meta['set_seed']}, stride "
           f"{meta['stride']}), cost `{meta['settings'].get('cost', 'lin')}`; every level against **{reference}**. "
           f"Machine: {machine_text(meta['machine'])}; threads {meta['threads']}. {meta['date']}.", ""]
    if meta.get("warning"):
        out += [f"> {meta['warning']}", ""]
    out += ["## Levels", "", "| level | models | grid | elements | dofs | filter (mm) | solver tol | max_iter |",
            "|---|---|---|---|---|---|---|---|"]
    for name, s in setups.items():
        out.append(f"| {name} | {s['models']} | {' x '.join(map(str, s['shape']))} | {s['n_elements']} | "
                   f"{s['n_dofs']} | {_f(s['filter_radius_mm'])} | {_f(s['solver_tol'], '.0e')} | {s['max_iter']} |")
    out += ["", "## The trade", "",
            "Medians over the designs; errors relative to the reference level's run of the same start; the force is "
            "the virtual lab's noise-free retention force (sphere, centre pose); rho is Spearman's rank correlation "
            "with the reference over the designs.", "",
            _row(["level", "done", "s / design", "speed-up", "peak MiB", "err SE", "err D", "err EL", "IoU solid",
                  "IoU mat.", "err F (N)", "rho cost", "rho closing", "rho F", "sealed"]), _rule(15)]
    for name, lv in levels.items():
        rho = lv["rho"]
        out.append(_row([name, f"{lv['finished']}/{lv['designs']}", _f(lv["seconds_median"]), _f(lv["speedup"]),
                         _f(lv["peak_rss_MB_median"], ".0f"), _f(lv["err_SE_median"]), _f(lv["err_D_median"]),
                         _f(lv["err_EL_median"]), _f(lv["iou_solid_median"], ".2f"),
                         _f(lv["iou_materials_median"], ".2f"), _f(lv["err_force_N_median"]),
                         _f(rho["cost"]["rho"], ".2f"), _f(rho["closing_mm"]["rho"], ".2f"),
                         _f(rho["force"]["rho"], ".2f"), str(lv["sealed"])]))
    out += ["", f"**Recommended screening level: {recommendation['level']}.** {recommendation['reason']}.", ""]
    if plot_name:
        out += [f"![error against time saved]({plot_name})", ""]
    head = ["design", "status", "iterations", "s", "peak MiB", "SE (mJ)", "D (mm)", "EL", "sealed", "F (N)",
            "err SE", "err D", "err EL", "IoU solid", "err F (N)"]
    for name in levels:
        out += [f"## Level {name}", "", _row(head), _rule(len(head))]
        for r in (r for r in rows if r["level"] == name):
            if r["status"] in ("missing", "error"):
                out.append(_row([str(r["design"]), r["status"]] + ["-"] * (len(head) - 2)))
                continue
            out.append(_row([str(r["design"]), r["status"], str(r["iterations"]), _f(r["seconds"]),
                             _f(r["peak_rss_MB"], ".0f"), _f(r["SE"]), _f(r["D"]), _f(r["EL"]), _f(r["sealed"]),
                             _f(r["force"]), _f(r.get("err_SE")), _f(r.get("err_D")), _f(r.get("err_EL")),
                             _f(r.get("iou_solid"), ".2f"), _f(r.get("err_force_N"))]))
        out.append("")
    errors = [r for r in rows if r["status"] == "error"]
    if errors:
        out += ["## Errors", ""] + [f"- {r['level']} design {r['design']}: {r['error']}" for r in errors] + [""]
    out += ["Peak memory is the process's `ru_maxrss` after the optimisation (the Python interpreter and the "
            f"libraries alone take about {_f(meta.get('rss_after_imports_MB'), '.0f')} MiB of it).", ""]
    return "\n".join(out)
