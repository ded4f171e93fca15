"""Benchmark: train the deep ensemble on 15,000 grasps and predict 1,000 designs, on the CPU.

The data are synthetic (:mod:`surrogate.synthetic`, the ``voxel`` law): 100
designs on mixed 2D/3D grids, each grasped 150 times (3 objects x 5 poses x
10 repeats), 15,000 grasps as in the paper's campaign (18 grippers x 410 grasps
per object). It times

* ``fit``: the default :class:`surrogate.models.DeepEnsemble` (5 members) on
  every grasp, with its epochs per member;
* ``predict_in_memory``: 1,000 designs x 3 objects at the centre pose, the
  designs already read;
* ``predict_from_run_folders``: the same through
  :func:`surrogate.predict.predict_designs`, reading 1,000 run folders
  (written once to a temporary folder first, untimed);

and prints one JSON object (also written to ``--out``). Targets (issue 6):
fit <= 300 s, prediction of 1,000 designs <= 10 s. Usage::

    python experiments/surrogate/bench_train.py [--out experiments/surrogate/bench_train.json] [--threads 1]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_output import report  # beside this script, whose folder Python puts on sys.path

from surrogate.archive import read_design
from surrogate.dataset import query_dataset
from surrogate.models import DeepEnsemble
from surrogate.predict import predict_designs
from surrogate.registry import Registry
from surrogate.synthetic import synthetic_dataset, write_synthetic_archive


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).with_name("bench_train.json")))
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    ap.add_argument("--designs", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--predict-designs", type=int, default=1000, dest="n_predict")
    args = ap.parse_args()

    ds = synthetic_dataset(args.designs, law="voxel", seed=0, repeats=args.repeats)
    model = DeepEnsemble(num_threads=args.threads)
    t = time.perf_counter()
    model.fit(ds)
    fit_s = time.perf_counter() - t

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        ids = write_synthetic_archive(root / "designs", args.n_predict, seed=1)
        runs = [root / "designs" / i for i in ids]
        records = [read_design(p) for p in runs]
        q = query_dataset(records, model.spec_)
        t = time.perf_counter()
        mean, std = model.predict(q)
        predict_mem_s = time.perf_counter() - t
        reg = Registry(root / "reg", create=True)
        reg.promote(reg.save(model, ds))
        t = time.perf_counter()
        out = predict_designs(runs, root / "reg")
        predict_runs_s = time.perf_counter() - t
    result = {
        "grasps": len(ds), "designs": ds.n_designs, "members": model.n_members,
        "epochs_per_member": [h["epochs"] for h in model.history_],
        "fit_s": round(fit_s, 2), "fit_target_s": 300,
        "predict_designs": args.n_predict, "predict_rows": len(q),
        "predict_in_memory_s": round(predict_mem_s, 3), "predict_from_run_folders_s": round(predict_runs_s, 3),
        "predict_target_s": 10, "prediction_std_positive": bool(np.all(std > 0)),
        "n_predictions": len(out["predictions"]), "threads": args.threads,
    }
    report(result, args.out)


if __name__ == "__main__":
    main()
