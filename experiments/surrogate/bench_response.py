"""Benchmark: the cost of the response and contact features when predicting 1,000 designs from run folders.

A ``--response`` model reads each run folder's ``response.json`` and
``response.npz`` and computes the contact features of every (design, object,
pose) it predicts (:mod:`surrogate.contact`). This times
:func:`surrogate.workflow.predict_designs` on the same 1,000 synthetic run
folders (:func:`surrogate.synthetic.write_synthetic_archive`, with
:func:`surrogate.synthetic.write_synthetic_responses`: 2,704 surface nodes
each, as many as a 4 mm design's) for two default deep ensembles fitted on the
same 100 designs' synthetic grasps (5 epochs: prediction does not depend on
how long they trained), one without and one with the features, 3 objects at
the centre pose. The synthetic surface is a closed box, on which the approach
search is longer than on most real designs; ``--designs DIR`` also times the
response model on the real run folders there that have a response (as many as
there are, not 1,000). Prints one JSON object (also written to ``--out``).
Target (issue 6): 1,000 designs <= 10 s. Usage::

    python experiments/surrogate/bench_response.py [--out experiments/surrogate/bench_response.json]
                                                   [--designs runs/surrogate-dataset-520/designs]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

from surrogate.archive import read_designs
from surrogate.dataset import build_dataset
from surrogate.models import DeepEnsemble
from surrogate.registry import Registry, code_version
from surrogate.synthetic import write_synthetic_archive, write_synthetic_logs, write_synthetic_responses
from surrogate.workflow import predict_designs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).with_name("bench_response.json")))
    ap.add_argument("--predict-designs", type=int, default=1000, dest="n_predict")
    ap.add_argument("--designs", help="also time the response model on these real run folders")
    args = ap.parse_args()
    timings = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        ids = write_synthetic_archive(root / "designs", args.n_predict, seed=1)
        runs = [root / "designs" / i for i in ids]
        write_synthetic_responses(runs, seed=1)
        train = ids[:100]
        recs = read_designs(root / "designs", train)
        write_synthetic_logs(root / "logs", [recs[i] for i in train], seed=0, law="voxel")
        for response in (False, True):
            ds = build_dataset([root / "logs"], root / "designs", response=response)
            model = DeepEnsemble(max_epochs=5).fit(ds)
            reg = Registry(root / f"reg-{response}", create=True)
            reg.promote(reg.save(model, ds))
            t = time.perf_counter()
            out = predict_designs(runs, reg.root)
            timings["with" if response else "without"] = {"seconds": round(time.perf_counter() - t, 3),
                                                           "predictions": len(out["predictions"])}
        real = None
        if args.designs:
            from surrogate.response import RESPONSE_FILE, SURFACE_FILE

            found = sorted(p for p in Path(args.designs).iterdir()
                           if (p / RESPONSE_FILE).is_file() and (p / SURFACE_FILE).is_file())
            t = time.perf_counter()
            out = predict_designs(found, reg.root)
            seconds = time.perf_counter() - t
            real = {"designs": len(found), "seconds": round(seconds, 3), "predictions": len(out["predictions"]),
                    "per_1000_designs_s": round(1000 * seconds / max(len(found), 1), 2)}
    result = {
        "predict_designs": args.n_predict, "objects": 3, "pose": "centre",
        "predict_from_run_folders_s": {k: v["seconds"] for k, v in timings.items()},
        "extra_s_per_design": round((timings["with"]["seconds"] - timings["without"]["seconds"]) / args.n_predict, 5),
        "n_predictions": {k: v["predictions"] for k, v in timings.items()}, "predict_target_s": 10,
        "real_designs_with_response": real,
        "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0], "code_version": code_version(),
    }
    text = json.dumps(result, indent=2)
    Path(args.out).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
