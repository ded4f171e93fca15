"""Promotion and the lab batch: the round's best trials re-optimised at the full level, then a diverse batch.

Steps 4 and 5 of :mod:`loop.campaign.runner`: the best ``promote`` trials (Pareto rank, then the first
objective) are optimised again at the full level and scored (a surrogate trained on screening/full pairs gives
each the score of its screening run: :func:`loop.campaign.acquisition.score_promoted`), each becoming a trial of
``<name>/full``; every entry records the screening run it came from (``screening_run_dir``, the input of the
pair); then
``designs_per_round`` promoted designs not tested before are chosen by greedy max-min distance
(:mod:`loop.campaign.selection`).
"""

from __future__ import annotations

from typing import Any

from loop.campaign.context import CampaignPart
from loop.campaign.trials import finished_asked, trial_states


class Promotion(CampaignPart):
    """Promotion and batch selection of a campaign's rounds."""

    def promote(self, k: int, study: Any, scorer: Any) -> dict:
        """Optimise the round's best trials at the full level (or reuse their folders on one level)."""
        import optuna

        from loop.campaign.acquisition import score_promoted
        from loop.campaign.evaluate import design_id, run_design
        from loop.campaign.selection import rank
        from loop.campaign.space import design_from_params
        from loop.campaign.storage import full_study_name, open_study

        cfg = self.campaign.cfg
        trials = finished_asked(study)
        top = [trials[i] for i in rank([t.values for t in trials])[:cfg.promote]]
        full_study = open_study(self.campaign.storage, full_study_name(cfg.name), len(self.campaign.objectives)) \
            if cfg.two_levels else None
        have = set() if full_study is None else {t.user_attrs.get("source")
                                                 for t in full_study.get_trials(deepcopy=False)}
        entries = []
        for t in top:
            source = f"r{k:02d}#{t.number}"
            entry = {"trial": t.number, "screening_values": list(t.values), "layers": t.user_attrs.get("layers"),
                     "screening_run_dir": t.user_attrs.get("run_dir")}
            if t.user_attrs.get("fidelity") == "full" or not cfg.two_levels:
                entry.update(design_id=t.user_attrs["design_id"], run_dir=t.user_attrs["run_dir"],
                             status=t.user_attrs["to"]["status"], values=list(t.values),
                             scores=t.user_attrs.get("scores"))
                entries.append(entry)
                continue
            did = design_id(cfg.full, t.params)
            run_dir = self.campaign.paths.run_dir(did)
            origin = {"campaign": cfg.name, "round": k, "study": full_study_name(cfg.name), "source": source}
            outcome = run_design(cfg.full, design_from_params(t.params), run_dir, origin)
            entry.update(design_id=did, run_dir=self.campaign.paths.relative(run_dir), status=outcome.status,
                         reason=outcome.reason)
            attrs = {"origin": "promoted", "round": k, "source": source, "fidelity": "full", "design_id": did,
                     "run_dir": self.campaign.paths.relative(run_dir), "genome": t.user_attrs.get("genome"),
                     "layers": t.user_attrs.get("layers"),
                     "to": {"status": outcome.status, "reason": outcome.reason, **outcome.metrics}}
            if outcome.ok:
                sc = score_promoted(scorer, self.campaign.paths.root / t.user_attrs["run_dir"], run_dir)
                entry.update(values=list(sc.values), scores=sc.as_dict(self.campaign.objectives))
                attrs["scores"] = entry["scores"]
                trial = optuna.trial.create_trial(params=t.params, distributions=t.distributions,
                                                  values=list(sc.values), user_attrs=attrs)
            else:
                trial = optuna.trial.create_trial(state=trial_states().FAIL, params=t.params,
                                                  distributions=t.distributions,
                                                  user_attrs={**attrs, "fail_reason": f"TO failed: {outcome.reason}",
                                                              "final": True})
            if source not in have:
                full_study.add_trial(trial)
            word = "reused" if outcome.reused else f"{outcome.status} in {outcome.seconds:.1f} s"
            self.campaign.say(f"  promoted trial {t.number} -> {did} at the full level: {word}")
            entries.append(entry)
        return self.campaign.paths.update_round(k, promoted=entries, status="promoted")

    def tested(self) -> set[str]:
        out: set[str] = set()
        for rec in self.campaign.paths.read_rounds():
            out.update(rec.get("batch") or [])
        return out

    def select(self, k: int, rec: dict) -> dict:
        """Choose the round's lab batch among its promoted designs."""
        from loop.campaign.selection import rank, select_batch

        tested = self.tested() - set(rec.get("batch") or [])
        cands = [e for e in rec["promoted"] if e["status"] != "failed" and e.get("values") is not None
                 and e["design_id"] not in tested]
        order = rank([e["values"] for e in cands])
        cfg = self.campaign.cfg
        idx = select_batch([self.campaign.paths.root / e["run_dir"] for e in cands], order, cfg.designs_per_round,
                           cfg.diversity)
        batch = [cands[i]["design_id"] for i in idx]
        self.campaign.say(f"  round {k}: lab batch {batch}")
        return self.campaign.paths.update_round(k, batch=batch, status="selected")
