"""The paper's open-loop baseline: a set of CPPN-seeded optimisations, in parallel and resumable.

A set config (TOML, see ``experiments/paper/*.toml``) names a scene, the
optimiser settings, a seed and a number of designs. Design ``d`` (0-based)
of a set starts from the CPPN genome::

    genome_d = genome_for_design(stride * d, numpy.random.default_rng([seed, d]), **cppn)

so ``stride = 5`` spreads a set of 20 designs over the paper's schedule
``layers = floor(ii / 10) + 1`` with ``ii = 5 d``: 1 to 10 hidden layers, two
designs each, which is the paper's "20 designs per cost function, 2 repeats
of each CPPN configuration" (its formula with ``ii = 0 .. 19`` would give
only 1 or 2 layers). The rng depends on ``(seed, d)`` only, so one design
reruns alone (``--designs 7``) with the same genome, and sets that share a
seed share their initial patterns: they differ in the cost function only.
The one pattern seeds every material, scaled to each material's volume
limit (:func:`loop.design.cppn.initial_design`). ``init = 'uniform'`` starts every
design from the scene's uniform densities instead (the conventional start;
its designs are all the same, which the diversity measure shows).

Layout under the output root ``out``::

    out/<level>/<set>/design_<dd>/   run folder (fem.output.run_folder.write_run), genome.json,
                                     baseline.json (origin), pattern.png, overview.png
    out/<level>/<set>/               table.csv, table.md, summary.json, set.json, sheet.png
    out/<level>/                     pareto.png, sets.md (every set present)

A design folder with ``result.json`` is finished and skipped; one without it
resumes from its ``checkpoint.npz`` (the optimiser checks that scene,
settings and start match). A finished folder written with other settings or
another genome is an error, not silently mixed into the table.

Relative paths in a config (``levels``, ``scene``, ``out``) are relative to
the config file's folder.

Workers are spawned (``multiprocessing`` start method ``'spawn'``: no forked
copies of loaded MKL / OpenMP thread pools), so a script that calls
:func:`run_set` with ``workers > 1`` needs the ``if __name__ == '__main__':``
guard; the ``gripforge`` command has it.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from loop.baseline.config import INITS, SetConfig, load_config, set_scene
from loop.baseline.report import write_reports
from loop.design.cppn import Genome, genome_for_design, initial_design, layers_for_design, pattern
from loop.errors import LoopError

__all__ = ["INITS", "DesignOutcome", "SetConfig", "SetReport", "design_genome", "design_rng", "initial_variables",
           "load_config", "parse_designs", "run_design", "run_set"]

_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def parse_designs(text: str | None, n_designs: int) -> list[int]:
    """Design numbers from ``'a-b'`` (inclusive), ``'a'``, or a comma list of those; all by default."""
    if text is None:
        return list(range(n_designs))
    out: list[int] = []
    for part in text.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not m:
            raise LoopError(f"--designs {text!r}: use 'a-b' (inclusive), 'a', or a comma list such as '0-4,9'")
        lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        if hi < lo or hi >= n_designs:
            raise LoopError(f"--designs {text!r}: the set has designs 0-{n_designs - 1}; raise 'designs' in the "
                            "config to run more")
        out += [d for d in range(lo, hi + 1) if d not in out]
    return out


# --- genomes and starts ---------------------------------------------------------------
def design_rng(seed: int, d: int) -> np.random.Generator:
    """The generator of design ``d`` of a set with ``seed``: ``numpy.random.default_rng([seed, d])``."""
    return np.random.default_rng([int(seed), int(d)])


def design_genome(cfg: SetConfig, d: int) -> Genome:
    """The genome of design ``d``: ``genome_for_design(stride * d, design_rng(seed, d), **cppn)``."""
    return genome_for_design(cfg.stride * d, design_rng(cfg.seed, d), **cfg.cppn)


def initial_variables(cfg: SetConfig, scene: Any, d: int) -> tuple[np.ndarray, np.ndarray, Genome | None]:
    """Start ``x0`` (shape ``(m, *grid.shape)``), its 2D pattern ``(nx, nz)`` and the genome (None if uniform)."""
    g = scene.grid
    if cfg.init == "uniform":
        x0 = np.stack([g.to_field(v) for v in scene.uniform_design()])
        return x0, np.full((g.shape[0], g.shape[-1]), x0[0].mean()), None
    genome = design_genome(cfg, d)
    x0 = np.stack(initial_design(genome, g.shape, scene.limits))
    return x0, pattern(genome, (g.shape[0], g.shape[-1])), genome


# --- one design (runs in a worker) ------------------------------------------------------
@dataclass(frozen=True)
class DesignOutcome:
    """What became of one design: ``status`` is the optimiser's, ``'skipped'`` or ``'error'``."""

    design: int
    status: str
    seconds: float
    message: str = ""


def _origin(cfg: SetConfig, d: int, genome: Genome | None) -> dict[str, Any]:
    return {"set": cfg.name, "label": cfg.label, "level": cfg.level, "design": d, "init": cfg.init,
            "seed": cfg.seed, "paper_index": cfg.stride * d,
            "layers": None if genome is None else layers_for_design(cfg.stride * d),
            "rng": f"numpy.random.default_rng([{cfg.seed}, {d}])", "config": str(cfg.source),
            "scene": str(cfg.scene_path)}


def run_design(cfg: SetConfig, d: int) -> DesignOutcome:
    """Optimise design ``d`` into its run folder, or skip it when ``result.json`` is there.

    Never raises for a failing design: the error is written to ``error.json``
    in the folder and returned, so that the rest of the set goes on.
    """
    from fem.output.io import atomic_write_json, atomic_write_text

    ddir = cfg.design_dir(d)
    if (ddir / "result.json").is_file():
        return DesignOutcome(d, "skipped", 0.0)
    t0 = time.perf_counter()
    try:
        from fem.analysis import Model
        from fem.optim.optimize import optimize
        from fem.output.run_folder import write_run
        from loop.baseline.plots import plot_overview, plot_pattern

        scene = set_scene(cfg.scene_path)
        x0, pat, genome = initial_variables(cfg, scene, d)
        ddir.mkdir(parents=True, exist_ok=True)
        if genome is not None:
            atomic_write_text(ddir / "genome.json", genome.to_json(indent=2) + "\n")
        atomic_write_json(ddir / "baseline.json", _origin(cfg, d, genome))
        plot_pattern(pat, ddir / "pattern.png", scene.grid, title=f"{cfg.name} design {d}: initial pattern")
        model = Model(scene)
        design = optimize(scene, x0, cfg.settings, out_dir=ddir, progress=False, model=model)
        write_run(ddir, model, design, cfg.settings, x0)
        (ddir / "checkpoint.npz").unlink(missing_ok=True)
        (ddir / "error.json").unlink(missing_ok=True)
        plot_overview(ddir, ddir / "overview.png")
        wall = time.perf_counter() - t0
        atomic_write_json(ddir / "baseline.json", {**_origin(cfg, d, genome), "wall_seconds": wall})
        return DesignOutcome(d, design.status, wall, design.reason)
    except Exception as exc:  # one design's failure must not stop the set
        message = f"{type(exc).__name__}: {exc}"
        with contextlib.suppress(Exception):
            ddir.mkdir(parents=True, exist_ok=True)
            atomic_write_json(ddir / "error.json", {"design": d, "error": message,
                                                    "seconds": time.perf_counter() - t0})
        return DesignOutcome(d, "error", time.perf_counter() - t0, message)


#: ``prctl`` option: the signal a process receives when the process that started it ends (linux/prctl.h).
PR_SET_PDEATHSIG = 1


def _end_with_parent() -> None:
    """On Linux, have the kernel send this worker SIGTERM when the process that started it ends.

    A set stopped by killing its ``gripforge baseline`` process (SIGTERM, SIGKILL, a closed terminal) would
    otherwise leave its workers optimising and writing into the set's folders, where a restarted set's workers then
    write too. A worker ended so loses nothing: checkpoints and run files are written atomically, and the design
    resumes from its last checkpoint.
    """
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import multiprocessing
    import signal

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))
    parent = multiprocessing.parent_process()
    if parent is not None and os.getppid() != parent.pid:  # the parent ended before the request was in place
        os._exit(1)


def _init_worker(threads: int) -> None:
    """End with the parent process (:func:`_end_with_parent`); pin the BLAS / MKL / OpenMP pools to ``threads``."""
    _end_with_parent()
    with contextlib.suppress(ImportError):
        from threadpoolctl import threadpool_limits

        import fem.analysis  # noqa: F401  (load the numeric libraries before limiting them)

        threadpool_limits(limits=threads)


@contextlib.contextmanager
def _thread_env(threads: int) -> Iterator[None]:
    """Set the thread-count variables that spawned workers inherit, for a while."""
    old = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: str(threads) for k in _THREAD_VARS})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def cpu_count() -> int:
    """Cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        return os.cpu_count() or 1


# --- the set --------------------------------------------------------------------------
@dataclass
class SetReport:
    """The outcome of :func:`run_set`."""

    config: SetConfig
    ran: list[int]
    skipped: list[int]
    outcomes: list[DesignOutcome]
    rows: list[dict]
    diversity: dict
    files: dict[str, Path]


def _check_finished(cfg: SetConfig, designs: Sequence[int]) -> None:
    """Refuse finished design folders written with other settings, scene or genome."""
    scene = set_scene(cfg.scene_path)
    for d in designs:
        ddir = cfg.design_dir(d)
        if not (ddir / "result.json").is_file():
            continue
        try:
            old = json.loads((ddir / "config.json").read_text())
        except (OSError, json.JSONDecodeError):
            old = {}
        now = json.loads(json.dumps(cfg.settings.as_dict()))
        before = old.get("settings") if isinstance(old.get("settings"), dict) else {}
        # settings fields added to the code since the run are not held against it
        same = bool(before) and all(before[k] == v for k, v in now.items() if k in before) and \
            old.get("scene") == json.loads(json.dumps(scene.raw))
        if cfg.init == "cppn" and same:
            gpath = ddir / "genome.json"
            same = gpath.is_file() and Genome.from_json(gpath.read_text()) == design_genome(cfg, d)
        if not same:
            raise LoopError(f"{ddir} was finished with other settings, scene or genome than {cfg.source}; "
                            "delete that folder or choose another output root (--out)")


def provenance() -> dict[str, Any]:
    """Where a result came from: the command line, the git commit and whether the tree had local changes."""

    def git(*args: str) -> str | None:
        try:
            return subprocess.run(["git", *args], capture_output=True, text=True, timeout=10,
                                  cwd=Path(__file__).resolve().parent, check=True).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return None

    status = git("status", "--porcelain")
    return {"command": " ".join(["gripforge", *sys.argv[1:]]) if sys.argv else None, "commit": git("rev-parse", "HEAD"),
            "dirty": None if status is None else bool(status)}


def run_set(cfg: SetConfig, designs: Sequence[int] | None = None, workers: int | None = None,
            log: Callable[[str], None] | None = print) -> SetReport:
    """Run (or finish) designs of a set, then write its table, summary, pictures and the level's Pareto plot.

    Parameters
    ----------
    cfg : SetConfig
    designs : sequence of int, optional
        Design numbers to run (default all); the table lists every finished design of the set.
    workers : int, optional
        Worker processes (default: one per core, at most one per design to run);
        each gets ``cores // workers`` BLAS / MKL threads. 1 runs in this process.
    log : callable, optional
        Receives one line per finished design; None is silent.
    """
    from fem.output.io import atomic_write_json

    say = log or (lambda _line: None)
    designs = list(range(cfg.designs)) if designs is None else list(designs)
    _check_finished(cfg, designs)
    cfg.set_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(cfg.set_dir / "set.json", {**cfg.as_dict(), **provenance()})
    skipped = [d for d in designs if (cfg.design_dir(d) / "result.json").is_file()]
    todo = [d for d in designs if d not in skipped]
    if skipped:
        say(f"{cfg.name}: {len(skipped)} finished design(s) skipped: {skipped}")
    n_workers = max(1, min(workers or cpu_count(), len(todo) or 1))
    outcomes: list[DesignOutcome] = []

    def done(o: DesignOutcome) -> None:
        outcomes.append(o)
        say(f"{cfg.name} design {o.design:02d}: {o.status} in {o.seconds:.1f} s"
            + (f" ({o.message})" if o.message else ""))

    if todo:
        say(f"{cfg.name}: running {len(todo)} design(s) on {n_workers} worker(s) [{cfg.level}]")
    if n_workers == 1:
        for d in todo:
            done(run_design(cfg, d))
    else:
        threads = max(1, cpu_count() // n_workers)
        with _thread_env(threads), ProcessPoolExecutor(n_workers, mp_context=get_context("spawn"),
                                                       initializer=_init_worker, initargs=(threads,)) as pool:
            futures = [pool.submit(run_design, cfg, d) for d in todo]
            try:
                for fut in as_completed(futures):
                    done(fut.result())
            except BrokenProcessPool:
                raise LoopError(f"{cfg.name}: a worker process died (out of memory, or a script that starts "
                                "the set without an `if __name__ == '__main__':` guard); finished designs are "
                                "kept, rerun to resume") from None
            except BaseException:
                for fut in futures:
                    fut.cancel()
                raise
    rows, diversity, files = write_reports(cfg)
    return SetReport(cfg, [o.design for o in outcomes], skipped, sorted(outcomes, key=lambda o: o.design), rows,
                     diversity, files)
