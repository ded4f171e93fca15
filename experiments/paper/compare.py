"""The baseline against the paper, on the paper's terms: both readings, every committed set, side by side.

Usage::

    python experiments/paper/compare.py [--results experiments/paper/results] [--out experiments/paper/comparison]
        [--sets unpen,lin,exp_n1,exp_n2,exp_n4] [--designs 0-19]

For every committed set of the project's defaults (``results/<level>/<set>/``) and of the paper reading
(``results/paper-reading/<level>/<set>/``) it puts each design in the paper's terms (docs/method.md, section 9.1):
the structure's SE without the output spring, D, EL in W, ``|D| / SE``, the paper's cost
(:func:`fem.physics.costs.paper_cost`), airtightness, and whether it "returned the initial topology". Designs whose
``design.npz`` is committed are re-analysed (their scene from the set's ``set.json``, the start regenerated from the
set config), so that the spring's share and the topology change are known even for sets run before they were
recorded; a set committed without designs contributes its table's values, with SE including the spring's share
(said in the output). The paper's own 14 linear designs (Table 1) are the reference.

Writes ``comparison.json`` (every design, every set's summary), ``comparison.md`` (the tables) and ``pareto.png``
(SE against D: the paper's designs, both readings) to ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

from experiments.bench.machine import emit, repo_relative  # noqa: E402
from loop.baseline.plots import SUCCESS  # noqa: E402

#: The paper's Table 1 (Pinskier et al. 2024): design, cost, SE (mJ), D (mm), EL (W); designs 0, 6, 7, 11, 15 and
#: 16 "failed to converge and returned the initial topology".
PAPER_TABLE_1 = [
    (1, -90.32, 0.099, -1.99, 10.15), (2, -80.09, 0.151, -2.69, 8.86), (3, -83.89, 0.125, -2.38, 11.26),
    (4, -73.37, 0.124, -2.06, 9.57), (5, -106.45, 0.087, -2.05, 10.98), (8, -74.33, 0.148, -2.47, 9.09),
    (9, -89.30, 0.106, -2.12, 10.72), (10, -83.91, 0.140, -2.60, 9.08), (12, -97.50, 0.105, -2.25, 9.40),
    (13, -79.02, 0.147, -2.63, 10.34), (14, -80.83, 0.161, -2.87, 8.24), (17, -82.25, 0.117, -2.14, 9.13),
    (18, -84.98, 0.140, -2.63, 8.99), (19, -52.96, 0.168, -2.03, 7.57)]
PAPER_RETURNED_INITIAL = (0, 6, 7, 11, 15, 16)
SETS = ("unpen", "lin", "exp_n1", "exp_n2", "exp_n4")
READINGS = {"defaults": "", "paper reading": "paper-reading"}


def paper_rows() -> list[dict]:
    return [{"design": d, "status": "converged", "returned_initial": False, "paper_cost": cost, "SE_struct_mJ": se,
             "D_mm": dd, "EL_W": el, "D_over_SE": abs(dd) / se, "sealed": True}
            for d, cost, se, dd, el in PAPER_TABLE_1]


def reanalysed_row(set_dir: Path, d: int, row: dict, model, settings, cfg) -> dict:
    """Row ``row`` of ``table.csv`` with the paper's terms from a fresh analysis of its committed design (the
    first iterate in the paper's range only as its run recorded it: the history is not committed)."""
    from fem.output.run_folder import design_paper_terms
    from loop.baseline.run import initial_variables

    with np.load(set_dir / f"design_{d:02d}" / "design.npz") as data:
        x = np.asarray(data["x"], dtype=float)
    ev = model.evaluate(model.check_design(x, "design"), gradients=())
    terms = design_paper_terms(model, ev, settings.cost, settings.n, row["status"], x,
                               initial_variables(cfg, model.scene, d)[0])
    recorded = json.loads((set_dir / f"design_{d:02d}" / "result.json").read_text()).get("paper") or {}
    first = recorded.get("first_in_paper_range") or {}
    return {"design": d, "status": row["status"], "returned_initial": terms["returned_initial_topology"],
            "topology_change": terms["topology_change"], "cost": float(row["cost"]) if row["cost"] else None,
            "paper_cost": terms["cost"], "SE_struct_mJ": ev.structural_strain_energy_mJ,
            "spring_mJ": ev.spring_energy_mJ, "D_mm": ev.output_displacement_mm, "EL_W": ev.energy_loss_W,
            "D_over_SE": terms["D_over_SE_mm_per_mJ"], "sealed": row["sealed"] == "True",
            "iterations": int(row["iterations"]) if row["iterations"] else None, "source": "re-analysed design.npz",
            "first_paper_iteration": first.get("iteration"), "first_paper_SE_mJ": first.get("SE_mJ"),
            "first_paper_D_mm": first.get("D_mm")}


def table_row(row: dict, kind: str, n: float, closing_sign: float) -> dict:
    """A row from ``table.csv`` alone: the paper's columns where the set recorded them, else from SE with spring."""
    from fem.physics.costs import paper_cost
    from fem.physics.darcy import ENERGY_LOSS_W_PER_MODEL_UNIT

    def num(key):
        return float(row[key]) if row.get(key) not in (None, "") else None

    se = num("SE_struct_mJ")
    source = "table (SE without the spring)"
    if se is None:
        se, source = num("SE_mJ"), "table (SE includes the output spring's share)"
    d, el_w = num("D_mm"), num("EL_W")
    el_w = el_w if el_w is not None else num("EL") * ENERGY_LOSS_W_PER_MODEL_UNIT
    returned = row.get("returned_initial")
    return {"design": int(row["design"]), "status": row["status"],
            "returned_initial": None if returned in (None, "") else returned == "True",
            "topology_change": num("topology_change"), "cost": num("cost"),
            "paper_cost": num("paper_cost") if row.get("paper_cost") not in (None, "") else
            paper_cost(kind, n, closing_sign * d, se, el_w), "SE_struct_mJ": se, "spring_mJ": num("spring_mJ"),
            "D_mm": d,
            "EL_W": el_w, "D_over_SE": abs(d) / se, "sealed": row["sealed"] == "True",
            "iterations": int(row["iterations"]) if row.get("iterations") else None, "source": source,
            "first_paper_iteration": int(num("first_paper_iteration")) if num("first_paper_iteration") is not None
            else None, "first_paper_SE_mJ": num("first_paper_SE_mJ"), "first_paper_D_mm": num("first_paper_D_mm")}


def set_rows(set_dir: Path, designs: list[int]) -> tuple[list[dict], dict]:
    """Every design of a committed set in the paper's terms, and the set's description."""
    from dataclasses import replace

    from fem.analysis import Model
    from fem.optim.optimize import Settings
    from loop.baseline.run import load_config, set_scene

    record = json.loads((set_dir / "set.json").read_text()) if (set_dir / "set.json").is_file() else None
    summary = json.loads((set_dir / "summary.json").read_text())
    config = summary["config"]
    settings = Settings.from_dict({k: v for k, v in config["settings"].items() if v is not None})
    with (set_dir / "table.csv").open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if int(r["design"]) in designs]
    has_designs = all((set_dir / f"design_{int(r['design']):02d}" / "design.npz").is_file() for r in rows)
    scene = set_scene(ROOT / config["scene"])
    if has_designs and rows:
        cfg = replace(load_config(ROOT / config["source"], level=config["level"]), init=config["init"])
        model = Model(scene)
        out = [reanalysed_row(set_dir, int(r["design"]), r, model, settings, cfg) for r in rows]
    else:
        out = [table_row(r, settings.cost, settings.n, scene.output.closing_sign) for r in rows]
    about = {"set": config["name"], "label": config["label"], "level": config["level"], "scene": config["scene"],
             "cost": settings.cost, "n": settings.n, "designs": len(out), "committed_designs": has_designs,
             "provenance": "set.json" if record else None}
    return out, about


def summarise(rows: list[dict]) -> dict:
    ok = [r for r in rows if r["status"] in SUCCESS and not r.get("returned_initial")]

    def span(key):
        vals = [r[key] for r in ok if r.get(key) is not None]
        return [min(vals), max(vals)] if vals else None

    def median(key):
        vals = [r[key] for r in ok if r.get(key) is not None]
        return statistics.median(vals) if vals else None

    known = [r for r in rows if r.get("returned_initial") is not None]
    passed = [r for r in ok if r.get("first_paper_iteration") is not None]
    return {"designs": len(rows), "returned_initial": sum(1 for r in known if r["returned_initial"]),
            "returned_initial_known": len(known), "found_a_design": len(ok),
            "airtight": sum(1 for r in ok if r["sealed"]),
            **{f"{k}_range": span(k) for k in ("D_mm", "SE_struct_mJ", "EL_W", "paper_cost", "D_over_SE")},
            **{f"{k}_median": median(k) for k in ("D_mm", "SE_struct_mJ", "EL_W", "paper_cost", "D_over_SE")},
            "passed_paper_range": len(passed),
            **{f"{k}_median": median(k) for k in ("first_paper_iteration", "first_paper_SE_mJ", "first_paper_D_mm")}}


def _fmt(v, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, list):
        return f"{_fmt(v[0], digits)} to {_fmt(v[1], digits)}"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def markdown(result: dict) -> str:
    lines = ["# The baseline against the paper, on the paper's terms", "",
             f"Written by `{result['command']}`. SE is the structure's `u^T K u` without the output spring's share; "
             "EL in W; the paper cost is the paper's phi with `L u = 5 D`, `B = 1 W`, `E_id = 0` (none for the "
             "exponential sets, whose A and B the paper does not give); \"found a design\" counts the designs that "
             "did not return the initial topology and did not fail. Ranges over those designs.", "",
             "| reading | level | set | designs | returned initial | found a design | airtight | D (mm) | SE (mJ) | "
             "EL (W) | paper cost | D/SE (mm/mJ) |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for entry in result["sets"]:
        s, a = entry["summary"], entry["about"]
        lines.append(f"| {entry['reading']} | {a['level']} | {a['set']} | {s['designs']} | "
                     f"{s['returned_initial']} of {s['returned_initial_known']} | {s['found_a_design']} | "
                     f"{s['airtight']} | {_fmt(s['D_mm_range'])} | {_fmt(s['SE_struct_mJ_range'])} | "
                     f"{_fmt(s['EL_W_range'])} | {_fmt(s['paper_cost_range'], 4)} | {_fmt(s['D_over_SE_range'])} |")
    lines += ["", "Medians over the designs found:", "",
              "| reading | level | set | D (mm) | SE (mJ) | EL (W) | paper cost | D/SE (mm/mJ) | SE source |",
              "|---|---|---|---|---|---|---|---|---|"]
    for entry in result["sets"]:
        s, a = entry["summary"], entry["about"]
        source = entry["rows"][0]["source"] if entry["rows"] else "-"
        lines.append(f"| {entry['reading']} | {a['level']} | {a['set']} | {_fmt(s['D_mm_median'])} | "
                     f"{_fmt(s['SE_struct_mJ_median'])} | {_fmt(s['EL_W_median'])} | "
                     f"{_fmt(s['paper_cost_median'], 4)} | {_fmt(s['D_over_SE_median'])} | {source} |")
    recorded = [e for e in result["sets"][1:] if e["summary"].get("passed_paper_range")]
    if recorded:
        lines += ["", "Where the runs passed through the paper's regime (the first iterate with D/SE in the paper's "
                  "12-24 mm/mJ, recorded by runs of this code; medians over the designs that did) and where they "
                  "ended:", "", "| reading | level | set | passed | iteration | SE there (mJ) | D there (mm) | "
                  "final SE (mJ) | final D (mm) |", "|---|---|---|---|---|---|---|---|---|"]
        for entry in recorded:
            s, a = entry["summary"], entry["about"]
            lines.append(f"| {entry['reading']} | {a['level']} | {a['set']} | {s['passed_paper_range']} of "
                         f"{s['found_a_design']} | {_fmt(s['first_paper_iteration_median'])} | "
                         f"{_fmt(s['first_paper_SE_mJ_median'])} | {_fmt(s['first_paper_D_mm_median'])} | "
                         f"{_fmt(s['SE_struct_mJ_median'])} | {_fmt(s['D_mm_median'])} |")
    return "\n".join(lines) + "\n"


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5))
    markers = {"defaults": "o", "paper reading": "s"}
    for c, entry in enumerate(result["sets"]):
        pts = [r for r in entry["rows"] if r["status"] in SUCCESS and not r.get("returned_initial")]
        if not pts:
            continue
        ax.scatter([r["SE_struct_mJ"] for r in pts], [r["D_mm"] for r in pts], s=18, color=f"C{c % 10}",
                   marker=markers[entry["reading"]], edgecolor="k", linewidth=0.3,
                   label=f"{entry['reading']}, {entry['about']['level']}, {entry['about']['set']} ({len(pts)})")
    paper = result["paper"]["rows"]
    ax.scatter([r["SE_struct_mJ"] for r in paper], [r["D_mm"] for r in paper], s=60, marker="*", color="k",
               label="paper, Table 1 (14)")
    ax.set_xscale("log")
    ax.set_xlabel("strain energy SE of the structure (mJ)")
    ax.set_ylabel("output displacement D (mm; negative closes)")
    ax.set_title("SE against D: the paper's linear designs and both readings (cf. the paper's Fig. 2d)", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=6, loc="lower left", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from loop.baseline.run import parse_designs

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", default=str(HERE / "results"))
    parser.add_argument("--out", default=str(HERE / "comparison"))
    parser.add_argument("--sets", default=",".join(SETS))
    parser.add_argument("--designs", default="0-19")
    args = parser.parse_args(argv)
    results, out = Path(args.results), Path(args.out)
    designs = parse_designs(args.designs, 20)
    sets = []
    for reading, sub in READINGS.items():
        base = results / sub if sub else results
        if not base.is_dir():
            continue
        for level_dir in sorted(p for p in base.iterdir() if p.is_dir() and p.name != "paper-reading"):
            for name in args.sets.split(","):
                set_dir = level_dir / name
                if not (set_dir / "table.csv").is_file():
                    continue
                rows, about = set_rows(set_dir, designs)
                print(f"{reading} {level_dir.name} {name}: {len(rows)} designs", file=sys.stderr, flush=True)
                sets.append({"reading": reading, "about": {**about, "path": repo_relative(set_dir)},
                             "summary": summarise(rows), "rows": rows})
    paper = paper_rows()
    result = {"command": " ".join(["python", repo_relative(Path(__file__))] + (argv if argv is not None
                                                                                else sys.argv[1:])),
              "paper": {"rows": paper, "summary": {**summarise(paper), "designs": 20,
                                                   "returned_initial": len(PAPER_RETURNED_INITIAL),
                                                   "returned_initial_known": 20}},
              "sets": sets}
    out.mkdir(parents=True, exist_ok=True)
    from fem.output.io import atomic_write_text

    atomic_write_text(out / "comparison.md", markdown({**result, "sets": [
        {"reading": "paper", "about": {"level": "2mm (printed)", "set": "lin"}, "summary": result["paper"]["summary"],
         "rows": [{"source": "Table 1"}]}, *sets]}))
    plot(result, out / "pareto.png")
    emit(result, out / "comparison.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
