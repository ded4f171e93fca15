"""Status and report of a campaign, read from its folder and its Optuna storage.

``campaign_status`` gathers, per round, the round's step, scorer (and what its
score is: :func:`score_kind`) and trial counts (asked: complete, failed,
running, waiting; seeded), the lab batch and its measurements, the surrogate
version; and over the campaign the tested designs, with the score that chose
each for the lab and its measured values, ranked by the first objective.
With ``trials=True`` each round also lists its screening trials' scores.

What a score is depends on the round's scorer:

* the **prior** (before a surrogate exists, or while the rank gate withholds it): not a
  force but a TO result, in its own units: ``-cost``, the negative final TO
  cost (``mm/mJ`` for the paper's costs with ``n = 1``, ``mm/mJ^(1/n)``
  otherwise; ``mJ`` for compliance), or ``closing``, the closing
  displacement (mm); it ranks designs, its values are no force;
* a **surrogate** version: the acquisition of the predicted retention force,
  in N (``mean``: the predicted force; ``ucb``: mean + kappa std; ``ei``: the
  expected improvement over the best measured force).

``write_report`` writes into ``<campaign>/report/`` (figures from
:mod:`loop.campaign.figures`):

* ``history.png``: per round, every screening trial's score (a panel per
  kind of score, in its units) and every tested design's measured force (N),
  with best-so-far lines;
* ``gallery.png``: the tested designs (mid-y slice of each material map),
  titled with id, round and measured force;
* ``scorer.png``: for the first objective, measured force against the score
  that chose each tested design, with Spearman's rank correlation;
* ``pareto.png`` (two or more objectives only): the measured values of the
  tested designs, pairwise, with their Pareto front;
* ``designs.csv`` and ``designs.md``: every tested design (round, design id,
  trial, layers, ``score_kind``; the score in columns named by kind and unit:
  ``prior_<objective>_<unit>``, or ``ucb_``/``ei_<objective>_N`` with
  ``predicted_<objective>_N`` and its std; measured values in N);
* ``report.md``: the summary, what the scores are, the figures and the table;
* ``report.json``: the status (with trials) plus the figures' data and the files written.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from loop.campaign.state import CampaignPaths

__all__ = ["campaign_status", "score_kind", "write_report"]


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


def score_kind(scorer: dict | None, config: dict, level: str = "full") -> dict[str, Any]:
    """What the scores of a round's scorer are (module docstring).

    Parameters
    ----------
    scorer : dict or None
        The round record's ``scorer`` (``{"kind": "prior", "prior": ...}`` or ``{"kind": "surrogate",
        "version": ...}``).
    config : dict
        The campaign's resolved config (``campaign.json``'s ``config``).
    level : {'full', 'screening'}
        The fidelity level of the scored run folders (a prior's unit follows its cost settings).

    Returns
    -------
    dict
        ``kind`` (``prior``, ``surrogate`` or None), ``scorer`` (the label trials record), ``quantity``,
        ``unit``, ``short`` and ``label`` (one line each), and ``column``, its table column with ``{}`` for the
        objective's name (``column.format("sphere")``).
    """
    acq = config.get("acquisition") or {}
    if not scorer or scorer.get("kind") not in ("prior", "surrogate"):
        return {"kind": None, "scorer": None, "quantity": None, "unit": None, "short": "-",
                "label": "no scorer recorded", "column": "score_{}"}
    if scorer["kind"] == "surrogate":
        version, kind = scorer.get("version"), acq.get("kind", "ucb")
        quantity = {"ucb": f"UCB of the predicted retention force (mean + {acq.get('kappa', 1.0):g} std)",
                    "ei": f"expected improvement of the predicted retention force over the best measured "
                          f"(xi = {acq.get('xi', 0.0):g} N)",
                    "mean": "predicted retention force (mean)"}.get(kind, f"{kind} of the predicted force")
        return {"kind": "surrogate", "scorer": f"surrogate:{version}:{kind}", "version": version,
                "acquisition": kind, "quantity": quantity, "unit": "N", "short": f"surrogate {version} {kind} [N]",
                "label": f"surrogate {version}: {quantity} [N]",
                "column": "predicted_{}_N" if kind == "mean" else f"{kind}_{{}}_N"}
    prior = scorer.get("prior") or acq.get("prior", "cost")
    if prior == "closing":
        quantity, unit, short = "closing displacement of the output edge (TO result)", "mm", "closing"
    else:
        settings = ((config.get(level) or {}).get("settings")) or {}
        cost, n = settings.get("cost", "lin"), settings.get("n", 1.0)
        drawn = (config.get("space") or {}).get("cost_n") is not None
        if cost == "compliance":
            unit = "mJ"
        else:
            unit = "mm/mJ" if n == 1 and not drawn else "mm/mJ^(1/n)"
        quantity, short = f"negative final TO cost ({cost})", f"-cost ({cost})"
    return {"kind": "prior", "scorer": f"prior:{prior}", "prior": prior, "quantity": quantity, "unit": unit,
            "short": f"prior {short} [{unit}]", "label": f"prior: {quantity} [{unit}], a rank, not a force",
            "column": f"prior_{{}}_{unit.replace('/', '_per_', 1)}", "withheld": scorer.get("withheld")}


def _screening(study: Any, objectives: list[str]) -> list[dict]:
    """The finished asked trials of a round study: number, design id and values per objective."""
    out = []
    for t in study.get_trials(deepcopy=False):
        if t.user_attrs.get("origin") != "asked" or t.state.name != "COMPLETE" or t.values is None:
            continue
        out.append({"trial": t.number, "design_id": t.user_attrs.get("design_id"),
                    "values": dict(zip(objectives, t.values, strict=False))})
    return out


def campaign_status(paths: CampaignPaths, trials: bool = False) -> dict[str, Any]:
    """The state of a campaign (module docstring) as a JSON-ready dict.

    Parameters
    ----------
    paths : CampaignPaths
    trials : bool
        Also list each round's screening trials (``rounds[i]["screening"]``: trial, design id, values).
    """
    import optuna

    from loop.campaign.config import resolve_storage
    from loop.campaign.secrets import redact
    from loop.campaign.storage import open_storage, round_study_name

    config = paths.read_config()["config"]
    rounds = paths.read_rounds()
    objectives = config["acquisition"]["objectives"]
    first = objectives[0]
    trial_level = "full" if config.get("mode") == "open_loop" else "screening"
    spec = resolve_storage(config["storage"], paths.root)
    storage = open_storage(spec)
    names = {s.study_name for s in optuna.get_all_study_summaries(storage, include_best_trial=False)}
    out_rounds = []
    tested = []
    for rec in rounds:
        k = rec["round"]
        name = round_study_name(config["name"], k)
        study = optuna.load_study(study_name=name, storage=storage) if name in names else None
        counts = _counts(study) if study is not None else {}
        promoted = {e["design_id"]: e for e in rec.get("promoted") or []}
        measured = rec.get("measured") or {}
        kind = score_kind(rec.get("scorer"), config, "full")
        for d in rec.get("batch") or []:
            e = promoted.get(d, {})
            scores = e.get("scores") or {}
            values = dict(zip(objectives, e.get("values") or [], strict=False))
            entry = {"round": k, "design_id": d, "trial": e.get("trial"), "layers": e.get("layers"),
                     "run_dir": e.get("run_dir"), "scorer": scores.get("scorer"),
                     "score": {**{key: kind[key] for key in ("kind", "short", "label", "unit", "column")},
                               "values": values},
                     "measured": measured.get(d, {})}
            if kind["kind"] == "surrogate":
                entry["predicted_N"] = scores.get("mean_N") or {}
                entry["predicted_std_N"] = scores.get("std_N") or {}
            tested.append(entry)
        best = max((v.get(first) for v in measured.values() if v.get(first) is not None), default=None)
        sur = rec.get("surrogate") or {}
        row = {"round": k, "status": rec.get("status"), "scorer": rec.get("scorer"),
               "score_kind": score_kind(rec.get("scorer"), config, trial_level), "trials": counts,
               "promoted": len(rec.get("promoted") or []), "batch": rec.get("batch") or [],
               "best_measured_N": best, "surrogate": sur.get("version"),
               "surrogate_note": sur.get("error") or sur.get("skipped")}
        if trials:
            row["screening"] = _screening(study, objectives) if study is not None else []
        out_rounds.append(row)
    ranked = sorted((t for t in tested if t["measured"].get(first) is not None),
                    key=lambda t: -t["measured"][first])
    current = None
    if (paths.registry / "current.json").is_file():
        from surrogate.registry import Registry

        current = Registry(paths.registry).current()
    done = sum(r["status"] == "done" for r in out_rounds)
    return {"name": config["name"], "mode": config["mode"], "folder": str(paths.root), "storage": redact(spec),
            "objectives": objectives, "rounds_planned": config["rounds"], "rounds_done": done,
            "rounds": out_rounds, "tested": tested, "best": ranked[:10], "surrogate_current": current,
            "study_names": sorted(n for n in names if n.startswith(config["name"] + "/"))}


def _columns(status: dict) -> list[tuple[str, Any]]:
    """The score columns of the designs table: (header, value of a tested entry), named by kind and unit."""
    patterns = []
    for t in status["tested"]:
        pat = t["score"]["column"]
        if pat not in patterns and pat != "predicted_{}_N":
            patterns.append(pat)
    surrogate = any(t["score"]["kind"] == "surrogate" for t in status["tested"])
    cols: list[tuple[str, Any]] = []
    for o in status["objectives"]:
        for pat in patterns:
            cols.append((pat.format(o), lambda t, o=o, pat=pat: t["score"]["values"].get(o)
                         if t["score"]["column"] == pat else None))
        if surrogate:
            cols.append((f"predicted_{o}_N", lambda t, o=o: (t.get("predicted_N") or {}).get(o)))
            cols.append((f"predicted_{o}_std_N", lambda t, o=o: (t.get("predicted_std_N") or {}).get(o)))
    return cols


def _score_legend(status: dict) -> list[str]:
    """One markdown line per kind of score that chose tested designs: what it is and the rounds it scored."""
    seen: dict[str, list[int]] = {}
    for t in status["tested"]:
        rounds = seen.setdefault(t["score"]["label"], [])
        if t["round"] not in rounds:
            rounds.append(t["round"])
    return [f"- round(s) {', '.join(map(str, rs))}: {label}" for label, rs in seen.items()]


def _designs_table(status: dict) -> tuple[str, list[str]]:
    """The designs table as CSV text and as markdown lines."""
    objs = status["objectives"]
    score_cols = _columns(status)
    header = ["round", "design_id", "trial", "layers", "score_kind", *[h for h, _ in score_cols],
              *[f"measured_{o}_N" for o in objs]]
    rows = [[t["round"], t["design_id"], t["trial"], t["layers"], t["score"]["short"],
             *[f(t) for _, f in score_cols], *[t["measured"].get(o) for o in objs]] for t in status["tested"]]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows([["" if c is None else c for c in r] for r in rows])

    def cell(c: Any) -> str:
        return "-" if c is None else f"{c:.4g}" if isinstance(c, float) else str(c)

    md = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    return buf.getvalue(), md


def _summary(status: dict) -> list[str]:
    first = status["objectives"][0]
    best = status["best"][0] if status["best"] else None
    lines = [f"{len(status['tested'])} design(s) tested over {status['rounds_done']} finished round(s) of "
             f"{status['rounds_planned']} ({status['mode'].replace('_', ' ')}); objectives "
             f"{', '.join(status['objectives'])}; surrogate {status['surrogate_current'] or 'none'}."]
    if best is not None:
        lines.append(f"Best measured {first}: {best['design_id']} (round {best['round']}), "
                     f"{best['measured'][first]:.4g} N.")
    return lines


FIGURE_TITLE = {"history": "History", "gallery": "Tested designs", "scorer": "Score against measured force",
                "pareto": "Pareto front"}
FIGURE_TEXT = {
    "history": "every screening trial's score per round (a panel per kind of score, in its units) and every tested "
               "design's measured force (N), with best-so-far lines",
    "gallery": "the tested designs: material map at mid-y (x across, z up), with id, round and measured force",
    "scorer": "measured force against the score that chose each tested design, with Spearman's rank correlation "
              "(how well the scorer ranked)",
    "pareto": "measured objectives of the tested designs, pairwise, with their Pareto front",
}


def _markdown(status: dict, table: list[str], pngs: dict[str, str], ranking: dict) -> tuple[str, str]:
    """``designs.md`` and ``report.md``."""
    legend = ["What the score columns are (the score that chose each design for the lab, at the full level):", "",
              *_score_legend(status), "", "The prior is a TO result, not a force: compare it with the measured "
              "force by rank only.", ""] if status["tested"] else []
    designs = [f"# Campaign {status['name']}: designs tested", "", *_summary(status), "", *legend, *table]
    rho = [f"- {g['kind']} ({g['label']}): Spearman rho "
           f"{'n/a' if g['spearman'] is None else format(g['spearman'], '.2f')} over {g['n']} design(s)"
           for g in ranking["groups"]]
    report = [f"# Campaign {status['name']}", "", *_summary(status), ""]
    report += ["## Figures", ""]
    for key, name in pngs.items():
        report += [f"### {FIGURE_TITLE[key]}", "", FIGURE_TEXT[key][0].upper() + FIGURE_TEXT[key][1:] + ".", "",
                   f"![{key}]({name})", ""]
        if key == "scorer":
            report += [f"How well the scorer ranked the tested designs by measured {ranking['objective']}:", "",
                       *(rho or ["- no tested design with a score and a measurement yet"]), ""]
    if len(status["objectives"]) < 2:
        report += ["(One objective: no Pareto front.)", ""]
    report += ["## Designs tested", "", *legend, *table]
    return "\n".join(designs) + "\n", "\n".join(report) + "\n"


def write_report(paths: CampaignPaths, out: str | Path | None = None) -> dict[str, Any]:
    """Write the report files (module docstring); returns the status with ``figures`` and ``files`` added."""
    from fem.output.io import atomic_write_json, atomic_write_text, json_safe
    from loop.campaign import figures

    folder = Path(out) if out is not None else paths.report
    folder.mkdir(parents=True, exist_ok=True)
    status = campaign_status(paths, trials=True)
    history = figures.history_series(status)
    gallery = figures.gallery_series(status, paths.root)
    ranking = figures.scorer_series(status)
    drawn: dict[str, Any] = {"history": (figures.history_figure(status, history), history),
                             "gallery": (figures.gallery_figure(status, paths.root, gallery), gallery),
                             "scorer": (figures.scorer_figure(status, ranking), ranking)}
    if len(status["objectives"]) >= 2:
        pareto = figures.pareto_series(status)
        drawn["pareto"] = (figures.pareto_figure(status, pareto), pareto)
    files: dict[str, str] = {}
    data: dict[str, Any] = {}
    for key, (fig, series) in drawn.items():
        files[key] = str(figures.save_png(fig, folder / f"{key}.png"))
        data[key] = series
    data["gallery"] = {**gallery, "designs": [{k: v for k, v in d.items() if not k.startswith("_")}
                                              for d in gallery["designs"]]}
    text_csv, table = _designs_table(status)
    designs_md, report_md = _markdown(status, table, {k: f"{k}.png" for k in drawn}, ranking)
    files["designs_csv"] = str(atomic_write_text(folder / "designs.csv", text_csv))
    files["designs_md"] = str(atomic_write_text(folder / "designs.md", designs_md))
    files["report_md"] = str(atomic_write_text(folder / "report.md", report_md))
    files["json"] = str(folder / "report.json")
    status["figures"] = {key: {"file": f"{key}.png", "shows": FIGURE_TEXT[key], "data": data[key]} for key in drawn}
    status["scorer_ranking"] = {"objective": ranking["objective"],
                                "groups": [{k: v for k, v in g.items() if k != "points"} for g in ranking["groups"]]}
    status["files"] = files
    atomic_write_json(folder / "report.json", json_safe(status))
    return status
