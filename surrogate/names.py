"""The names a user chooses among: model kinds, promotion metrics, splits and test objects.

They live here, with no import but the standard library, because ``gripforge``
builds its whole command-line parser (with these as its choices) at every
start: importing them from the modules that use them would load
scikit-learn, scipy and pyarrow (more than a second) before any command runs.
The modules that use them re-export them.
"""

from __future__ import annotations

__all__ = ["DEFAULT_KIND", "METRICS", "MODEL_KINDS", "OBJECTS", "SPLITS"]

#: Kind name -> "module:Class"; the registry rebuilds only these.
MODEL_KINDS: dict[str, str] = {
    "paper_linear": "surrogate.baselines:PaperLinear",
    "gradient_boosting": "surrogate.baselines:GradientBoostingSurrogate",
    "deep_ensemble": "surrogate.models:DeepEnsemble",
}
#: The kind ``gripforge surrogate retrain`` trains unless told otherwise.
DEFAULT_KIND = "deep_ensemble"
#: Promotion metrics: name -> (metrics key, lower is better).
METRICS: dict[str, tuple[str, bool]] = {"rmse": ("rmse_N", True), "mae": ("mae_N", True), "nll": ("nll", True),
                                        "r2": ("r2", False)}
#: How the comparison of two models splits the data: design-grouped folds, or forward campaign rounds.
SPLITS: tuple[str, ...] = ("design", "round")
#: The paper's test objects, in the order of the grasp protocol.
OBJECTS: tuple[str, ...] = ("sphere", "cube", "coin")
