"""Which scorer rates a round's designs: the registry's current surrogate once it has earned it, else the prior.

The scorer of round ``k`` is decided once, at the round's start, and recorded in ``rounds.json`` (step 1 of
:mod:`loop.campaign.runner`), so a resumed round scores as it began.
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
                version = None
                if cfg.surrogate.enabled and (self.campaign.paths.registry / "current.json").is_file():
                    from surrogate.registry import Registry

                    version = Registry(self.campaign.paths.registry).current()
                info = {"kind": "surrogate", "version": version} if version else \
                    {"kind": "prior", "prior": cfg.acquisition.prior}
                withheld = self.withheld(version) if version else None
                if withheld is not None:
                    info = {"kind": "prior", "prior": cfg.acquisition.prior, "withheld": withheld}
                    self.campaign.say(f"  round {k}: scored by the prior: surrogate {version} has a cross-validated "
                                      f"R^2 of {withheld['cv_r2']}, not above min_cv_r2 = {withheld['min_cv_r2']}")
                self.campaign.paths.update_round(k, scorer=info)
        if info["kind"] == "prior":
            return PriorScorer(cfg.acquisition)
        measured = measured_values(self.campaign.paths.store, self.campaign.objectives, cfg.lab.durability_cycles)
        best = {o.name: max((v[o.name] for v in measured.values() if o.name in v), default=0.0)
                for o in self.campaign.objectives}
        return SurrogateScorer(self.campaign.paths.registry, info["version"], cfg.acquisition, cfg.lab, best)

    def withheld(self, version: str) -> dict | None:
        """Why surrogate ``version`` may not score a round (its cross-validated R^2 is too low), or None.

        A surrogate whose out-of-fold predictions explain less of the measured force than their mean does
        (R^2 <= 0, the default ``min_cv_r2``) ranks designs no better than chance, and on a few tested
        designs often gives most of them one value, which leaves the sampler and the promotion nothing to go
        on; the prior (the screening TO's own score) ranks them by physics until the surrogate has earned it.

        The R^2 is the freshest one of ``version``'s recipe: that of the latest retrain that compared a new
        model with it (refit on its own logs, scored on that retrain's folds, which hold every design tested
        so far), else that of its own card (scored on the designs it was trained with).
        """
        from surrogate.registry import Registry

        floor = self.campaign.cfg.surrogate.min_cv_r2
        if floor is None:
            return None
        registry = Registry(self.campaign.paths.registry)
        r2, source = ((registry.card(version).get("metrics") or {}).get("cv") or {}).get("r2"), version
        for later in reversed(registry.versions()):
            metrics = registry.card(later).get("metrics") or {}
            if later == version:
                break
            if metrics.get("compared_with") == version and (metrics.get("current_cv") or {}).get("r2") is not None:
                r2, source = metrics["current_cv"]["r2"], later
                break
        if r2 is not None and r2 > floor:
            return None
        return {"version": version, "cv_r2": None if r2 is None else round(float(r2), 4), "min_cv_r2": floor,
                "cv_r2_from": source}
