"""Benchmark: campaign trials per minute with 1, 2 and 4 worker processes on one PostgreSQL storage.

For each worker count ``N`` a fresh one-round campaign (``trials`` screening
trials of the coarse gripper: the paper's domain on 10 mm hexes, 5 x 5 x 10,
``max_iter`` MMA iterations, the campaign's TPE sampler) is published by a
coordinator in this process, which evaluates no trial itself and only
watches the round; ``N`` processes of ``gripforge campaign worker`` ask,
optimise (run folder with plots and ParaView file, as in a real campaign),
upload the run folder to a filesystem artifact store and tell. Measured:

* ``trials_per_min``: trials finished over the span from the first trial's
  start to the last one's end (Optuna's timestamps); ``trials_per_min_wall``
  over the wall time from spawning the workers (process start-up included);
* the speed-up over one worker, and where it stops (this machine has 2 cores);
* the CPU the workers got (``cores_used``: their CPU seconds over the wall time, start-up included), which
  shows how much of the 2 cores the other jobs on the machine left them; a trial's wall time split into TO
  (``to_s``), storage round trips and the rest (sampler, scoring, packing the run folder, Python);
* the storage overhead per trial inside the workers (the Optuna round trips:
  ask with the sampler's parameter writes, user attributes, the artifact's
  record, tell; heartbeats not counted) from their ``--summary`` files, and
  a micro-benchmark of the same round trips without TO in this process.

The machine's load average is recorded before and after each run: the
numbers are only as good as the machine was quiet. Prints one JSON object
and writes it to ``experiments/bench/campaign_workers.json`` (``--out``) after every run;
``--merge`` reruns some worker counts and keeps the others' runs from that file.
Usage::

    python experiments/bench/campaign_workers.py [--workers 1,2,4] [--trials 16] [--max-iter 20]
        [--storage postgresql://user@host/db]   # default $GRIPFORGE_TEST_POSTGRES_URL, else .ci/postgres.sh up

The password comes from ``GRIPFORGE_DB_PASSWORD`` (or ``GRIPFORGE_TEST_POSTGRES_PASSWORD``, as
``.ci/postgres.sh`` exports it).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

CONFIG = """
name = "{name}"
seed = 11
rounds = 1
trials_per_round = {trials}
promote = 1
designs_per_round = 1
out = "out"
storage = "{storage}"

[cost]
kind = "lin"

[optimize]
max_iter = {max_iter}
checkpoint_every = 5

[fidelity.screening]
scene = "coarse.toml"

[space]
layers = [1, 3]
units = [2, 6]

[sampler]
n_startup_trials = 4

[surrogate]
kind = "paper_linear"
init = "none"  # a cold start: the shipped model was trained for other levels than this coarse one
"""


def coarse_gripper(h: float = 10.0) -> str:
    """``experiments/scenes/gripper.toml`` on hexes of ``h`` mm (filter radius 1.5 h)."""
    text = (ROOT / "experiments" / "scenes" / "gripper.toml").read_text()
    n = (round(50 / h), round(50 / h), round(100 / h))
    text = re.sub(r"(?ms)^\[grid\].*?(?=^\[)", f"[grid]\nshape = [{n[0]}, {n[1]}, {n[2]}]\nelement_size_mm = {h}\n\n",
                  text, count=1)
    return re.sub(r"(?m)^radius_mm = .*$", f"radius_mm = {1.5 * h}", text, count=1)


def server(args: argparse.Namespace) -> tuple[str, str | None, bool]:
    """The storage URL and password: given, from the environment, or a server started by .ci/postgres.sh."""
    url = args.storage or os.environ.get("GRIPFORGE_TEST_POSTGRES_URL")
    password = os.environ.get("GRIPFORGE_DB_PASSWORD") or os.environ.get("GRIPFORGE_TEST_POSTGRES_PASSWORD")
    if url:
        return url, password, False
    out = subprocess.run(["bash", str(ROOT / ".ci" / "postgres.sh"), "up"], check=True, capture_output=True,
                         text=True).stdout
    for line in out.splitlines():
        m = re.match(r"export (\w+)='(.*)'$", line)
        if m:
            os.environ[m.group(1)] = m.group(2)
    return os.environ["GRIPFORGE_TEST_POSTGRES_URL"], os.environ["GRIPFORGE_TEST_POSTGRES_PASSWORD"], True


def server_version(url: str) -> str:
    import sqlalchemy

    from loop.campaign.secrets import resolve_credentials
    from loop.campaign.storage import with_driver

    creds = resolve_credentials(with_driver(url))
    engine = sqlalchemy.create_engine(creds.url, **creds.engine_kwargs())
    with engine.connect() as conn:
        text = conn.execute(sqlalchemy.text("select version()")).scalar()
    engine.dispose()
    return str(text).split(" on ")[0]


def loadavg() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def run_workers(folder: Path, url: str, n: int, trials: int, max_iter: int) -> dict:
    """One campaign round evaluated by ``n`` worker processes; its numbers."""
    import optuna
    import psutil

    from loop.campaign.config import load_config
    from loop.campaign.record import ClusterOptions
    from loop.campaign.runner import Campaign

    name = f"bench-w{n}-{uuid.uuid4().hex[:6]}"
    path = folder / f"{name}.toml"
    path.write_text(CONFIG.format(name=name, trials=trials, storage=url, max_iter=max_iter))
    cfg = load_config(path)
    coordinator = Campaign(cfg, log=None, poll_s=0.2, options=ClusterOptions(stale_after_s=120.0))
    coordinator.start()
    coordinator.scoring.round_scorer(1)
    study = coordinator.trials.round_study(1)
    coordinator.publish_round(1, "trials")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    before = loadavg()
    t0 = time.monotonic()
    procs = []
    for i in range(n):
        cmd = [sys.executable, "-m", "loop.cli", "campaign", "worker", name, "--storage", url, "--quiet",
               "--workdir", str(folder / f"w{n}-{i}"), "--poll", "0.2", "--summary", str(folder / f"w{n}-{i}.json")]
        procs.append(subprocess.Popen(cmd, env=env, cwd=folder, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                      text=True))
    while coordinator.trials.next_step(study, trials) != "done":
        coordinator.trials.recover_stale(1, study)
        if any(p.poll() not in (None, 0) for p in procs):
            raise RuntimeError(f"a worker failed: {[p.stderr.read()[-2000:] for p in procs if p.poll()]}")
        time.sleep(0.2)
    wall = time.monotonic() - t0
    cpu = sum(sum(psutil.Process(p.pid).cpu_times()[:2]) for p in procs)  # start-up and imports included
    coordinator.publish(state="done")
    for p in procs:
        p.wait(timeout=120)
    after = loadavg()
    ts = optuna.trial.TrialState
    done = [t for t in study.get_trials(states=(ts.COMPLETE,)) if t.user_attrs.get("origin") == "asked"]
    starts = [t.datetime_start for t in done]
    ends = [t.datetime_complete for t in done]
    span = (max(ends) - min(starts)).total_seconds()
    summaries = [json.loads((folder / f"w{n}-{i}.json").read_text()) for i in range(n)]
    n_trials = sum(s["trials"] for s in summaries)
    to_s = [t.user_attrs["to"]["seconds"] for t in done if t.user_attrs.get("to", {}).get("seconds")]
    trial_wall = [(t.datetime_complete - t.datetime_start).total_seconds() for t in done]
    storage_s = sum(s["trial_storage_s"] for s in summaries) / n_trials
    return {
        "workers": n, "trials": len(done), "failed_or_surplus": len(study.get_trials(states=(ts.FAIL,))),
        "trials_per_worker": [s["trials"] for s in summaries],
        "wall_s": round(wall, 2), "span_s": round(span, 2),
        "trials_per_min": round(60 * len(done) / span, 2), "trials_per_min_wall": round(60 * len(done) / wall, 2),
        "trial_wall_s_median": round(statistics.median(trial_wall), 3),
        "to_s_median": round(statistics.median(to_s), 3) if to_s else None,
        "trial_wall_s_mean": round(statistics.mean(trial_wall), 3),
        "to_s_mean": round(statistics.mean(to_s), 3) if to_s else None,
        "rest_s_mean": round(statistics.mean(trial_wall) - statistics.mean(to_s) - storage_s, 3) if to_s else None,
        "worker_cpu_s": round(cpu, 1), "cores_used": round(cpu / wall, 2),
        "trials_per_cpu_min": round(60 * len(done) / cpu, 2),
        "storage_ms_per_trial": round(1000 * storage_s, 1),
        "storage_calls_per_trial": round(sum(s["trial_storage_calls"] for s in summaries) / n_trials, 1),
        "storage_s_polling_included": round(sum(s["storage_s"] for s in summaries), 2),
        "load_average_before": before, "load_average_after": after,
    }


def round_trips(url: str, repeats: int) -> dict:
    """Median milliseconds of a trial's storage round trips without TO (this process, the campaign's sampler)."""
    import optuna

    from loop.campaign.space import SearchSpace, suggest_design
    from loop.campaign.storage import make_sampler, open_storage

    storage = open_storage(url)
    space = SearchSpace.from_dict({"layers": [1, 3], "units": [2, 6]})
    out: dict = {}
    for kind in ("tpe", "random"):
        study = optuna.create_study(storage=storage, study_name=f"bench-rt-{kind}-{uuid.uuid4().hex[:6]}",
                                    direction="maximize", sampler=make_sampler(kind, {"n_startup_trials": 4}, 0))
        phases: dict[str, list[float]] = {"ask_and_params": [], "set_attrs": [], "tell": [], "poll_get_trials": []}
        calls0 = storage.storage_calls()
        for i in range(repeats):
            t0 = time.perf_counter()
            trial = study.ask()
            design = suggest_design(trial, space)
            t1 = time.perf_counter()
            attrs = {"worker": {"host": "bench", "pid": 1, "started": 0.0, "session": "x"}, "origin": "asked",
                     "round": 1, "genome": design.genome.to_json(), "fidelity": "screening", "design_id": f"scr-{i}",
                     "run_dir": f"designs/scr-{i}", "layers": design.genome.n_layers, "heartbeat": {"n": 1},
                     "to": {"status": "max_iter", "seconds": 1.0}, "scores": {"values": {"sphere": float(i)}},
                     "artifact": {"id": str(uuid.uuid4()), "sha256": "0" * 64}}
            for key, value in attrs.items():
                trial.set_user_attr(key, value)
            t2 = time.perf_counter()
            study.tell(trial, float(i))
            t3 = time.perf_counter()
            study.get_trials(deepcopy=False)
            t4 = time.perf_counter()
            for key, dt in zip(phases, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                phases[key].append(1000 * dt)
        calls = (storage.storage_calls() - calls0) / repeats
        out[kind] = {k: round(statistics.median(v), 2) for k, v in phases.items()}
        out[kind]["total_ms"] = round(sum(out[kind][k] for k in ("ask_and_params", "set_attrs", "tell")), 2)
        out[kind]["calls_per_trial"] = round(calls, 1)
        out[kind]["params_per_trial"] = round(statistics.mean(len(t.params) for t in study.get_trials()), 1)
    out["repeats"] = repeats
    return out


def summary(runs: list[dict], args: argparse.Namespace, url: str, trips: dict) -> dict:
    """The JSON object: machine, load, runs, scaling and storage overhead."""
    import optuna

    from loop.campaign.secrets import redact

    runs = sorted(runs, key=lambda r: r["workers"])
    base = next((r for r in runs if r["workers"] == 1), runs[0])
    cpus = os.cpu_count()
    speedups = {str(r["workers"]): round(r["trials_per_min"] / base["trials_per_min"], 2) for r in runs}
    best = max(runs, key=lambda r: r["trials_per_min"])
    used = [r["cores_used"] for r in runs]
    cores = ", ".join(f"{r['workers']}: {r['cores_used']}" for r in runs)
    reading = (f"the rate followed the CPU the workers got in all (cores used by worker count: {cores}; the "
               f"other jobs on the machine held the rest of the {cpus} cores, and more processes only took a "
               f"bigger share from them), not the worker count; per CPU minute it went from "
               f"{runs[0]['trials_per_cpu_min']} ({runs[0]['workers']} worker) to {runs[-1]['trials_per_cpu_min']} "
               f"({runs[-1]['workers']} workers): start-up, polling and storage waits of the extra processes. "
               f"On an idle machine the bound is {cpus}x (the cores); {'not reached' if max(used) < 1.5 else 'see'} "
               f"here")
    return {
        "benchmark": "campaign_workers",
        "when": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": {"cpus": cpus, "platform": platform.platform(), "python": platform.python_version(),
                    "optuna": optuna.__version__, "server": server_version(url), "storage": redact(url)},
        "note": ("measured on a shared 2-core machine that was running other long optimisation jobs at the "
                 "same time (see the load averages and cores_used): the absolute rates and the speed-ups are "
                 "lower bounds and noisy; do not over-interpret differences of 10-20 %"),
        "load_average_start": runs[0]["load_average_before"], "load_average_end": runs[-1]["load_average_after"],
        "fidelity": fidelity(args),
        "runs": runs,
        "scaling": {
            "speedup_vs_1_worker": speedups,
            "efficiency": {k: round(v / int(k), 2) for k, v in speedups.items()},
            "best": {"workers": best["workers"], "trials_per_min": best["trials_per_min"]},
            "cores_used": {str(r["workers"]): r["cores_used"] for r in runs},
            "trials_per_cpu_min": {str(r["workers"]): r["trials_per_cpu_min"] for r in runs},
            "reading": reading,
            "limit": (f"{cpus} cores: each worker is one single-threaded process (OMP/MKL threads = 1), so the "
                      f"rate can grow at most {cpus}x over one worker, less the CPU the other jobs on the machine "
                      f"take; more workers than cores only share the cores (and add start-up and polling)"),
        },
        "storage_overhead": {
            "in_workers_ms_per_trial": {str(r["workers"]): r["storage_ms_per_trial"] for r in runs},
            "in_workers_calls_per_trial": {str(r["workers"]): r["storage_calls_per_trial"] for r in runs},
            "share_of_trial_wall": {str(r["workers"]): round(r["storage_ms_per_trial"] / 1000
                                                             / r["trial_wall_s_mean"], 3) for r in runs},
            "round_trips_without_to_ms": trips,
            "what": ("ask (the sampler, plus one storage write per drawn parameter), the trial's user attributes "
                     "(worker, genome, design id, TO result, scores, artifact record), tell; the workers' "
                     "figures also include the surplus check's trial list; heartbeats run in a thread and are "
                     "not counted; under load a call's time includes the waits for a core"),
        },
    }


def fidelity(args: argparse.Namespace) -> dict:
    return {"scene": "experiments/scenes/gripper.toml at 10 mm hexes (5 x 5 x 10)", "max_iter": args.max_iter,
            "trials_per_run": args.trials, "sampler": "tpe",
            "run_folder": "full (result, design, history, plots, ParaView), uploaded as .tar.gz"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workers", default="1,2,4")
    ap.add_argument("--trials", type=int, default=16)
    ap.add_argument("--max-iter", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=30, help="trials of the round-trip micro-benchmark")
    ap.add_argument("--storage", help="PostgreSQL URL (default $GRIPFORGE_TEST_POSTGRES_URL, else start one)")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "bench" / "campaign_workers.json"))
    ap.add_argument("--merge", action="store_true",
                    help="keep the runs of other worker counts found in --out (same fidelity), replace these")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")
    counts = [int(v) for v in args.workers.split(",")]
    runs: list[dict] = []
    out_path = Path(args.out)
    if args.merge and out_path.is_file():
        old = json.loads(out_path.read_text())
        if old.get("fidelity") == fidelity(args):
            runs = [r for r in old["runs"] if r["workers"] not in counts]
    url, password, started = server(args)
    if password:
        os.environ["GRIPFORGE_DB_PASSWORD"] = password
    try:
        trips = round_trips(url, args.repeats)
        with tempfile.TemporaryDirectory(prefix="gripforge-bench-") as tmp:
            folder = Path(tmp)
            (folder / "coarse.toml").write_text(coarse_gripper(10.0))
            for n in counts:
                runs.append(run_workers(folder, url, n, args.trials, args.max_iter))
                print(f"{n} worker(s): {runs[-1]['trials_per_min']} trials/min", file=sys.stderr)
                text = json.dumps(summary(runs, args, url, trips), indent=2)
                out_path.write_text(text + "\n")  # after every run: a stopped benchmark keeps what it measured
        print(text)
    finally:
        if started:
            subprocess.run(["bash", str(ROOT / ".ci" / "postgres.sh"), "down"], check=False, capture_output=True)


if __name__ == "__main__":
    main()
