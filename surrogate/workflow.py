"""The surrogate's three jobs: retrain on the logs so far, evaluate a stored model, predict designs.

``retrain`` (the rule the loop relies on):

1. the log stores are the registry's remembered ones plus the new ones
   (``logs.json``); the dataset joins all their grasps with the archive;
2. one set of grouped splits (design folds, or forward campaign rounds) is
   drawn with the seed;
3. on those splits the new model's recipe and the paper's linear fit are
   scored out of fold; so is the current model's recipe (its kind and
   parameters), trained in every split only on the grasps of the logs it was
   trained on, so both models are judged on the same held-out grasps and the
   comparison answers "does the new model predict unseen designs better";
   every model's held-out intervals are calibrated split by split
   (:mod:`surrogate.calibration`), which leaves its means alone;
4. the new model, fitted on every grasp, its std scaled by the conformal
   scale of all its out-of-fold rows, is stored as the next version; the
   ``current`` pointer moves to it only when it is better on the chosen metric
   (or promotion is forced, or there is no current model);
5. the report (JSON, Markdown, parity and calibration plot) goes to
   ``<registry>/reports/<version>/`` (and a copy wherever asked).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.base import clone

from surrogate.base import make_model, model_class, param_names
from surrogate.baselines import PaperLinear
from surrogate.calibration import LEVEL as CALIBRATION_LEVEL
from surrogate.calibration import calibrate_out_of_fold
from surrogate.dataset import build_dataset
from surrogate.errors import SurrogateError
from surrogate.evaluation import cross_val_predict
from surrogate.features import FeatureSpec
from surrogate.metrics import finite_or_none, summarize
from surrogate.names import DEFAULT_KIND, SPLITS
from surrogate.predict import predict_designs  # re-exported: the three commands in one place
from surrogate.registry import Registry, is_better
from surrogate.report import write_report
from surrogate.splits import design_folds, round_splits

__all__ = ["DEFAULT_KIND", "evaluate", "predict_designs", "retrain"]


def _merge_logs(known: Sequence[str], new: Sequence[str | Path]) -> list[str]:
    out = []
    for p in list(known) + [str(Path(p).resolve()) for p in new]:
        if p not in out:
            out.append(p)
    for p in known:
        if not Path(p).is_dir():
            raise SurrogateError(f"log store {p}, recorded in the registry's logs.json, no longer exists; "
                                 "restore it or remove it from logs.json")
    return out


def _splits(dataset, split: str, n_folds: int, seed: int) -> tuple[list, dict]:
    if split == "design":
        folds = design_folds(dataset, n_folds, seed)
        return folds, {"kind": "design", "n_folds": n_folds, "seed": seed,
                       "description": f"{n_folds} design-grouped folds (seed {seed}): no design in train and test"}
    if split == "round":
        folds = round_splits(dataset.rounds, dataset.groups, dataset.rows["timestamp"])
        names = [f[2] for f in folds]
        return folds, {"kind": "round", "rounds": names,
                       "description": f"forward campaign rounds: train on earlier rounds, test on each of {names} "
                                      "(designs seen in training dropped from the test)"}
    raise SurrogateError(f"split {split!r}; choose one of {SPLITS}")


def _with_seed(kind: str, params: Mapping[str, Any] | None, seed: int) -> dict:
    params = dict(params or {})
    names = param_names(model_class(kind))
    for key in ("seed", "random_state"):
        if key in names and key not in params:
            params[key] = seed
    return params


def _scored(name: str, model, dataset, splits, train_mask=None) -> tuple[dict, tuple | None]:
    """Out-of-fold scores of ``model``, its intervals calibrated split by split (:mod:`surrogate.calibration`);
    also ``(mean, std, scale)``, the scale of every split's rows for the model fitted on all."""
    try:
        mean, std = cross_val_predict(model, dataset, splits, train_mask)
    except SurrogateError as exc:
        return {"name": name, "metrics": None, "error": str(exc)}, None
    std, split_scales, scale = calibrate_out_of_fold(dataset.y, mean, std, splits)
    return {"name": name, "metrics": summarize(dataset.y, mean, std, dataset.objects), "interval_scale": scale,
            "split_interval_scales": split_scales}, (mean, std, scale)


def retrain(log_dirs: Sequence[str | Path], designs_dir: str | Path | None, registry_root: str | Path, *,
            kind: str = DEFAULT_KIND, params: Mapping[str, Any] | None = None, n_folds: int = 5, seed: int = 0,
            split: str = "design", metric: str = "rmse", min_gain: float = 0.0, force_promote: bool = False,
            report_dir: str | Path | None = None, response: bool | None = None, oof: bool = False,
            oof_before_cycle: int | None = None) -> dict:
    """Train on every log so far plus ``log_dirs``, compare with the current model, store, maybe promote.

    Parameters
    ----------
    log_dirs : sequence of path
        New log stores (may be empty when the registry remembers some).
    designs_dir : path, optional
        The design archive; default the registry's remembered one.
    registry_root : path
        The registry folder (created when missing).
    kind, params :
        The new model's kind (:data:`surrogate.base.MODEL_KINDS`) and parameters.
    n_folds, seed, split :
        Grouped splits of the comparison (``'design'`` folds or forward ``'round'`` splits); ``seed`` also
        seeds the model unless ``params`` sets it.
    metric, min_gain :
        Promotion rule (:func:`surrogate.registry.is_better`).
    force_promote : bool
        Promote whatever the comparison says.
    report_dir : path, optional
        Also write the report there.
    response : bool, optional
        Give the new model the designs' actuated response (``response.json``, :mod:`surrogate.response`);
        default: as the current model has it (none: no). The current model is refit with its own features.
    oof, oof_before_cycle : bool, int, optional
        Also return (and keep in the new version's card, ``metrics.oof``) per design and object the mean
        of the new model's out-of-fold predictions over the design's grasps at the centre pose (before the
        durability cycle ``oof_before_cycle``, when given): what a campaign's rank gate compares with the
        measured means over the same grasps.

    Returns
    -------
    dict
        ``version``, ``promoted``, ``reason``, ``current_before``, ``report``, ``metrics``, ``dataset``
        (and ``oof``).
    """
    registry = Registry(registry_root, create=True)
    state = registry.read_logs_state()
    logs = _merge_logs(state["log_dirs"], log_dirs)
    if not logs:
        raise SurrogateError("no log store: give --logs DIR (the registry remembers none yet)")
    designs = designs_dir if designs_dir is not None else state["designs_dir"]
    if designs is None:
        raise SurrogateError("no design archive: give --designs DIR (the folder of run folders)")
    designs = str(Path(designs).resolve())
    model = make_model(kind, _with_seed(kind, params, seed))
    current = registry.current()
    card = registry.card(current) if current is not None else {}
    current_response = FeatureSpec.from_dict(card["feature_spec"]).response if "feature_spec" in card else False
    response = current_response if response is None else bool(response)
    dataset = build_dataset(logs, designs, response=response)
    splits, split_info = _splits(dataset, split, n_folds, seed)

    new_entry, new_pred = _scored(f"new ({kind})", model, dataset, splits)
    if new_pred is None:
        raise SurrogateError(f"the new model cannot be cross-validated: {new_entry['error']}")
    entries = [new_entry]
    notes = []
    cur_entry = None
    if current is not None:
        cur_data = dataset if current_response == response else build_dataset(logs, designs, response=current_response)
        hashes = [f["sha256"][:16] for f in (card.get("data") or {}).get("log_files", [])]
        mask = np.isin(cur_data.rows["source"], hashes)
        name = f"current {current} ({card['kind']}), refit on its own logs"
        if not mask.any():
            mask, name = None, f"current {current} ({card['kind']}), refit on all logs"
            notes.append(f"none of {current}'s log files is among today's logs; its recipe was refit on all of them")
        cur_entry, _ = _scored(name, registry.recipe(current), cur_data, splits, mask)
        if cur_entry["metrics"] is None and mask is not None:
            notes.append(f"{current} could not be refit on its own logs alone ({cur_entry['error']}); "
                         "its recipe was refit on all logs")
            cur_entry, _ = _scored(f"current {current} ({card['kind']}), refit on all logs",
                                   registry.recipe(current), cur_data, splits)
        entries.append(cur_entry)
    base_entry, _ = _scored("paper linear fit (SE, D at the centre pose)", PaperLinear(), dataset, splits)
    entries.append(base_entry)

    if force_promote:
        promoted, reason = True, "promotion forced (--promote)"
    elif current is None:
        promoted, reason = True, "no current model"
    elif cur_entry is None or cur_entry["metrics"] is None:
        promoted, reason = True, f"the current model could not be scored ({cur_entry and cur_entry.get('error')})"
    else:
        promoted, reason = is_better(new_entry["metrics"], cur_entry["metrics"], metric, min_gain)

    mean, std, scale = new_pred
    final = clone(model).fit(dataset).calibrate_intervals(scale)
    metrics = {"cv": new_entry["metrics"], "split": split_info, "compared_with": current,
               "current_cv": cur_entry["metrics"] if cur_entry else None,
               "baseline_linear_cv": base_entry["metrics"], "promotion_metric": metric,
               "interval_scale": scale, "split_interval_scales": new_entry["split_interval_scales"]}
    if oof:
        metrics["oof"] = _centre_means(dataset, mean, oof_before_cycle)
    version = registry.save(final, dataset, metrics=metrics, notes=f"retrain; {reason}")
    if promoted:
        registry.promote(version, reason)
    registry.write_logs_state(logs, designs)
    entries[0]["name"] = f"new {version} ({kind})"
    notes.append(f"intervals calibrated (surrogate.calibration, level {CALIBRATION_LEVEL}): each split's held-out "
                 "std is scaled by the conformal scale of the other splits' rows "
                 f"({', '.join(f'{s:.3g}' for s in new_entry['split_interval_scales'])}); {version} predicts "
                 f"its std times {scale:.3g}, the scale of every split's rows")
    word = "promoted" if promoted else "kept as a candidate"
    report = {"title": f"surrogate retrain: {version}", "dataset": dataset.summary(), "split": split_info,
              "models": entries, "logs": logs, "designs": designs,
              "decision": {"version": version, "promoted": promoted, "reason": reason, "current_before": current,
                           "current_after": registry.current(),
                           "summary": f"{version} {word}: {reason}."},
              "notes": notes}
    folder = write_report(registry.root / "reports" / version, report, dataset.y, mean, std, dataset.objects)
    if report_dir is not None:
        write_report(report_dir, report, dataset.y, mean, std, dataset.objects)
    out = {"version": version, "promoted": promoted, "reason": reason, "current_before": current,
           "report": str(folder), "metrics": {e["name"]: e["metrics"] for e in entries},
           "dataset": dataset.summary()}
    if oof:
        out["oof"] = metrics["oof"]
    return finite_or_none(out)


def _centre_means(dataset, values: np.ndarray, before_cycle: int | None = None) -> dict[str, dict[str, float]]:
    """Per design and object, the mean of ``values`` over its rows at the centre pose (before ``before_cycle``)."""
    keep = dataset.centre_mask()
    if before_cycle:
        keep &= np.asarray(dataset.rows["cycle"]) < before_cycle
    out: dict[str, dict[str, list[float]]] = {}
    for d, o, v in zip(dataset.groups[keep].tolist(), dataset.objects[keep].tolist(), values[keep].tolist(),
                       strict=True):
        out.setdefault(d, {}).setdefault(o, []).append(v)
    return {d: {o: float(np.mean(v)) for o, v in objs.items()} for d, objs in out.items()}


def evaluate(registry_root: str | Path, log_dirs: Sequence[str | Path] = (), designs_dir: str | Path | None = None,
             version: str | None = None, report_dir: str | Path | None = None) -> dict:
    """Score a stored model (default the current one), as trained, on logged grasps.

    Without ``log_dirs``/``designs_dir`` the registry's remembered ones are
    used. Scores are given on every grasp and on the grasps of designs the
    model never saw in training (the honest number).
    """
    registry = Registry(registry_root)
    model, card = registry.load(version)
    version = card["version"]
    state = registry.read_logs_state()
    logs = [str(p) for p in log_dirs] or state["log_dirs"]
    designs = designs_dir if designs_dir is not None else state["designs_dir"]
    if not logs or designs is None:
        raise SurrogateError("evaluate needs --logs and --designs (the registry remembers none)")
    dataset = build_dataset(logs, designs, model.spec_)
    mean, std = model.predict(dataset)
    seen = np.isin(dataset.groups, (card.get("data") or {}).get("design_ids", []))
    entries = [{"name": f"{version} ({card['kind']}), all grasps", "metrics":
                summarize(dataset.y, mean, std, dataset.objects)}]
    if (~seen).any():
        entries.insert(0, {"name": f"{version} ({card['kind']}), designs it never saw", "metrics":
                           summarize(dataset.y[~seen], mean[~seen], std[~seen], dataset.objects[~seen])})
    notes = [f"{int(seen.sum())} of {len(dataset)} grasps belong to designs {version} was trained on; "
             "scores on them are optimistic"]
    report = {"title": f"surrogate evaluate: {version}", "dataset": dataset.summary(), "models": entries,
              "logs": logs, "designs": str(designs), "notes": notes}
    rows = ~seen if (~seen).any() else np.ones(len(dataset), bool)
    folder = Path(report_dir) if report_dir is not None else (
        registry.root / "reports" / f"{version}-evaluate-{dataset.fingerprint[:8]}")
    write_report(folder, report, dataset.y[rows], mean[rows], std[rows], dataset.objects[rows])
    return finite_or_none({"version": version, "report": str(folder),
                           "metrics": {e["name"]: e["metrics"] for e in entries}, "dataset": dataset.summary()})
