"""How much of a grasp dataset's force variance each level of knowledge explains: the surrogate's ceilings.

Usage (from the repository root)::

    python experiments/surrogate/ceilings.py --logs runs/surrogate-dataset-150/logs \\
        --designs runs/surrogate-dataset-150/designs [--out experiments/surrogate/acceptance/ceilings.json]

Each line is the R^2 over all grasps of a predictor that knows the measured means of a grouping, fitted on the
same data (an upper bound for a model that predicts at that level, not a cross-validated score):

- ``repeat_noise``: the mean of every (design, object, pose) cell; what is left is repeat noise.
- ``design_object``: the mean per (design, object); pose effects are left out.
- ``design_times_profile``: the design's mean force times one (object, pose) profile shared by all designs,
  :math:`\\hat F = \\bar F_d \\, p_{o,\\pi}` with :math:`p` the mean of :math:`F / \\bar F_d` over the
  designs that hold (:math:`\\bar F_d > 0.1` N).
- ``design``: the mean per design.

Plus how many designs hold anything and the correlation of the design mean with the closing displacement among
sealed designs. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _r2(y: np.ndarray, pred: np.ndarray) -> float:
    return float(1.0 - np.mean((y - pred) ** 2) / np.var(y))


def _group_mean(keys: np.ndarray, y: np.ndarray) -> np.ndarray:
    _, inverse = np.unique(keys, return_inverse=True)
    return (np.bincount(inverse, y) / np.bincount(inverse))[inverse]


def ceilings(dataset, hold_N: float = 0.1) -> dict:
    """The R^2 ceilings of the module docstring for a :class:`surrogate.dataset.GraspDataset`."""
    from surrogate.features import POSE_COLUMNS

    y, d = dataset.y, dataset.design_index
    pose = np.array(["|".join(str(dataset.rows[c][i]) for c in POSE_COLUMNS) for i in range(len(dataset))])
    obj = dataset.objects.astype(str)
    design_mean = np.bincount(d, y) / np.bincount(d)
    scene = np.char.add(np.char.add(obj, "|"), pose)
    hold = design_mean[d] > hold_N
    _, inv = np.unique(scene, return_inverse=True)
    ratio = np.where(hold, y / np.where(hold, design_mean[d], 1.0), 0.0)
    profile = np.bincount(inv, ratio) / np.maximum(np.bincount(inv, hold.astype(float)), 1.0)
    names = dataset.spec.scalar_names
    sealed = dataset.design_scalars[:, names.index("sealed")] > 0
    closing = -dataset.design_scalars[:, names.index("output_displacement_mm")]
    corr = float(np.corrcoef(design_mean[sealed], closing[sealed])[0, 1]) if sealed.sum() > 2 else None
    return {
        "grasps": len(dataset), "designs": dataset.n_designs,
        "designs_that_hold": int((design_mean > hold_N).sum()), "hold_threshold_N": hold_N,
        "r2_ceiling": {
            "repeat_noise": _r2(y, _group_mean(np.char.add(np.char.add(d.astype(str), "|"), scene), y)),
            "design_object": _r2(y, _group_mean(np.char.add(np.char.add(d.astype(str), "|"), obj), y)),
            "design_times_profile": _r2(y, design_mean[d] * profile[inv]),
            "design": _r2(y, design_mean[d]),
        },
        "corr_design_mean_force_vs_closing_sealed": corr,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", required=True, nargs="+")
    parser.add_argument("--designs", required=True)
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args(argv)
    from surrogate.dataset import build_dataset

    out = ceilings(build_dataset(args.logs, args.designs))
    text = json.dumps(out, indent=2)
    print(text)
    if args.out:
        from fem.output.io import atomic_write_text

        atomic_write_text(Path(args.out), text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
