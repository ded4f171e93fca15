"""Benchmark: the cost of the response and contact features when predicting 1,000 designs from run folders.

A ``--response`` model reads each run folder's ``response.json`` and
``response.npz`` and computes the contact features of every (design, object,
pose) it predicts (:mod:`surrogate.contact`). This times
:func:`surrogate.predict.predict_designs` on the same 1,000 synthetic run
folders (:func:`surrogate.synthetic.write_synthetic_archive`, with
:func:`surrogate.synthetic.write_synthetic_responses`: 2,704 surface nodes
each, as many as a 4 mm design's) for two default deep ensembles fitted on the
same 100 designs' synthetic grasps (5 epochs: prediction does not depend on
how long they trained), one without and one with the features, 3 objects at
the centre pose, read by one process and by every CPU
(:mod:`surrogate.parallel`). The synthetic surface is a closed box, on which
the approach search is longer than on most real designs. ``--designs DIR``
also times the response model on 1,000 real run folders: links to those in
DIR that have a response, cycling through them under new names (the 520 of
the dataset each twice), in this process and as the command a user runs
(``gripforge surrogate predict --json``, a fresh process, so the imports of
torch and scikit-learn count). Prints one JSON object (also written to
``--out``). Target (issue 6): 1,000 designs <= 10 s. Usage::

    python experiments/surrogate/bench_response.py [--out experiments/surrogate/bench_response.json]
                                                   [--designs runs/surrogate-dataset-520/designs]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_output import report  # beside this script, whose folder Python puts on sys.path

from surrogate.archive import read_designs
from surrogate.dataset import build_dataset
from surrogate.models import DeepEnsemble
from surrogate.parallel import available_workers
from surrogate.predict import predict_designs
from surrogate.registry import Registry
from surrogate.response import RESPONSE_FILE, SURFACE_FILE
from surrogate.synthetic import write_synthetic_archive, write_synthetic_logs, write_synthetic_responses


def _time(func, *args, **kwargs):
    """``(seconds, func(*args, **kwargs))``."""
    t = time.perf_counter()
    out = func(*args, **kwargs)
    return round(time.perf_counter() - t, 3), out


def _aliases(designs: Path, n: int, root: Path) -> list[Path]:
    """``n`` run folders under ``root``: links to the real ones with a response, cycling, each under a new name."""
    found = sorted(p for p in designs.iterdir() if (p / RESPONSE_FILE).is_file() and (p / SURFACE_FILE).is_file())
    if not found:
        raise SystemExit(f"--designs {designs}: no run folder with a response; run `gripforge lab respond` first")
    root.mkdir()
    links = []
    for k in range(n):
        link = root / f"{found[k % len(found)].name}-{k // len(found)}"
        link.symlink_to(found[k % len(found)].resolve(), target_is_directory=True)
        links.append(link)
    return links


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).with_name("bench_response.json")))
    ap.add_argument("--predict-designs", type=int, default=1000, dest="n_predict")
    ap.add_argument("--designs", help="also time the response model on these real run folders")
    args = ap.parse_args()
    synthetic, real = {}, None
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
            name = "with" if response else "without"
            for workers in (1, None):
                seconds, out = _time(predict_designs, runs, reg.root, workers=workers)
                synthetic[f"{name}_workers_{workers or available_workers()}"] = seconds
            synthetic[f"{name}_predictions"] = len(out["predictions"])
        if args.designs:
            links = _aliases(Path(args.designs), args.n_predict, root / "real")
            real = {"run_folders": len(links), "distinct_designs": len({p.resolve() for p in links})}
            for workers in (1, None):
                real[f"in_process_workers_{workers or available_workers()}_s"], out = _time(
                    predict_designs, links, reg.root, workers=workers)
            real["predictions"] = len(out["predictions"])
            command = [sys.executable, "-m", "loop.cli", "surrogate", "predict", "--registry", str(reg.root),
                       "--json", *map(str, links)]
            real["command_s"], done = _time(subprocess.run, command, capture_output=True, text=True)
            if done.returncode != 0:
                raise SystemExit(f"gripforge surrogate predict failed: {done.stderr.strip()}")
            real["command"] = "gripforge surrogate predict --json RUN_DIR x n (a fresh process: imports included)"
    result = {
        "predict_designs": args.n_predict, "objects": 3, "pose": "centre", "predict_target_s": 10,
        "synthetic_in_process_s": synthetic, "real_designs": real,
    }
    report(result, args.out)


if __name__ == "__main__":
    main()
