"""Retraining the campaign's surrogate on every grasp log so far, after each lab round (step 6).

A retrain that trained on exactly the current logs already (one that finished before a kill) is reused; a
retrain that fails is recorded in the round's record and printed, and the campaign goes on with the current
model.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from loop.campaign.context import CampaignPart


class Retraining(CampaignPart):
    """The surrogate retrains of a campaign."""

    def retrain(self, k: int) -> dict:
        """Retrain the surrogate on every log so far (skipped in the open loop, or with under three designs)."""
        cfg = self.campaign.cfg
        info: dict[str, Any]
        if not cfg.surrogate.enabled:
            info = {"skipped": "open loop: no surrogate"}
        else:
            info = self.fit(k)
        if "version" in info:
            word = "promoted" if info.get("promoted") else "kept"
            self.campaign.say(f"  round {k}: surrogate {info['version']} ({word}); current {info.get('current')}")
        elif "error" in info:
            self.campaign.say(f"  round {k}: surrogate not retrained: {info['error']}")
        return self.campaign.paths.update_round(k, surrogate=info, status="done")

    def fit(self, k: int) -> dict:
        import hashlib

        from loop.lab.store import LogStore
        from surrogate.errors import SurrogateError
        from surrogate.registry import Registry
        from surrogate.workflow import retrain

        cfg = self.campaign.cfg
        store = LogStore(self.campaign.paths.store)
        parts = store.parts()
        designs = {r["design_id"] for r in store.read().select(["design_id"]).to_pylist()}
        if len(designs) < 3:  # design-grouped cross-validation trains on all designs but one fold's
            return {"skipped": f"{len(designs)} tested design(s); retraining needs three or more"}
        shas = {hashlib.sha256(p.read_bytes()).hexdigest() for p in parts}
        reg = Registry(self.campaign.paths.registry, create=True)
        versions = reg.versions()
        if versions:  # trained on exactly these logs already (a retrain that finished before a kill)
            card = reg.card(versions[-1])
            if {f["sha256"] for f in (card.get("data") or {}).get("log_files", [])} == shas:
                return {"version": versions[-1], "current": reg.current(), "reused": True,
                        "promoted": reg.current() == versions[-1]}
        sc = cfg.surrogate
        if sc.response:
            from loop.lab.response import ensure_responses

            ensure_responses([Path(self.campaign.paths.designs) / d for d in sorted(designs)], cfg.lab.virtual,
                             cfg.lab.vacuum_kPa)
        paths = self.campaign.paths
        try:
            out = retrain([paths.store], paths.designs, paths.registry, kind=sc.kind,
                          params=sc.params, n_folds=min(sc.folds, len(designs)), seed=cfg.seed + k, split="design",
                          metric=sc.metric, min_gain=sc.min_gain, response=sc.response)
        except SurrogateError as exc:
            return {"error": str(exc)}
        return {"version": out["version"], "promoted": out["promoted"], "reason": out["reason"],
                "current": Registry(paths.registry).current(), "report": paths.relative(out["report"])}
