"""Build the pretraining dataset of screening/full pairs: what a campaign's surrogate is asked to predict.

A campaign's surrogate scores *screening* designs (a genome optimised briefly at the screening level), but
what is tested is the design that promotion makes of the same genome at the full level. So each sample
here is a pair: the screening run folder as the input, the lab force of its promoted design as the target.

Usage (from the repository root; resumable: a re-run skips finished run folders and logs)::

    python experiments/surrogate/make_pairs.py [--config experiments/campaigns/bench_closed.toml]
        [--out runs/surrogate-pairs] [--genomes 300] [--first 0] [--workers 1] [--chunk 25]

Steps
-----
1. **Genomes.** Genome ``g`` (``first <= g < first + genomes``) is drawn from the config's search space by
   :func:`loop.campaign.space.suggest_design` with independent uniform draws from
   ``numpy.random.default_rng([PAIR_SEED, g])``: the random sampler's distribution, from a seed no campaign
   uses (campaign samplers are seeded by their config's ``seed``, small integers).
2. **Two optimisations per genome**, exactly as a campaign runs them
   (:func:`loop.campaign.evaluate.run_design`): at the config's screening level into ``OUT/designs/scr-*`` and
   at its full level into ``OUT/designs/full-*`` (the folder names are the campaign's digests of the
   parameters, scene and settings).
3. **The lab** answers every finished full design with a reduced plan of the paper's protocol (the sphere and
   the cube at three poses: 0, the centre; 2, dy = 5 mm; 24, dx = dy = 10 mm; two repeats; no durability
   block; 12 grasps; the virtual lab, seed = the chunk's index), after each chunk of ``--chunk`` genomes:
   ``OUT/logs/full/c<kkk>.parquet``.
4. **Pairs.** The same logs with each full design's id replaced by its screening design's id,
   ``OUT/logs/pairs/c<kkk>.parquet``, and ``OUT/pairs.json`` (genome index, screening id, full id and both
   TO results). A model trained on ``OUT/logs/pairs`` with ``--designs OUT/designs`` reads the screening
   folder and learns the force of what promotion will make of it.
5. **Actuated response** of every run folder (``gripforge lab respond OUT/designs``) for models with
   ``--response``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "experiments" / "campaigns" / "bench_closed.toml"
#: The seed of the pretraining genomes (no campaign config uses it).
PAIR_SEED = 918_273
POSES = "0,2,24"
OBJECTS = "sphere,cube"
REPEATS = 2


class RandomDraws:
    """Independent uniform draws with the interface of an Optuna trial (what ``suggest_design`` calls)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.params: dict[str, Any] = {}

    def suggest_int(self, name: str, low: int, high: int) -> int:
        self.params[name] = int(self.rng.integers(low, high + 1))
        return self.params[name]

    def suggest_float(self, name: str, low: float, high: float, *, log: bool = False) -> float:
        if low == high:
            value = float(low)
        elif log:
            value = float(np.exp(self.rng.uniform(np.log(low), np.log(high))))
        else:
            value = float(self.rng.uniform(low, high))
        self.params[name] = value
        return value

    def suggest_categorical(self, name: str, choices: Sequence[Any]) -> Any:
        self.params[name] = choices[int(self.rng.integers(len(choices)))]
        return self.params[name]


def genome_params(space: Any, g: int) -> dict[str, Any]:
    """The trial parameters of pretraining genome ``g`` (step 1)."""
    from loop.campaign.space import suggest_design

    draws = RandomDraws(np.random.default_rng([PAIR_SEED, g]))
    suggest_design(draws, space)
    return draws.params


def optimise_pair(config: str, out: str, g: int) -> dict[str, Any]:
    """Step 2 for genome ``g``: the screening and the full run folders (reused when finished)."""
    from loop.campaign.config import load_config
    from loop.campaign.evaluate import design_id, run_design
    from loop.campaign.space import design_from_params

    cfg = load_config(config)
    params = genome_params(cfg.space, g)
    design = design_from_params(params)
    entry: dict[str, Any] = {"genome": g}
    for fidelity in (cfg.screening, cfg.full):
        did = design_id(fidelity, params)
        origin = {"campaign": "pretraining-pairs", "genome": g, "source": f"pairs#{g}"}
        try:
            outcome = run_design(fidelity, design, Path(out) / "designs" / did, origin)
        except Exception as exc:  # noqa: BLE001 - a refused design is recorded, the dataset goes on
            entry[fidelity.name] = {"design_id": did, "status": "failed", "reason": f"{type(exc).__name__}: {exc}"}
            break
        entry[fidelity.name] = {"design_id": did, "status": outcome.status, "reason": outcome.reason,
                                "metrics": outcome.metrics, "seconds": round(outcome.seconds, 2)}
        if not outcome.ok:
            break
    return entry


def gripforge(*args: str) -> None:
    """Run one gripforge command of this environment, stopping the script if it fails."""
    exe = Path(sys.executable).with_name("gripforge")
    subprocess.run([str(exe), *args], check=True)


def relabel(full_log: Path, pairs_log: Path, screening_of: dict[str, str]) -> int:
    """Step 4: ``full_log`` with each full design id replaced by its screening design's id; rows written."""
    import pyarrow.parquet as pq

    from loop.lab.store import write_relabelled

    return write_relabelled(pq.read_table(full_log), screening_of, pairs_log)


def lab_chunk(out: Path, name: str, part: list[dict[str, Any]], seed: int) -> int:
    """Steps 3 and 4 for one chunk of genomes: the lab's log of its full designs and the relabelled pairs log."""
    done = [e for e in part if (e.get("full") or {}).get("status") not in (None, "failed")]
    if not done:
        return 0
    full_log, pairs_log = out / "logs" / "full" / f"{name}.parquet", out / "logs" / "pairs" / f"{name}.parquet"
    for folder in (full_log.parent, pairs_log.parent, out / "plans"):
        folder.mkdir(parents=True, exist_ok=True)
    if not full_log.is_file():
        plan = out / "plans" / f"{name}.csv"
        gripforge("lab", "plan", *[e["full"]["design_id"] for e in done], "--designs", str(out / "designs"),
                  "--objects", OBJECTS, "--poses", POSES, "--repeats", str(REPEATS), "--no-durability",
                  "--plan-id", f"pairs-{name}", "--out", str(plan))
        gripforge("lab", "emulate", str(plan), "--designs", str(out / "designs"), "--out", str(full_log),
                  "--seed", str(seed))
    return relabel(full_log, pairs_log, {e["full"]["design_id"]: e["screening"]["design_id"] for e in done})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", default=str(CONFIG), help="campaign config: its levels and search space")
    parser.add_argument("--out", default=str(ROOT / "runs" / "surrogate-pairs"))
    parser.add_argument("--genomes", type=int, default=300)
    parser.add_argument("--first", type=int, default=0, help="index of the first genome")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--chunk", type=int, default=25, help="genomes per lab log")
    parser.add_argument("--no-response", action="store_true", help="skip step 5")
    args = parser.parse_args(argv)
    out = Path(args.out).resolve()
    (out / "designs").mkdir(parents=True, exist_ok=True)

    from fem.output.io import atomic_write_json

    t0 = time.perf_counter()
    entries: list[dict[str, Any]] = []
    rows, t_lab = 0, 0.0
    # one worker: in this process; more: spawned processes (a fork of a process with threads may deadlock)
    pool = ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) if args.workers > 1 else None
    with pool or contextlib.nullcontext():
        for c0 in range(args.first, args.first + args.genomes, args.chunk):
            chunk = range(c0, min(c0 + args.chunk, args.first + args.genomes))
            if pool is None:
                results = (optimise_pair(args.config, str(out), g) for g in chunk)
            else:
                results = (f.result() for f in [pool.submit(optimise_pair, args.config, str(out), g) for g in chunk])
            part = []
            for e in results:
                part.append(e)
                state = "/".join(str((e.get(k) or {}).get("status", "-")) for k in ("screening", "full"))
                print(f"[{len(entries) + len(part)}/{args.genomes}] genome {e['genome']}: {state} "
                      f"({time.perf_counter() - t0:.0f} s)", flush=True)
            entries.extend(part)
            t1 = time.perf_counter()
            rows += lab_chunk(out, f"c{c0 // args.chunk:03d}", part, c0 // args.chunk)
            t_lab += time.perf_counter() - t1
            atomic_write_json(out / "pairs.json", {"config": os.path.relpath(args.config, ROOT),
                                                   "pair_seed": PAIR_SEED, "objects": OBJECTS, "poses": POSES,
                                                   "repeats": REPEATS, "pairs": entries})
    t_to = time.perf_counter() - t0 - t_lab
    done = [e for e in entries if (e.get("full") or {}).get("status") not in (None, "failed")]
    if not args.no_response:
        gripforge("lab", "respond", str(out / "designs"))
    print(json.dumps({"genomes": len(entries), "pairs": len(done), "grasps": rows, "to_s": round(t_to),
                      "lab_s": round(t_lab), "total_s": round(time.perf_counter() - t0)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
