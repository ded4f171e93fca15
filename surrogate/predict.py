"""Predicted retention force of run folders: ``gripforge surrogate predict``.

The run folders are read, and a response model's contact features computed,
in worker processes (:mod:`surrogate.parallel`) forked before torch and
scikit-learn are imported; the caller loads the model meanwhile. This module
imports neither at the top, so a fresh process starts reading at once.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from pathlib import Path

from surrogate.dataset import CENTRE_POSE, query_dataset, read_query_design
from surrogate.errors import SurrogateError
from surrogate.features import POSE_COLUMNS, FeatureSpec
from surrogate.names import OBJECTS
from surrogate.pairs import check_run_folder
from surrogate.parallel import background_map
from surrogate.registry import Registry

__all__ = ["predict_designs"]


def predict_designs(run_dirs: Sequence[str | Path], registry_root: str | Path, version: str | None = None,
                    objects: Sequence[str] = OBJECTS, cycle: int = 0, vacuum_kPa: float | None = None,
                    workers: int | None = None,
                    prepare: Callable[[Sequence[Path], FeatureSpec], None] | None = None) -> dict:
    """Mean and std of the retention force of each design and object at the centre pose.

    ``vacuum_kPa`` defaults to the median vacuum of the model's training grasps. A model trained on
    screening/full pairs (its card has ``fidelity_pair``) predicts the force of the design that promotion
    makes of a screening run, and refuses a run folder of other settings (:mod:`surrogate.pairs`).
    ``prepare(run_dirs, spec)``, when given, runs after those checks and before the folders are read (the
    command writes a response model's ``response.json`` there). The run folders are read
    (and a response model's contact features computed) by ``workers`` processes (default: every CPU;
    :func:`surrogate.parallel.background_map`) while the model loads.
    """
    registry = Registry(registry_root)
    version = version if version is not None else registry.current()
    if version is None:
        raise SurrogateError(f"registry {registry.root}: no current model; retrain, or give --version")
    card = registry.card(version)
    try:
        spec = FeatureSpec.from_dict(card["feature_spec"])
    except (KeyError, TypeError, ValueError) as exc:
        raise SurrogateError(f"registry {registry.root / version}: unreadable feature spec ({exc})") from None
    bad = [o for o in objects if o not in spec.objects]
    if bad or not objects:
        raise SurrogateError(f"objects {bad or list(objects)}: choose among {list(spec.objects)}")
    if vacuum_kPa is None:
        vacuum_kPa = float((card.get("data") or {}).get("vacuum_kPa_median") or -60.0)
    for p in run_dirs:  # a model trained on screening/full pairs answers for its screening runs only
        check_run_folder(card, p)
    if prepare is not None:  # the caller writes what the features need (the CLI: the actuated response)
        prepare([Path(p) for p in run_dirs], spec)
    read = functools.partial(read_query_design, spec=spec, objects=tuple(objects), pose=CENTRE_POSE)
    with background_map(read, [Path(p) for p in run_dirs], workers) as results:
        model, card = registry.load(version)
        read_back = results()
    records = [record for record, _ in read_back]
    contact = {key: value for _, features in read_back for key, value in features.items()}
    dataset = query_dataset(records, model.spec_, objects, cycle=cycle, vacuum_kPa=vacuum_kPa, contact=contact)
    mean, std = model.predict(dataset)
    where = {(d, o): i for i, (d, o) in enumerate(zip(dataset.groups.tolist(), dataset.objects.tolist(),
                                                          strict=True))}
    rows = [{"design_id": r.design_id, "run_dir": str(p), "object": o, "mean_N": float(mean[where[r.design_id, o]]),
             "std_N": float(std[where[r.design_id, o]])}
            for r, p in zip(records, run_dirs, strict=True) for o in objects]
    return {"version": card["version"], "kind": card["kind"], "cycle": cycle, "vacuum_kPa": vacuum_kPa,
            "pose": dict(zip(POSE_COLUMNS, CENTRE_POSE, strict=True)), "predictions": rows}
