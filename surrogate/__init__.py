"""Grip-force surrogates: datasets of (design, scene, grasp), baselines, torch ensembles, a registry.

Layers: :mod:`surrogate` imports :mod:`fem` (IO helpers, voxel occupancy,
the grasp objects) and never :mod:`loop`. Public names are re-exported here and imported lazily,
so ``import surrogate`` does not load torch.

Modules: :mod:`~surrogate.schema` (grasp-log columns, log-store reader),
:mod:`~surrogate.archive` (run folders), :mod:`~surrogate.resample`
(canonical voxel grid), :mod:`~surrogate.features` (feature spec),
:mod:`~surrogate.response` (the actuated response files), :mod:`~surrogate.contact`
(contact features of the actuated gripper and the object),
:mod:`~surrogate.dataset`, :mod:`~surrogate.splits`, :mod:`~surrogate.baselines`,
:mod:`~surrogate.models`, :mod:`~surrogate.evaluation`, :mod:`~surrogate.metrics`,
:mod:`~surrogate.registry`, :mod:`~surrogate.report`, :mod:`~surrogate.workflow`,
:mod:`~surrogate.synthetic` (test and benchmark data).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "SurrogateError": "surrogate.errors",
    "LOG_COLUMNS": "surrogate.schema", "OBJECTS": "surrogate.names", "read_log_store": "surrogate.schema",
    "DesignRecord": "surrogate.archive", "read_design": "surrogate.archive",
    "FeatureSpec": "surrogate.features",
    "GraspDataset": "surrogate.dataset", "build_dataset": "surrogate.dataset", "query_dataset": "surrogate.dataset",
    "design_folds": "surrogate.splits", "group_kfold": "surrogate.splits", "round_splits": "surrogate.splits",
    "SurrogateModel": "surrogate.base", "make_model": "surrogate.base",
    "PaperLinear": "surrogate.baselines", "GradientBoostingSurrogate": "surrogate.baselines",
    "DeepEnsemble": "surrogate.models",
    "cross_val_predict": "surrogate.evaluation", "summarize": "surrogate.metrics",
    "conformal_scale": "surrogate.calibration", "calibrate_out_of_fold": "surrogate.calibration",
    "Registry": "surrogate.registry",
    "retrain": "surrogate.workflow", "evaluate": "surrogate.workflow", "predict_designs": "surrogate.predict",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'surrogate' has no attribute {name!r}")
