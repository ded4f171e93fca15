"""Does the learned surrogate steer a campaign? Four arms at equal lab budget over paired seeds (issue 19).

Usage (from the repository root; resumable: finished campaigns are read back, killed ones resume)::

    python experiments/campaigns/benchmark_surrogate.py [--seeds 100-109] [--workers 2]
        [--out runs/surrogate-bench] [--report experiments/campaigns/benchmark-surrogate]

The design, decided before any result (arms, seeds, metric):

* **Arms** (configs in ``surrogate_bench/``, 20 tested designs each: 5 rounds x 4):
  (a) ``open.toml``, the paper's open loop: random genomes, each optimised at the full level and tested;
  (b) ``prior.toml``, TPE scored by the prior only (the screening run's closing displacement);
  (c) ``frozen.toml``, TPE scored by the frozen pretrained surrogate (the shipped model, no gate);
  (d) ``updated.toml``, TPE on the pretrained surrogate with the in-campaign correction and the rank gate.
  (b), (c) and (d) differ in their ``[surrogate]`` table only, so they spend the same topology-optimisation
  compute (12 screening trials of 20 MMA iterations and 4 promotions of 40 a round); (a) spends 20 x 40.
  The report gives every arm's MMA iterations.
* **Seeds** 100-109 by default: ten, paired across arms (seed ``s`` sets the sampler of every closed arm and
  the random genomes of the open arm); the pretraining genomes come from another generator
  (``experiments/surrogate/make_pairs.py``), so no seed's designs are in the pretraining data.
* **Metric**: per seed and arm, the best measured sphere force (N) over the 20 tested designs (the mean of the
  lab's repeats at the centre pose); and how many of them hold the sphere (> 0.05 N). The main contrast is
  (d) against (b): the per-seed ratio best_d / best_b, its median and geometric mean over seeds, and a
  bootstrap 90 % interval of the geometric mean (10,000 resamples of the seeds, generator seed 0); also
  (d) against (a), and the seeds where (d) beats (b). Targets (issue 19): median (d)/(b) >= 1.25 with the
  interval's lower end above 1, median (d)/(a) >= 1.5.

Writes ``benchmark_surrogate.json`` (keys ``seeds``, ``arms``, ``ratio_d_over_b``, ``ratio_d_over_a``,
``wins_d_over_b``, ``rank_correlations``, ``runs``) beside this script, and to ``--report`` the report
(``benchmark.md``), the figure (``best_so_far.png``: best force so far per lab round, median and range over
seeds per arm) and each campaign's ``rounds.json``.

``--from-json RESULT`` writes the report, the figure and the campaigns' ``rounds.json`` (from ``--out``) again from
a finished result file (a report of newer code on the same measurements; the file keeps the run's ``commit`` and
gains ``report_commit``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

from experiments.campaigns.benchmark import HOLDS_N, run_one  # noqa: E402

ARMS = {"a": "open", "b": "prior", "c": "frozen", "d": "updated"}
CONFIGS = {arm: HERE / "surrogate_bench" / f"{name}.toml" for arm, name in ARMS.items()}
RESULT = HERE / "benchmark_surrogate.json"
TARGETS = {"d_over_b_median": 1.25, "d_over_b_ci90_low": 1.0, "d_over_a_median": 1.5}
BOOTSTRAP = 10_000


def parse_seeds(text: str) -> list[int]:
    """``'100-109'`` or ``'1,2,5'``."""
    if "-" in text:
        lo, hi = (int(v) for v in text.split("-"))
        return list(range(lo, hi + 1))
    return [int(v) for v in text.split(",")]


def campaign_extras(campaign_dir: Path) -> dict:
    """The MMA iterations behind a campaign (every run folder) and its rounds' scorers and rank correlations."""
    iterations = 0
    for result in (campaign_dir / "designs").glob("*/result.json"):
        iterations += int(json.loads(result.read_text()).get("iterations") or 0)
    from loop.campaign.state import CampaignPaths

    rounds = CampaignPaths(campaign_dir).read_rounds()
    per_round = []
    for r in rounds:
        s = r.get("surrogate") or {}
        per_round.append({"round": r["round"], "scorer": (r.get("scorer") or {}).get("kind"),
                          "surrogate_spearman": s.get("surrogate_spearman"),
                          "prior_spearman": s.get("prior_spearman"), "r2": s.get("r2"),
                          "update_seconds": s.get("seconds")})
    return {"mto_iterations": iterations, "rounds": per_round}


def copy_rounds(campaign_dir: Path, dest: Path) -> None:
    """Copy a campaign's ``rounds.json`` to ``dest`` with every path inside the campaign folder made relative to
    it (campaigns of code before the round records were made relative named their log files by absolute path)."""
    roots = {f"{campaign_dir.absolute()}/", f"{campaign_dir.resolve()}/"}  # as named, and through any link

    def relative(value):
        if isinstance(value, str):
            root = next((r for r in roots if value.startswith(r)), "")
            return value[len(root):]
        if isinstance(value, list):
            return [relative(v) for v in value]
        if isinstance(value, dict):
            return {k: relative(v) for k, v in value.items()}
        return value

    from fem.output.io import atomic_write_text

    rounds = relative(json.loads((campaign_dir / "rounds.json").read_text()))
    atomic_write_text(dest, json.dumps(rounds, indent=2) + "\n")


def ratio_summary(top: list[float | None], bottom: list[float | None], seed: int = 0) -> dict:
    """Median and geometric mean of per-seed ratios, and a bootstrap 90 % interval of the geometric mean."""
    ratios = [t / b for t, b in zip(top, bottom, strict=True) if t is not None and b is not None and b > 0 and t > 0]
    if not ratios:
        return {"per_seed": [], "median": None, "geomean": None, "ci90": None, "seeds_used": 0}
    logs = np.log(ratios)
    rng = np.random.default_rng(seed)
    boots = np.exp(rng.choice(logs, size=(BOOTSTRAP, logs.size), replace=True).mean(axis=1))
    return {"per_seed": [float(r) for r in ratios], "median": float(statistics.median(ratios)),
            "geomean": float(np.exp(logs.mean())),
            "ci90": [float(np.percentile(boots, 5)), float(np.percentile(boots, 95))], "seeds_used": len(ratios)}


def rank_correlations(arms: dict) -> dict:
    """Per arm and lab round, over the seeds: how often the surrogate scored the round, and the median Spearman
    correlations with the measured force of the surrogate's out-of-fold predictions and of the prior, on every
    design tested up to and including that round (what the gate weighs for the next round), and the median seconds
    of the update."""

    def median(values):
        values = [v for v in values if v is not None]
        return float(statistics.median(values)) if values else None

    out: dict[str, list[dict]] = {}
    for arm, data in arms.items():
        per_seed = data["rounds"]
        n_rounds = max((len(r) for r in per_seed), default=0)
        rows = []
        for k in range(n_rounds):
            at_k = [r[k] for r in per_seed if len(r) > k]
            rows.append({"round": k + 1, "seeds": len(at_k),
                         "surrogate_scored": sum(r["scorer"] == "surrogate" for r in at_k),
                         "surrogate_spearman_median": median(r["surrogate_spearman"] for r in at_k),
                         "prior_spearman_median": median(r["prior_spearman"] for r in at_k),
                         "surrogate_not_worse": sum(r["surrogate_spearman"] is not None and r["prior_spearman"]
                                                    is not None and r["surrogate_spearman"] >= r["prior_spearman"]
                                                    for r in at_k),
                         "update_seconds_median": median(r["update_seconds"] for r in at_k)})
        out[arm] = rows
    return out


def plot(runs: dict, seeds: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), constrained_layout=True)
    for arm, name in ARMS.items():
        curves = np.array([[np.nan if v is None else v for v in runs[(arm, s)]["best_so_far_by_round"]]
                           for s in seeds], float)
        x = np.arange(1, curves.shape[1] + 1)
        ax.plot(x, np.nanmedian(curves, axis=0), "-o", label=f"({arm}) {name}: median")
        ax.fill_between(x, np.nanmin(curves, axis=0), np.nanmax(curves, axis=0), alpha=0.15)
    ax.set_xticks(np.arange(1, curves.shape[1] + 1))
    ax.set_xlabel("lab round (4 tested designs each)")
    ax.set_ylabel("best measured sphere force so far (N)")
    ax.set_title(f"four arms, {len(seeds)} paired seeds (band: range over seeds)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _fmt(v: float | None, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def markdown(summary: dict) -> str:
    arms, seeds = summary["arms"], summary["seeds"]
    lines = ["# Does the surrogate steer? Four arms, equal lab budget (issue 19), measured", "",
             f"Command: `{summary['command']}` at commit `{summary['commit']}`, {summary['wall_seconds']:.0f} s "
             f"wall in this invocation on {summary['cpu']}.", "",
             "| seed | " + " | ".join(f"({a}) {ARMS[a]} best (N)" for a in ARMS) + " | d / b | d / a |",
             "|---|" + "---|" * (len(ARMS) + 2)]
    for i, s in enumerate(seeds):
        best = [arms[a]["best_force_N"][i] for a in ARMS]
        db = best[3] / best[1] if best[1] and best[3] else None
        da = best[3] / best[0] if best[0] and best[3] else None
        lines.append(f"| {s} | " + " | ".join(_fmt(b, 3) for b in best) + f" | {_fmt(db)} | {_fmt(da)} |")
    lines += ["", "| arm | median best (N) | holding (of 20, median) | MMA iterations per seed (mean) |",
              "|---|---|---|---|"]
    for a in ARMS:
        best = [b for b in arms[a]["best_force_N"] if b is not None]
        lines.append(f"| ({a}) {ARMS[a]} | {_fmt(statistics.median(best) if best else None, 3)} | "
                     f"{statistics.median(arms[a]['holding'])} | {statistics.mean(arms[a]['mto_iterations']):.0f} |")
    for key, label in (("ratio_d_over_b", "(d) / (b)"), ("ratio_d_over_a", "(d) / (a)")):
        r = summary[key]
        ci = "-" if r["ci90"] is None else f"[{r['ci90'][0]:.2f}, {r['ci90'][1]:.2f}]"
        lines.append(f"\n{label}: median {_fmt(r['median'])}, geometric mean {_fmt(r['geomean'])}, bootstrap "
                     f"90 % interval {ci} over {r['seeds_used']} seeds.")
    ranks = summary.get("rank_correlations") or rank_correlations(arms)
    lines += ["", "Rank correlations with the measured force, on every design tested up to the round (medians over "
              "seeds; the gate of arm (d) weighs them for the next round), and who scored the round:", "",
              "| arm | round | surrogate scored (seeds) | Spearman surrogate | Spearman prior | surrogate not worse "
              "(seeds) | update (s) |", "|---|---|---|---|---|---|---|"]
    for arm in ("c", "d"):
        for row in ranks.get(arm, []):
            lines.append(f"| ({arm}) {ARMS[arm]} | {row['round']} | {row['surrogate_scored']} of {row['seeds']} | "
                         f"{_fmt(row['surrogate_spearman_median'])} | {_fmt(row['prior_spearman_median'])} | "
                         f"{row['surrogate_not_worse']} of {row['seeds']} | {_fmt(row['update_seconds_median'])} |")
    lines += [f"\n(d) beats (b) on {summary['wins_d_over_b']} of {len(seeds)} seeds.", "",
              "Targets: " + ", ".join(f"{k} {'met' if summary['targets_met'][k] else 'not met'}" for k in TARGETS),
              "", "![best so far per round](best_so_far.png)", ""]
    return "\n".join(lines)


def report_from_json(result: Path, report: Path, campaigns: Path) -> int:
    """The report and figure of a finished benchmark from its result file, with the derived keys added to it, and
    the ``rounds.json`` of each of its campaigns found under ``campaigns``."""
    from experiments.bench.machine import git_commit
    from fem.output.io import atomic_write_json, atomic_write_text

    try:
        summary = json.loads(result.read_text())
    except (OSError, ValueError) as exc:
        raise SystemExit(f"--from-json {result}: cannot read it as JSON ({exc})") from None
    missing = [k for k in ("seeds", "arms", "runs", "ratio_d_over_b", "ratio_d_over_a", "wins_d_over_b",
                           "targets_met", "command", "commit", "cpu", "wall_seconds") if k not in summary]
    if missing:
        raise SystemExit(f"--from-json {result}: not a result of this benchmark (no {', '.join(missing)}); give the "
                         "benchmark_surrogate.json a finished run wrote")
    summary["rank_correlations"] = rank_correlations(summary["arms"])
    summary["report_commit"] = git_commit()
    runs = {(r["loop"], r["seed"]): r for r in summary["runs"]}
    report.mkdir(parents=True, exist_ok=True)
    atomic_write_json(result, summary)
    atomic_write_text(report / "benchmark.md", markdown(summary))
    plot(runs, summary["seeds"], report / "best_so_far.png")
    for r in summary["runs"]:
        if (campaigns / r["campaign"] / "rounds.json").is_file():
            (report / r["campaign"]).mkdir(exist_ok=True)
            copy_rounds(campaigns / r["campaign"], report / r["campaign"] / "rounds.json")
    print(json.dumps({k: summary[k] for k in ("ratio_d_over_b", "ratio_d_over_a", "wins_d_over_b", "targets_met")},
                     indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="100-109", help="paired seeds: 'LO-HI' or a comma list (default 100-109)")
    parser.add_argument("--workers", type=int, default=2, help="campaigns run at once (one BLAS thread each)")
    parser.add_argument("--out", default=str(ROOT / "runs" / "surrogate-bench"), help="the campaigns' folder")
    parser.add_argument("--report", default=str(HERE / "benchmark-surrogate"),
                        help="report, figure and each campaign's rounds.json")
    parser.add_argument("--result", default=str(RESULT), help="the JSON result file")
    for arm in ARMS:
        parser.add_argument(f"--{arm}", default=str(CONFIGS[arm]), help=f"config of arm ({arm}), {ARMS[arm]}")
    parser.add_argument("--from-json", metavar="RESULT",
                        help="write the report, the figure and the campaigns' rounds.json (from --out) from a "
                             "finished result file (runs nothing); adds what it derives (rank_correlations) and the "
                             "report's commit to the file")
    args = parser.parse_args(argv)
    if args.from_json:
        return report_from_json(Path(args.from_json), Path(args.report), Path(args.out))
    seeds = parse_seeds(args.seeds)
    configs = {arm: getattr(args, arm) for arm in ARMS}
    jobs = [(arm, s) for s in seeds for arm in ARMS]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        done = list(pool.map(run_one, *zip(*jobs, strict=True), [args.out] * len(jobs),
                             [configs[arm] for arm, _ in jobs]))
    runs = {(r["loop"], r["seed"]): r for r in done}
    report = Path(args.report)
    report.mkdir(parents=True, exist_ok=True)
    arms: dict[str, dict] = {}
    for arm in ARMS:
        arms[arm] = {"config": str(Path(configs[arm]).resolve().relative_to(ROOT)) if Path(configs[arm]).resolve()
                     .is_relative_to(ROOT) else Path(configs[arm]).name,
                     "best_force_N": [], "holding": [], "mto_iterations": [], "rounds": []}
        for s in seeds:
            r = runs[(arm, s)]
            folder = Path(args.out) / r["campaign"]
            extras = campaign_extras(folder)
            arms[arm]["best_force_N"].append(r["best_sphere_N"])
            arms[arm]["holding"].append(sum(f > HOLDS_N for f in r["tested_sphere_N"]))
            arms[arm]["mto_iterations"].append(extras["mto_iterations"])
            arms[arm]["rounds"].append(extras["rounds"])
            (report / r["campaign"]).mkdir(exist_ok=True)
            copy_rounds(folder, report / r["campaign"] / "rounds.json")
    d, b, a = (arms[x]["best_force_N"] for x in ("d", "b", "a"))
    ratio_db, ratio_da = ratio_summary(d, b), ratio_summary(d, a)
    from experiments.bench.machine import cpu_model, git_commit

    cpu, commit = cpu_model(), git_commit()
    given = sys.argv[1:] if argv is None else argv
    summary = {
        "command": " ".join(["python experiments/campaigns/benchmark_surrogate.py", *given]), "commit": commit,
        "cpu": cpu, "wall_seconds": time.perf_counter() - t0, "seeds": seeds, "arms": arms,
        "ratio_d_over_b": ratio_db, "ratio_d_over_a": ratio_da,
        "rank_correlations": rank_correlations(arms),
        "wins_d_over_b": sum(1 for x, y in zip(d, b, strict=True) if x is not None and (y is None or x > y)),
        "targets": TARGETS,
        "targets_met": {
            "d_over_b_median": ratio_db["median"] is not None and ratio_db["median"] >= TARGETS["d_over_b_median"],
            "d_over_b_ci90_low": ratio_db["ci90"] is not None and ratio_db["ci90"][0] > TARGETS["d_over_b_ci90_low"],
            "d_over_a_median": ratio_da["median"] is not None and ratio_da["median"] >= TARGETS["d_over_a_median"]},
        "runs": [runs[j] for j in jobs]}
    from fem.output.io import atomic_write_json, atomic_write_text

    atomic_write_json(Path(args.result), summary)
    atomic_write_text(report / "benchmark.md", markdown(summary))
    plot(runs, seeds, report / "best_so_far.png")
    print(json.dumps({k: summary[k] for k in ("ratio_d_over_b", "ratio_d_over_a", "wins_d_over_b", "targets_met")},
                     indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
