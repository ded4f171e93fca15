"""Which scorer rates a round's designs: the registry's current surrogate while it earns it, else the prior.

The scorer of round ``k`` is decided once, at the round's start, and recorded in ``rounds.json`` (step 1 of
:mod:`loop.campaign.runner`), so a resumed round scores as it began. The decision:

1. the campaign's ``init`` model is copied into its registry before round 1
   (:meth:`loop.campaign.retraining.Retraining.seed_init`);
2. with no current model (a cold start before its first refit, or ``update = "none"`` without ``init``), the
   prior scores;
3. with ``gate = "off"`` the current model scores;
4. with ``gate = "rank"`` (:mod:`loop.campaign.gate`), the evidence the last update recorded (the tested
   designs' measured force, the surrogate's out-of-fold prediction and the prior), with the model card's
   offline rank correlations as the starting belief when the current model is the init model, decides.

The record holds the scorer's kind, the version, the correction of the predictions (``update = "correct"``)
and the gate's decision with both rank correlations.
"""

from __future__ import annotations

from typing import Any

from loop.campaign.context import CampaignPart


class Scoring(CampaignPart):
    """The scorer of each round of a campaign."""

    def round_scorer(self, k: int) -> Any:
        """The scorer of round ``k`` (decided once and recorded)."""
        from loop.campaign.acquisition import PriorScorer, SurrogateScorer, measured_values

        cfg = self.campaign.cfg
        with self.campaign.paths.locked():
            info = self.campaign.paths.round(k).get("scorer")
            if info is None:
                info = self.decide(k)
                self.campaign.paths.update_round(k, scorer=info)
        if info["kind"] == "prior":
            return PriorScorer(cfg.acquisition)
        measured = measured_values(self.campaign.paths.store, self.campaign.objectives, cfg.lab.durability_cycles)
        best = {o.name: max((v[o.name] for v in measured.values() if o.name in v), default=0.0)
                for o in self.campaign.objectives}
        return SurrogateScorer(self.campaign.paths.registry, info["version"], cfg.acquisition, cfg.lab, best,
                               info.get("correction"))

    def last_update(self, k: int) -> dict:
        """The ``surrogate`` entry of the latest round before ``k`` that recorded one (empty before any)."""
        for rec in reversed(self.campaign.paths.read_rounds()[:k - 1]):
            if rec.get("surrogate"):
                return rec["surrogate"]
        return {}

    def decide(self, k: int) -> dict:
        """The scorer record of round ``k`` (module docstring)."""
        from loop.campaign.gate import Belief, decide

        cfg = self.campaign.cfg
        sc = cfg.surrogate
        prior = {"kind": "prior", "prior": cfg.acquisition.prior}
        if not sc.enabled:
            return prior
        self.campaign.retraining.seed_init()
        version = self.campaign.retraining.current()
        if version is None:
            return {**prior, "reason": "no surrogate yet"}
        last = self.last_update(k)
        correction = last.get("correction") if last.get("version") == version else None
        info: dict[str, Any] = {"kind": "surrogate", "version": version, "correction": correction}
        if sc.gate == "off":
            return info
        from surrogate.registry import Registry

        card = Registry(self.campaign.paths.registry).card(version)
        belief = Belief.from_card(card, cfg.acquisition.prior, sc.belief_weight) if card.get("imported_from") \
            else None
        ev = last.get("evidence") or {"measured_N": [], "surrogate_oof_N": [], "prior": []}
        keep = [i for i, v in enumerate(ev["surrogate_oof_N"]) if v is not None and ev["measured_N"][i] is not None
                and ev["prior"][i] is not None]
        decision = decide([ev["measured_N"][i] for i in keep], [ev["surrogate_oof_N"][i] for i in keep],
                          [ev["prior"][i] for i in keep], belief)
        gate = decision.as_dict()
        if decision.use_surrogate:
            return {**info, "gate": gate}
        self.campaign.say(f"  round {k}: scored by the prior: {decision.reason}")
        return {**prior, "withheld": {"version": version, **gate}}
