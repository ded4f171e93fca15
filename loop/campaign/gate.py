"""The gate: whether the surrogate or the prior scores a round, by how well each ranks the tested designs.

What a campaign needs from a scorer is the order of the designs (TPE keeps the best fraction, promotion
takes the best few), so the gate compares rank correlations, not R^2. For the tested designs
:math:`i = 1 \\dots n` with measured force :math:`y_i` (the first objective's measured value), the
surrogate's out-of-fold prediction :math:`\\hat y_i` (made by a model that never saw design :math:`i`'s
grasps) and the prior's value :math:`p_i` (which sees no grasp at all),

.. math::

    \\rho_s = \\operatorname{Spearman}(\\hat y, y), \\qquad \\rho_p = \\operatorname{Spearman}(p, y).

Before the campaign has tested enough designs these are noisy, so each is shrunk towards a starting
belief :math:`\\rho^0` (for a pretrained model: the rank correlations both had on the held-out designs of
the pretraining data, written in its card), with the belief worth :math:`n_0` designs:

.. math::

    \\bar\\rho = \\frac{n_0 \\rho^0 + n \\rho}{n_0 + n}.

The surrogate scores when :math:`\\bar\\rho_s \\ge \\bar\\rho_p`, i.e. when it ranks the campaign's own
tested designs no worse than the prior does. Without a belief (a campaign that trains its surrogate from
scratch) the surrogate needs :data:`MIN_DESIGNS` tested designs with out-of-fold predictions first.
A Spearman correlation is computed on average ranks (ties share their mean rank); with fewer than three
designs, or a constant column, it is undefined (None) and counts as no evidence.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["MIN_DESIGNS", "Belief", "GateDecision", "decide", "spearman"]

#: Tested designs a surrogate without a starting belief needs before the gate may pick it.
MIN_DESIGNS = 3


def spearman(a: Sequence[float], b: Sequence[float]) -> float | None:
    """Spearman's rank correlation of two equal-length sequences (None when undefined).

    Undefined: fewer than three pairs, a non-finite value, or a constant column.
    """
    from scipy.stats import rankdata

    x, y = np.asarray(a, float), np.asarray(b, float)
    if x.shape != y.shape or x.size < 3 or not (np.isfinite(x).all() and np.isfinite(y).all()):
        return None
    rx, ry = rankdata(x), rankdata(y)
    if np.ptp(rx) == 0 or np.ptp(ry) == 0:
        return None
    return float(np.corrcoef(rx, ry)[0, 1])


@dataclass(frozen=True)
class Belief:
    """The starting belief of the gate (module docstring).

    Attributes
    ----------
    surrogate, prior : float
        :math:`\rho^0_s` and :math:`\rho^0_p`: the surrogate's and the prior's rank correlation on
        held-out pretraining designs.
    weight : float
        :math:`n_0`, what the belief is worth, in tested designs.
    source : str
        Where the belief comes from (the card, its data).
    """

    surrogate: float
    prior: float
    weight: float
    source: str = ""

    @classmethod
    def from_card(cls, card: Mapping[str, Any], prior: str, weight: float) -> Belief | None:
        """The belief a model card carries for the campaign's ``prior`` (``metrics.rank``, written by
        ``experiments/surrogate/pretrain.py``: the surrogate's and each prior's rank correlation on held-out
        pretraining designs), or None."""
        rank = (card.get("metrics") or {}).get("rank") or {}
        s, p = rank.get("surrogate_spearman"), (rank.get("prior_spearman") or {}).get(prior)
        if not isinstance(s, (int, float)) or not isinstance(p, (int, float)):
            return None
        return cls(float(s), float(p), float(weight), f"card {card.get('version')}: {rank.get('data', 'held-out')}")


@dataclass(frozen=True)
class GateDecision:
    """What the gate decided and on what (recorded in the round's ``rounds.json`` entry)."""

    use_surrogate: bool
    n_designs: int
    surrogate_spearman: float | None
    prior_spearman: float | None
    surrogate_belief: float | None
    prior_belief: float | None
    reason: str

    def as_dict(self) -> dict[str, Any]:
        def r(v: float | None) -> float | None:
            return None if v is None else round(float(v), 4)

        return {"use_surrogate": self.use_surrogate, "designs": self.n_designs,
                "surrogate_spearman": r(self.surrogate_spearman), "prior_spearman": r(self.prior_spearman),
                "surrogate_belief": r(self.surrogate_belief), "prior_belief": r(self.prior_belief),
                "reason": self.reason}


def _shrunk(belief: float | None, weight: float, value: float | None, n: int) -> float | None:
    if value is None:
        return belief
    if belief is None:
        return value
    return (weight * belief + n * value) / (weight + n)


def decide(measured: Sequence[float], surrogate_oof: Sequence[float], prior: Sequence[float],
           belief: Belief | None) -> GateDecision:
    """The gate of the module docstring.

    Parameters
    ----------
    measured, surrogate_oof, prior : sequence of float
        Per tested design: the measured force (N), the surrogate's out-of-fold prediction and the prior's
        value, in the same order.
    belief : Belief, optional
        The starting belief; None for a surrogate trained from scratch.
    """
    n = len(measured)
    if not (len(surrogate_oof) == n and len(prior) == n):
        raise ValueError("measured, surrogate_oof and prior must have one value per tested design")
    rho_s, rho_p = spearman(surrogate_oof, measured), spearman(prior, measured)
    if belief is None:
        if rho_s is None or n < MIN_DESIGNS:
            return GateDecision(False, n, rho_s, rho_p, None, None,
                                f"{n} tested design(s) with out-of-fold predictions; the surrogate needs "
                                f"{MIN_DESIGNS} with a defined rank correlation before it may score")
        bar_s, bar_p = rho_s, (rho_p if rho_p is not None else -1.0)
    else:
        bar_s = _shrunk(belief.surrogate, belief.weight, rho_s, n)
        bar_p = _shrunk(belief.prior, belief.weight, rho_p, n)
    use = bool(bar_s >= bar_p)
    word = "not worse than" if use else "worse than"
    reason = (f"surrogate ranks the {n} tested design(s) {word} the prior: rank correlation {bar_s:.3f} against "
              f"{bar_p:.3f}" + ("" if belief is None else f" (each shrunk to the belief worth {belief.weight:g} "
                                                          f"designs: {belief.surrogate:.3f} / {belief.prior:.3f})"))
    return GateDecision(use, n, rho_s, rho_p, None if belief is None else bar_s,
                        None if belief is None else bar_p, reason)
