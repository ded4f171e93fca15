"""Where a campaign's surrogate starts: ``[surrogate] init``, and the fidelity pair a model was trained for.

``init`` is one of

* ``"default"``: the model shipped in the package (:mod:`surrogate.pretrained`);
* ``"PATH"`` or ``"PATH:vN"``: the current model (or version ``vN``) of a registry folder, relative to the
  config file;
* ``"none"``: a cold start (the campaign trains its own surrogate once it has tested designs, or, with
  ``update = "none"``, never: the prior scores every round).

The model is resolved when the config is read and recorded in the campaign's identity with the SHA-256 of
its weights, so a resumed campaign cannot start from another model.

A model that scores screening designs must have learned what promotion makes of them, on the same levels.
Its card's ``fidelity_pair`` holds :func:`fidelity_key` of the screening and the full level it was
trained for (:mod:`surrogate.pairs`: the resolved scene's content and every optimiser setting that changes
a design); :func:`check_pair` refuses a campaign whose levels differ, naming the first entries that do.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from loop.errors import LoopError

__all__ = ["InitModel", "check_pair", "fidelity_key", "resolve_init"]

@dataclass(frozen=True)
class InitModel:
    """A resolved ``init``: the registry, the version, what the config said, and the card."""

    given: str
    registry: Path
    version: str
    card: dict

    @property
    def weights_sha256(self) -> str:
        return "".join(str(v) for v in (self.card.get("files") or {}).values())

    def identity(self) -> dict[str, Any]:
        """What the campaign records (``surrogate.init``): the name given, the version and the weights' digest."""
        return {"given": self.given, "version": self.version, "sha256": self.weights_sha256}


def resolve_init(text: str, base: Path, where: str = "surrogate.init") -> InitModel | None:
    """The model ``init`` names (module docstring); None for ``"none"``.

    Raises
    ------
    LoopError
        Naming ``where`` for a registry or version that cannot be read.
    """
    from surrogate.errors import SurrogateError
    from surrogate.registry import Registry

    if text == "none":
        return None
    try:
        if text == "default":
            from surrogate.pretrained import shipped_registry

            registry = shipped_registry()
            version = registry.current()
        else:
            named = re.fullmatch(r"(.+):(v\d+)", text)
            path, version = (named.group(1), named.group(2)) if named else (text, None)
            root = Path(path)
            registry = Registry(root if root.is_absolute() else base / root)
            version = version or registry.current()
            if version is None:
                raise SurrogateError(f"registry {registry.root} has no current model; name a version (PATH:vN)")
        card = registry.card(version)
    except SurrogateError as exc:
        raise LoopError(f"{where} = {text!r}: {exc}") from None
    return InitModel(text, registry.root.resolve(), version, card)


def fidelity_key(fidelity: Any) -> dict[str, Any]:
    """The :func:`surrogate.pairs.level_key` of a campaign's fidelity level (its resolved scene and settings)."""
    from surrogate.pairs import level_key

    return level_key(fidelity.load_scene().raw, fidelity.settings.as_dict())


def check_pair(init: InitModel, screening: Any, full: Any, where: str = "surrogate.init") -> None:
    """Refuse a model trained for other levels than the campaign's screening and full levels.

    Raises
    ------
    LoopError
        For a card without ``fidelity_pair`` (a model trained on tested designs alone, not on pairs), or one
        whose pair differs, naming the entries that differ and the fixes.
    """
    pair = init.card.get("fidelity_pair")
    fix = ('use levels the model was trained for, set [surrogate] init = "none" (the campaign trains its own), or '
           "train a model for these levels (experiments/surrogate/make_pairs.py --config THIS_CONFIG)")
    if not isinstance(pair, dict):
        raise LoopError(f"{where} = {init.given!r}: model {init.version} was not trained on screening/full pairs "
                        f"(its card has no fidelity_pair), so it cannot score screening designs; {fix}")
    from surrogate.pairs import key_differences

    diff = key_differences(pair.get("screening"), fidelity_key(screening), "screening") + \
        key_differences(pair.get("full"), fidelity_key(full), "full")
    if diff:
        if all(".settings.mean_change_tol " in d for d in diff):
            fix = ("its levels were made before the mean-change stopping rule existed: set [optimize] "
                   "mean_change_tol = 0 (the rule off) to run them as they were made, or " + fix)
        raise LoopError(f"{where} = {init.given!r}: model {init.version} was trained for other fidelity levels: "
                        f"{'; '.join(diff[:3])}{' ...' if len(diff) > 3 else ''}; {fix}")
