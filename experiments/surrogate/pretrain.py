"""Train the pretrained surrogate on screening/full pairs and ship it inside the package.

Usage (from the repository root, after ``make_pairs.py``)::

    python experiments/surrogate/pretrain.py [--pairs runs/surrogate-pairs] [--config CONFIG] [--folds 5]
        [--seed 0] [--no-response] [--report experiments/surrogate/pretrained] [--ship]

Steps
-----
1. **Train and score.** :func:`surrogate.workflow.retrain` of the deep ensemble on the pairs logs
   (``PAIRS/logs/pairs``: each grasp of a promoted design labelled with its screening run) and the design
   archive, with design-grouped ``--folds``-fold cross-validation, into ``PAIRS/registry`` (a fresh version
   each call). Every design is a genome, so the folds hold no genome in both training and test.
2. **Rank correlations.** On the held-out predictions, per screening run: the out-of-fold mean force on the
   sphere at the centre pose against the measured mean (the campaigns' default objective), and, for
   comparison, both priors a campaign can use (``cost``: the screening run's ``-cost``; ``closing``: its
   closing displacement) against the same measurements: Spearman's rho of each, written to the card
   (``metrics.rank``): the starting belief of a campaign's gate (:mod:`loop.campaign.gate`).
3. **Ship** (``--ship``). The version is copied into ``surrogate/pretrained/v1`` (replacing what is there),
   its card completed with ``fidelity_pair`` (:mod:`surrogate.pairs`: the config's screening and full levels),
   the rank correlations, the pairs' provenance, and with machine paths removed (log files by name), and
   ``current.json`` points at it. The report (``report.md``, parity plot) goes to ``--report``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from experiments.surrogate.make_pairs import CONFIG  # noqa: E402


def rank_metrics(pairs: Path, oof: dict, objective: str = "sphere") -> dict:
    """Step 2: Spearman's rho of the out-of-fold force and of both priors against the measured force."""
    import pyarrow.parquet as pq

    from loop.campaign.acquisition import prior_value
    from loop.campaign.evaluate import read_result
    from loop.campaign.gate import spearman

    rows = [r for f in sorted((pairs / "logs" / "pairs").glob("*.parquet")) for r in pq.read_table(f).to_pylist()]
    forces: dict[str, list[float]] = {}
    for r in rows:
        centre = (r["dx_mm"], r["dy_mm"], r["tx_deg"], r["ty_deg"]) == (0.0, 0.0, 0.0, 0.0)
        if r["object"] == objective and centre:  # the pairs' plans have no durability block
            forces.setdefault(r["design_id"], []).append(float(r["force_N"]))
    designs = sorted(d for d in forces if objective in oof.get(d, {}))
    y = np.array([np.mean(forces[d]) for d in designs])
    predicted = np.array([oof[d][objective] for d in designs])
    results = {d: read_result(pairs / "designs" / d) for d in designs}
    priors = {p: np.array([prior_value(results[d], p) for d in designs]) for p in ("cost", "closing")}
    return {"objective": f"{objective}, centre pose", "designs": len(designs),
            "data": f"{len(designs)} held-out screening runs of the pretraining pairs, design-grouped folds",
            "surrogate_spearman": spearman(predicted, y),
            "prior_spearman": {p: spearman(v, y) for p, v in priors.items()},
            "holding_fraction": float(np.mean(y > 0.1))}


def ship(registry_root: Path, version: str, config: Path, pairs: Path, rank: dict) -> Path:
    """Step 3: the version as ``surrogate/pretrained/v1`` with its completed card."""
    from fem.output.io import atomic_write_json
    from loop.campaign.config import load_config
    from loop.campaign.pretrained import fidelity_key
    from surrogate.pretrained import SHIPPED
    from surrogate.registry import CARD, POINTER, Registry

    cfg = load_config(config)
    source = Registry(registry_root)
    card = source.card(version)
    target = SHIPPED / "v1"
    if target.exists():
        shutil.rmtree(target)
    target.mkdir()
    for name in card["files"]:
        shutil.copyfile(registry_root / version / name, target / name)
    made = json.loads((pairs / "pairs.json").read_text())
    data = dict(card.get("data") or {})
    data["log_files"] = [{**f, "path": Path(f["path"]).name} for f in data.get("log_files", [])]
    card.update({
        "version": "v1",
        "fidelity_pair": {"screening": fidelity_key(cfg.screening), "full": fidelity_key(cfg.full)},
        "pairs": {"config": str(Path(config).resolve().relative_to(ROOT)), "pair_seed": made["pair_seed"],
                  "genomes": len(made["pairs"]), "objects": made["objects"], "poses": made["poses"],
                  "repeats": made["repeats"], "built_by": "experiments/surrogate/make_pairs.py",
                  "trained_by": "experiments/surrogate/pretrain.py"},
        "data": data,
        "metrics": {**card.get("metrics", {}), "rank": rank},
        "notes": "the pretrained surrogate shipped with gripforge: predicts the lab force of the design that "
                 "promotion makes of a screening run (fidelity_pair)",
    })
    card["metrics"].pop("oof", None)  # per-design numbers of the training data: in the report, not the card
    atomic_write_json(target / CARD, card)
    atomic_write_json(SHIPPED / POINTER, {"version": "v1", "history": [
        {"version": "v1", "time": card["created"], "reason": "shipped"}]})
    Registry(SHIPPED).load("v1")  # it must load as shipped
    return target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", default=str(ROOT / "runs" / "surrogate-pairs"))
    parser.add_argument("--config", default=str(CONFIG), help="the campaign config the pairs were made with")
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--params", default="{}", help="deep-ensemble parameters as JSON")
    parser.add_argument("--no-response", action="store_true", help="train without the response features")
    parser.add_argument("--report", default=str(ROOT / "experiments" / "surrogate" / "pretrained"))
    parser.add_argument("--ship", action="store_true", help="copy the model into surrogate/pretrained")
    args = parser.parse_args(argv)
    pairs = Path(args.pairs).resolve()

    from surrogate.workflow import retrain

    t0 = time.perf_counter()
    response = not args.no_response
    if response:
        from loop.commands.lab import run_folders
        from loop.lab.response import ensure_responses

        ensure_responses(run_folders([str(pairs / "designs")]))
    out = retrain([pairs / "logs" / "pairs"], pairs / "designs", pairs / "registry", kind="deep_ensemble",
                  params=json.loads(args.params), n_folds=args.folds, seed=args.seed, split="design",
                  force_promote=True, report_dir=args.report, response=response, oof=True)
    seconds = time.perf_counter() - t0
    for path in Path(args.report).glob("report.*"):  # the report names the logs and archive: relative to the repo
        if path.suffix in (".json", ".md"):
            path.write_text(path.read_text(encoding="utf-8").replace(f"{ROOT}/", ""), encoding="utf-8")
    rank = rank_metrics(pairs, out["oof"])
    new = next(v for k, v in out["metrics"].items() if k.startswith("new"))
    summary = {"version": out["version"], "designs": out["dataset"]["designs"], "grasps": out["dataset"]["rows"],
               "fingerprint": out["dataset"]["fingerprint"], "r2": new["r2"], "coverage_90": new["coverage"]["90"],
               "rank": rank, "seconds": round(seconds, 1)}
    if args.ship:
        summary["shipped"] = str(ship(pairs / "registry", out["version"], Path(args.config), pairs, rank)
                                 .relative_to(ROOT))
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
