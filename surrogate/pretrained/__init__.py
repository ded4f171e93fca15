"""The pretrained surrogate shipped with gripforge: a read-only model registry inside the package.

This folder is a :class:`surrogate.registry.Registry` (``v1/model.json``, the card, and ``v1/weights.pt``, the
``current.json`` pointer), written by ``experiments/surrogate/ship_pretrained.py`` from a model trained on
screening/full pairs (``experiments/surrogate/make_pairs.py``). Its card says what it was trained on (the
data fingerprint, designs and grasps), how well it predicts held-out designs (R^2, interval coverage, rank
correlations against the prior), which pair of fidelity levels it was trained for (``fidelity_pair``), and
the code version. It is the default model of ``gripforge surrogate predict`` and of campaigns
(``[surrogate] init = "default"``).
"""

from __future__ import annotations

from pathlib import Path

from surrogate.errors import SurrogateError

__all__ = ["SHIPPED", "shipped_registry"]

#: The folder of the shipped registry.
SHIPPED = Path(__file__).resolve().parent


def shipped_registry():
    """The shipped registry (:class:`surrogate.registry.Registry`); an error naming the fix when it is absent."""
    from surrogate.registry import POINTER, Registry

    if not (SHIPPED / POINTER).is_file():
        raise SurrogateError(f"no pretrained model is installed ({SHIPPED} has no {POINTER}); reinstall gripforge, "
                             "or give --registry DIR (a campaign: [surrogate] init = \"none\" or a registry path)")
    return Registry(SHIPPED)
