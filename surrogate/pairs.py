"""The fidelity pair of a model: which screening runs it reads, and which promoted designs it predicts.

A model trained on pairs (a screening run folder as the input, the lab force of the design that promotion
made of the same genome as the target) answers only for screening runs like the ones it was trained on.
Its card's ``fidelity_pair`` holds the :func:`level_key` of both levels:

* ``scene_content_sha256``: the SHA-256 of the resolved scene (its dict as JSON with sorted keys, so a
  comment or the file's path does not matter, but every number, material, support and pressure model does);
* ``settings``: every optimiser setting that changes the design (all of them but ``checkpoint_every`` and
  ``seed``, which is only recorded), less those at the value older records ran under
  (:func:`fem.optim.optimize.comparable_settings`: ``mean_change_tol = 0``, the rule off), so that such a level
  has the key of the levels made before the setting existed.

:func:`run_folder_key` reads the same key from a run folder's ``config.json``, so a screening folder can
be checked against the card before it is scored (:func:`check_run_folder`).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from surrogate.errors import SurrogateError

__all__ = ["NEUTRAL_SETTINGS", "check_run_folder", "key_differences", "level_key", "run_folder_key"]

#: Optimiser settings that do not change the design an optimisation ends with (the seed is only recorded: the
#: optimisation draws no random numbers).
NEUTRAL_SETTINGS = ("checkpoint_every", "seed")


def level_key(scene: Mapping[str, Any], settings: Mapping[str, Any]) -> dict[str, Any]:
    """The key of a fidelity level: the resolved scene dict and the optimiser settings (module docstring)."""
    blob = json.dumps(json.loads(json.dumps(dict(scene), default=str)), sort_keys=True).encode()
    from fem.optim.optimize import comparable_settings

    kept = comparable_settings({k: v for k, v in sorted(dict(settings).items()) if k not in NEUTRAL_SETTINGS})
    return {"scene_content_sha256": hashlib.sha256(blob).hexdigest(), "settings": kept}


def run_folder_key(run_dir: str | Path) -> dict[str, Any]:
    """The :func:`level_key` of the optimisation a run folder holds (from its ``config.json``)."""
    path = Path(run_dir) / "config.json"
    try:
        config = json.loads(path.read_text(encoding="utf-8"))
        return level_key(config["scene"], config["settings"])
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise SurrogateError(f"{path}: cannot read the run's scene and settings ({exc}); is it a run folder "
                             "written by gripforge optimize or a campaign?") from None


def key_differences(want: Any, got: Any, prefix: str) -> list[str]:
    """The dotted entries where two keys differ, each with both values."""
    if isinstance(want, dict) and isinstance(got, dict):
        out: list[str] = []
        for k in sorted(set(want) | set(got)):
            out += key_differences(want.get(k), got.get(k), f"{prefix}.{k}")
        return out
    if want == got:
        return []
    return [f"{prefix} ({_short(want)} in the model's card, {_short(got)} here)"]


def _short(value: Any) -> str:
    """A digest cut to 12 characters, anything else as repr."""
    return f"{value[:12]}..." if isinstance(value, str) and len(value) == 64 else repr(value)


def check_run_folder(card: Mapping[str, Any], run_dir: str | Path) -> None:
    """Refuse to score a run folder that is not a screening run of the card's fidelity pair.

    A card without ``fidelity_pair`` (a model trained on the designs that were tested) accepts any folder.

    Raises
    ------
    SurrogateError
        Naming the entries that differ.
    """
    pair = card.get("fidelity_pair")
    if not isinstance(pair, Mapping):
        return
    diff = key_differences(pair.get("screening"), run_folder_key(run_dir), "screening")
    if diff:
        raise SurrogateError(f"{run_dir}: model {card.get('version')} predicts the promoted design of a screening "
                             f"run of other settings: {'; '.join(diff[:3])}{' ...' if len(diff) > 3 else ''}; "
                             "optimise it with the screening settings of the card (fidelity_pair), or use a model "
                             "trained for these")
