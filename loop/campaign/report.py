"""Status and report of a campaign, read from its folder and its Optuna storage.

``campaign_status`` gathers, per round, the round's step, scorer and trial
counts (asked: complete, failed, running, waiting; seeded), the lab batch
and its measurements, the surrogate version; and over the campaign the
tested designs ranked by their measured first objective.

``write_report`` writes into ``<campaign>/report/``:

* ``history.png``: per round, the best measured value of the first objective
  in that round's batch and the best so far (N);
* ``pareto.png`` (several objectives): the measured values of the tested
  designs, pairwise for the first two objectives, with their Pareto front;
* ``designs.csv`` and ``designs.md``: every tested design (round, design id,
  trial, layers, the scorer and its values at promotion: the surrogate's
  acquisition, or the prior before one existed; measured values);
* ``report.json``: the status plus the files written.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from loop.campaign.state import CampaignPaths

__all__ = ["campaign_status", "write_report"]


def _counts(study: Any) -> dict[str, int]:
    out = {"complete": 0, "failed": 0, "running": 0, "waiting": 0, "seeded": 0, "interrupted": 0}
    for t in study.get_trials(deepcopy=False):
        origin = t.user_attrs.get("origin")
        if origin == "seeded":
            out["seeded"] += 1
            continue
        state = t.state.name
        if state == "COMPLETE":
            out["complete"] += 1
        elif state == "FAIL":
            out["failed"] += 1
            if t.user_attrs.get("final") is False:
                out["interrupted"] += 1
        elif state == "RUNNING":
            out["running"] += 1
        elif state == "WAITING":
            out["waiting"] += 1
    return out


def campaign_status(paths: CampaignPaths) -> dict[str, Any]:
    """The state of a campaign (module docstring) as a JSON-ready dict."""
    import optuna

    from loop.campaign.config import resolve_storage
    from loop.campaign.storage import open_storage, round_study_name

    config = paths.read_config()["config"]
    rounds = paths.read_rounds()
    objectives = config["acquisition"]["objectives"]
    first = objectives[0]
    spec = resolve_storage(config["storage"], paths.root)
    storage = open_storage(spec)
    names = {s.study_name for s in optuna.get_all_study_summaries(storage, include_best_trial=False)}
    out_rounds = []
    tested = []
    for rec in rounds:
        k = rec["round"]
        name = round_study_name(config["name"], k)
        counts = _counts(optuna.load_study(study_name=name, storage=storage)) if name in names else {}
        promoted = {e["design_id"]: e for e in rec.get("promoted") or []}
        measured = rec.get("measured") or {}
        for d in rec.get("batch") or []:
            e = promoted.get(d, {})
            tested.append({"round": k, "design_id": d, "trial": e.get("trial"), "layers": e.get("layers"),
                           "predicted": dict(zip(objectives, e.get("values") or [], strict=False)),
                           "scorer": (e.get("scores") or {}).get("scorer"), "measured": measured.get(d, {})})
        best = max((v.get(first) for v in measured.values() if v.get(first) is not None), default=None)
        sur = rec.get("surrogate") or {}
        out_rounds.append({"round": k, "status": rec.get("status"), "scorer": rec.get("scorer"), "trials": counts,
                           "promoted": len(rec.get("promoted") or []), "batch": rec.get("batch") or [],
                           "best_measured_N": best, "surrogate": sur.get("version"),
                           "surrogate_note": sur.get("error") or sur.get("skipped")})
    ranked = sorted((t for t in tested if t["measured"].get(first) is not None),
                    key=lambda t: -t["measured"][first])
    current = None
    if (paths.registry / "current.json").is_file():
        from surrogate.registry import Registry

        current = Registry(paths.registry).current()
    done = sum(r["status"] == "done" for r in out_rounds)
    return {"name": config["name"], "mode": config["mode"], "folder": str(paths.root), "storage": spec,
            "objectives": objectives, "rounds_planned": config["rounds"], "rounds_done": done,
            "rounds": out_rounds, "tested": tested, "best": ranked[:10], "surrogate_current": current,
            "study_names": sorted(n for n in names if n.startswith(config["name"] + "/"))}


def _figure(size: tuple[float, float]) -> tuple[Any, Any]:
    """A bare matplotlib figure (no pyplot state) and its axes."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=size)
    return fig, fig.add_subplot()


def _save(fig: Any, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from fem.io import atomic_write_bytes

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=100)
    return atomic_write_bytes(path, buf.getvalue())


def _plot_history(status: dict, path: Path) -> Path:
    rounds = [r["round"] for r in status["rounds"]]
    best = [r["best_measured_N"] for r in status["rounds"]]
    so_far, run = [], None
    for b in best:
        if b is not None:
            run = b if run is None else max(run, b)
        so_far.append(run)
    fig, ax = _figure((5.5, 3.5))
    ax.plot(rounds, [float("nan") if b is None else b for b in best], "o", label="best of the round's batch")
    ax.plot(rounds, [float("nan") if b is None else b for b in so_far], "-", label="best so far")
    ax.set_xlabel("round")
    ax.set_ylabel(f"measured {status['objectives'][0]} retention force (N)")
    ax.set_xticks(rounds or [1])
    ax.set_title(f"{status['name']} ({status['mode'].replace('_', ' ')})")
    ax.legend(fontsize=8)
    return _save(fig, path)


def _plot_pareto(status: dict, path: Path) -> Path | None:
    import numpy as np

    from loop.campaign.selection import pareto_ranks

    a, b = status["objectives"][:2]
    pts = [(t["measured"][a], t["measured"][b], t["design_id"]) for t in status["tested"]
           if a in t["measured"] and b in t["measured"]]
    if not pts:
        return None
    v = np.array([(p[0], p[1]) for p in pts])
    front = pareto_ranks(v) == 0
    fig, ax = _figure((5.0, 4.0))
    ax.scatter(v[~front, 0], v[~front, 1], c="0.6", label="tested")
    order = np.argsort(v[front, 0])
    ax.plot(v[front, 0][order], v[front, 1][order], "o-", c="C3", label="Pareto front (measured)")
    ax.set_xlabel(f"{a} (N)")
    ax.set_ylabel(f"{b} (N)")
    ax.legend(fontsize=8)
    ax.set_title(f"{status['name']}: measured objectives")
    return _save(fig, path)


def _designs_table(status: dict) -> tuple[str, str]:
    objs = status["objectives"]
    header = ["round", "design_id", "trial", "layers", "scorer", *[f"score_{o}" for o in objs],
              *[f"measured_{o}_N" for o in objs]]
    rows = []
    for t in status["tested"]:
        rows.append([t["round"], t["design_id"], t["trial"], t["layers"], t["scorer"],
                     *[t["predicted"].get(o) for o in objs], *[t["measured"].get(o) for o in objs]])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows([["" if c is None else c for c in r] for r in rows])

    def cell(c: Any) -> str:
        return "-" if c is None else f"{c:.4g}" if isinstance(c, float) else str(c)

    md = [f"# Campaign {status['name']}: designs tested", "",
          f"{len(rows)} design(s) over {status['rounds_done']} finished round(s); surrogate "
          f"{status['surrogate_current'] or 'none'}.", "", "| " + " | ".join(header) + " |",
          "|" + "---|" * len(header)]
    md += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    return buf.getvalue(), "\n".join(md) + "\n"


def write_report(paths: CampaignPaths, out: str | Path | None = None) -> dict[str, Any]:
    """Write the report files (module docstring); returns the status with ``files`` added."""
    from fem.io import atomic_write_json, atomic_write_text

    folder = Path(out) if out is not None else paths.report
    folder.mkdir(parents=True, exist_ok=True)
    status = campaign_status(paths)
    files = {"history": str(_plot_history(status, folder / "history.png"))}
    if len(status["objectives"]) > 1:
        pareto = _plot_pareto(status, folder / "pareto.png")
        if pareto is not None:
            files["pareto"] = str(pareto)
    text_csv, text_md = _designs_table(status)
    files["designs_csv"] = str(atomic_write_text(folder / "designs.csv", text_csv))
    files["designs_md"] = str(atomic_write_text(folder / "designs.md", text_md))
    status["files"] = files
    atomic_write_json(folder / "report.json", status)
    files["json"] = str(folder / "report.json")
    return status
