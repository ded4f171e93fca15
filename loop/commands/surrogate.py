"""``gripforge surrogate``: retrain, evaluate and query the grip-force surrogate.

::

    gripforge surrogate retrain --logs DIR [DIR ...] [--designs DIR] [--registry DIR] [--model KIND]
                                [--params JSON] [--folds 5] [--split design|round] [--seed 0]
                                [--metric rmse|mae|nll|r2] [--min-gain 0] [--promote] [--report DIR]
                                [--response | --no-response] [--json]
    gripforge surrogate evaluate [--logs DIR ...] [--designs DIR] [--registry DIR] [--version vN]
                                 [--report DIR] [--json]
    gripforge surrogate predict RUN_DIR [RUN_DIR ...] [--registry DIR] [--version vN]
                                [--objects sphere,cube,coin] [--cycle 0] [--vacuum-kPa KPA] [--workers N]
                                [--json]

The registry defaults to ``runs/surrogates`` (:mod:`loop.defaults`; a registry at
``./surrogates``, the default of earlier versions, is still used when ``runs/surrogates``
does not exist, with a line saying so). Where neither exists, ``predict`` uses the pretrained
model shipped in the package (:mod:`surrogate.pretrained`), so it works on a fresh install.
Errors a user can cause (a path, a log file, a
parameter, a folder that cannot be written) print one line on stderr and exit with
status 2; ``--json`` output is always valid JSON (a non-finite number is ``null``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from loop.defaults import under_runs

#: Where the registry goes when ``--registry`` is not given.
DEFAULT_REGISTRY = under_runs("surrogates")
#: The default of earlier versions, still read when :data:`DEFAULT_REGISTRY` does not exist.
LEGACY_REGISTRY = Path("surrogates")


def _registry(args: argparse.Namespace, shipped: bool = False) -> Path:
    """``--registry``, or the default: ``runs/surrogates``, or an existing ``./surrogates`` of earlier versions;
    with ``shipped`` (predict), the pretrained model of the package when neither exists."""
    if args.registry is not None:
        return Path(args.registry)
    if not DEFAULT_REGISTRY.exists() and LEGACY_REGISTRY.is_dir():
        print(f"registry: using ./{LEGACY_REGISTRY} (the default of earlier versions; the default is now "
              f"{DEFAULT_REGISTRY}: move it there, or pass --registry)", file=sys.stderr)
        return LEGACY_REGISTRY
    if shipped and not DEFAULT_REGISTRY.exists():
        from surrogate.pretrained import shipped_registry

        return shipped_registry().root
    return DEFAULT_REGISTRY


def _print_json(out: dict) -> None:
    """One JSON object on stdout, always valid JSON: NaN and infinities become null."""
    from fem.output.io import json_safe

    print(json.dumps(json_safe(out), indent=2, allow_nan=False, default=str))


def _params(text: str | None) -> dict:
    from surrogate.errors import SurrogateError

    if not text:
        return {}
    try:
        params = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SurrogateError(f"--params is not valid JSON ({exc}); e.g. --params '{{\"n_members\": 3}}'") from None
    if not isinstance(params, dict):
        raise SurrogateError("--params must be a JSON object of model parameters")
    return params


def _fmt_metrics(m: dict | None) -> str:
    if not m:
        return "not scored"
    r2 = "nan" if m["r2"] is None else f"{m['r2']:.3f}"
    return (f"R^2 {r2}, RMSE {m['rmse_N']:.3f} N, NLL {m['nll']:.3f}, "
            f"90 % interval covers {100 * m['coverage']['90']:.0f} %")


def _print_scores(heading: str, metrics: dict) -> None:
    """``heading``, then one indented line of scores per model (:func:`_fmt_metrics`)."""
    print(heading)
    for name, m in metrics.items():
        print(f"  {name}: {_fmt_metrics(m)}")


def cmd_retrain(args: argparse.Namespace) -> int:
    from surrogate.workflow import retrain

    if args.response and args.designs:
        from loop.commands.lab import run_folders
        from loop.lab.response import ensure_responses

        written = ensure_responses(run_folders([args.designs]))
        if written:
            print(f"actuated response written for {written} design(s)")
    from loop.lab.outputs import created_folders, remove_if_empty

    registry = _registry(args)
    created = created_folders(registry, *([Path(args.report)] if args.report else []))
    try:
        out = retrain(args.logs, args.designs, registry, kind=args.model, params=_params(args.params),
                      n_folds=args.folds, seed=args.seed, split=args.split, metric=args.metric,
                      min_gain=args.min_gain, force_promote=args.promote, report_dir=args.report,
                      response=args.response)
    except BaseException:
        remove_if_empty(created)  # a failed first retrain leaves no empty registry behind
        raise
    if args.json:
        _print_json(out)
        return 0
    d = out["dataset"]
    _print_scores(f"data: {d['rows']} grasps of {d['designs']} designs, fingerprint {d['fingerprint'][:12]}",
                  out["metrics"])
    state = "promoted to current" if out["promoted"] else f"stored; current stays {out['current_before']}"
    print(f"{out['version']} {state}: {out['reason']}")
    print(f"report: {out['report']}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from surrogate.workflow import evaluate

    out = evaluate(_registry(args), args.logs or (), args.designs, args.version, args.report)
    if args.json:
        _print_json(out)
        return 0
    d = out["dataset"]
    _print_scores(f"{out['version']} on {d['rows']} grasps of {d['designs']} designs:", out["metrics"])
    print(f"report: {out['report']}")
    return 0


def _write_responses(run_dirs: list[Path], spec) -> None:
    """Write the actuated response a response model reads, where a run folder lacks it (one line on stderr)."""
    if not spec.response:
        return
    from loop.lab.response import ensure_responses

    written = ensure_responses(run_dirs)
    if written:
        print(f"actuated response written for {written} design(s) (the model's response features)", file=sys.stderr)


def cmd_predict(args: argparse.Namespace) -> int:
    from surrogate.errors import SurrogateError
    from surrogate.predict import predict_designs

    objects = [o.strip() for o in args.objects.split(",") if o.strip()]
    if args.workers is not None and args.workers < 1:
        raise SurrogateError(f"--workers {args.workers}: give at least 1")
    out = predict_designs(args.run_dirs, _registry(args, shipped=True), args.version, objects, args.cycle,
                          args.vacuum_kPa, workers=args.workers, prepare=_write_responses)
    if args.json:
        _print_json(out)
        return 0
    print(f"model {out['version']} ({out['kind']}), centre pose, cycle {out['cycle']}, "
          f"vacuum {out['vacuum_kPa']:g} kPa")
    print(f"{'design':<24} {'object':<8} {'mean (N)':>9} {'std (N)':>9}")
    for r in out["predictions"]:
        print(f"{r['design_id']:<24} {r['object']:<8} {r['mean_N']:9.3f} {r['std_N']:9.3f}")
    return 0


def _guarded(func):
    """Run a command; a :class:`~surrogate.errors.SurrogateError`, or an :class:`OSError` (a folder that cannot
    be read or written, a full disk), becomes one line on stderr and status 2."""

    def run(args: argparse.Namespace) -> int:
        from loop.lab.outputs import os_reason
        from surrogate.errors import SurrogateError

        try:
            return func(args)
        except SurrogateError as exc:
            print(f"gripforge surrogate {args.surrogate_command}: error: {exc}", file=sys.stderr)
            return 2
        except OSError as exc:
            print(f"gripforge surrogate {args.surrogate_command}: error: {os_reason(exc)}; free space or choose "
                  "a writable --registry/--report", file=sys.stderr)
            return 2

    run.__doc__ = func.__doc__
    return run


def register(subparsers) -> None:
    """Add ``surrogate`` with its ``retrain``, ``evaluate`` and ``predict`` sub-commands."""
    from surrogate.names import DEFAULT_KIND, METRICS, MODEL_KINDS, OBJECTS, SPLITS

    p = subparsers.add_parser("surrogate", help="learn grip force from simulated designs and grasp logs",
                              description="Learn grip force from simulated designs and grasp logs. The model "
                                          f"registry is {DEFAULT_REGISTRY} unless --registry names another.")
    sub = p.add_subparsers(dest="surrogate_command", required=True)

    r = sub.add_parser("retrain", help="train on all logs so far plus new ones; promote when better")
    r.add_argument("--logs", nargs="+", default=[], metavar="DIR", help="new log-store folder(s) (*.parquet)")
    r.add_argument("--designs", help="design archive: folder of run folders (default: the registry's)")
    r.add_argument("--registry", help=f"registry folder (default {DEFAULT_REGISTRY})")
    r.add_argument("--model", default=DEFAULT_KIND, choices=sorted(MODEL_KINDS), help="model kind")
    r.add_argument("--params", help="model parameters as a JSON object, e.g. '{\"n_members\": 5}'")
    r.add_argument("--folds", type=int, default=5, help="design-grouped folds (default 5)")
    r.add_argument("--split", default="design", choices=SPLITS, help="design folds or forward campaign rounds")
    r.add_argument("--seed", type=int, default=0, help="seed of the folds and the model (default 0)")
    r.add_argument("--metric", default="rmse", choices=sorted(METRICS), help="promotion metric (default rmse)")
    r.add_argument("--min-gain", type=float, default=0.0, dest="min_gain",
                   help="relative improvement required to promote (default 0)")
    r.add_argument("--promote", action="store_true", help="promote the new model whatever the comparison says")
    r.add_argument("--report", help="also write the report into this folder")
    r.add_argument("--response", action=argparse.BooleanOptionalAction, default=None,
                   help="use the designs' actuated response (response.json; written where missing when --designs "
                        "is given) as inputs (default: as the current model)")
    r.add_argument("--json", action="store_true", help="print one JSON object")
    r.set_defaults(func=_guarded(cmd_retrain))

    e = sub.add_parser("evaluate", help="score a stored model on logged grasps")
    e.add_argument("--logs", nargs="+", metavar="DIR", help="log-store folder(s) (default: the registry's)")
    e.add_argument("--designs", help="design archive (default: the registry's)")
    e.add_argument("--registry", help=f"registry folder (default {DEFAULT_REGISTRY})")
    e.add_argument("--version", help="model version (default: current)")
    e.add_argument("--report", help="report folder (default <registry>/reports/<version>-evaluate-<data>)")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=_guarded(cmd_evaluate))

    q = sub.add_parser("predict", help="predicted retention force of run folders at the centre pose")
    q.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run folder(s) written by gripforge optimize")
    q.add_argument("--registry", help=f"registry folder (default {DEFAULT_REGISTRY}; where it does not "
                   "exist, the shipped pretrained model)")
    q.add_argument("--version", help="model version (default: current)")
    q.add_argument("--objects", default=",".join(OBJECTS), help="comma-separated objects (default all)")
    q.add_argument("--cycle", type=int, default=0, help="gripper cycle count (default 0: fresh)")
    q.add_argument("--vacuum-kPa", type=float, dest="vacuum_kPa",
                   help="gauge vacuum in kPa, negative (default: median of the training grasps)")
    q.add_argument("--workers", type=int, help="processes reading the run folders (default: every CPU)")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=_guarded(cmd_predict))
