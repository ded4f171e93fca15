"""What the campaign's surrogate learns after each lab round (step 6), and the evidence the gate reads.

Where the surrogate starts (``[surrogate] init``, :mod:`loop.campaign.pretrained`): the named model is
copied into the campaign's registry as its first version (:meth:`Retraining.seed_init`) before round 1
is scored, so the campaign's registry holds every model it scored with.

After the lab round ``k`` (``[surrogate] update``):

* ``correct``: the registry's current model is kept and its predictions are corrected to the campaign's
  tested designs (:mod:`loop.campaign.adapter`, a closed-form fit: milliseconds plus one prediction of the
  tested designs);
* ``refit``: a model is trained on every pair so far (:func:`surrogate.workflow.retrain`): the campaign's
  grasp logs with each tested design's id replaced by the id of the screening run it was promoted from
  (``<campaign>/pairs/pairs.parquet``), so that it learns what the surrogate is asked, "which screening run
  becomes a good tested gripper", joined by the offline pairs of ``[surrogate] data`` (their logs, and their
  run folders linked into ``<campaign>/archive``); a retrain that trained on exactly these logs already (one
  that finished before a kill) is reused;
* ``none``: the model stays as it is (a frozen surrogate).

Every update records, in the round's ``surrogate`` entry of ``rounds.json``, the evidence the gate of the
next round reads (:mod:`loop.campaign.gate`): per tested design the measured force of the first objective,
the surrogate's out-of-fold prediction (a frozen model's own prediction: it never saw the campaign's
grasps; ``correct``: leave-one-out of the correction; ``refit``: the retrain's design-grouped out-of-fold
prediction of the newest recipe, promoted or not) and the prior of its screening run; their rank
correlations and the R^2; and the seconds the update took. A retrain that fails is recorded there
(``error``) and printed, and the campaign goes on with the last good model.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from loop.campaign.context import CampaignPart


class Retraining(CampaignPart):
    """The surrogate updates of a campaign."""

    # --- the start --------------------------------------------------------------------------
    def seed_init(self) -> str | None:
        """Copy the ``init`` model into the campaign's registry as its first version (once); its name."""
        from surrogate.registry import Registry

        sc = self.campaign.cfg.surrogate
        if not sc.enabled or sc.init is None:
            return None
        registry = Registry(self.campaign.paths.registry, create=True)
        if registry.versions():
            return registry.current()
        init = sc.init
        version = registry.import_version(Registry(init.registry), init.version, f"init = {init.given!r}")
        registry.promote(version, f"the campaign's init model ({init.given!r} {init.version})")
        self.campaign.say(f"  surrogate: {version} = init {init.given!r} {init.version} "
                          f"({init.card.get('kind')}, trained on {(init.card.get('data') or {}).get('designs')} "
                          "designs)")
        return version

    # --- after a lab round ------------------------------------------------------------------
    def retrain(self, k: int) -> dict:
        """Step 6 of round ``k`` (module docstring); the round's record."""
        sc = self.campaign.cfg.surrogate
        info: dict[str, Any]
        t0 = time.perf_counter()
        if not sc.enabled:
            info = {"skipped": "open loop: no surrogate"}
        elif sc.update == "refit":
            info = self.fit(k)
        else:
            info = {"update": sc.update, "version": self.current()}
        oof = info.pop("oof", None)
        if sc.enabled and "error" not in info and "skipped" not in info and info.get("version"):
            try:
                info.update(self.evidence(k, info["version"], oof))
            except Exception as exc:  # noqa: BLE001 - recorded and printed; the gate then keeps to the prior
                info["evidence_error"] = f"{type(exc).__name__}: {exc}"
        if "skipped" not in info:
            info["seconds"] = round(time.perf_counter() - t0, 3)
        self._say(k, info)
        return self.campaign.paths.update_round(k, surrogate=info, status="done")

    def _say(self, k: int, info: dict) -> None:
        say = self.campaign.say
        if "error" in info:
            say(f"  round {k}: surrogate not retrained: {info['error']}; the campaign goes on with "
                f"{self.current() or 'the prior'}")
            return
        if "skipped" in info:
            say(f"  round {k}: surrogate: {info['skipped']}")
            return
        what = {"correct": "corrected", "none": "frozen", "refit": "promoted" if info.get("promoted") else "kept"}
        rho = info.get("surrogate_spearman"), info.get("prior_spearman")
        ranks = "" if rho[0] is None and rho[1] is None else \
            f"; rank correlation on {info.get('designs')} tested: surrogate {_fmt(rho[0])}, prior {_fmt(rho[1])}"
        say(f"  round {k}: surrogate {info.get('version')} ({what[info.get('update', 'refit')]}, "
            f"{info['seconds']:.2f} s){ranks}")
        if info.get("evidence_error"):
            say(f"  round {k}: surrogate evidence not computed: {info['evidence_error']}")

    def current(self) -> str | None:
        """The registry's current version (None before any)."""
        from surrogate.registry import Registry

        if not (self.campaign.paths.registry / "current.json").is_file():
            return None
        return Registry(self.campaign.paths.registry).current()

    # --- the pairs ----------------------------------------------------------------------------
    def screening_runs(self) -> dict[str, Path]:
        """Tested design id -> the screening run folder it was promoted from (every round so far)."""
        out: dict[str, Path] = {}
        for rec in self.campaign.paths.read_rounds():
            batch = set(rec.get("batch") or [])
            for e in rec.get("promoted") or []:
                if e.get("design_id") in batch:
                    out[e["design_id"]] = self.campaign.paths.root / (e.get("screening_run_dir") or e["run_dir"])
        return out

    def write_pairs(self) -> Path:
        """The campaign's logs with each tested design relabelled by its screening run (``pairs/``)."""
        from loop.lab.store import LogStore, write_relabelled

        folder = self.campaign.paths.root / "pairs"
        folder.mkdir(parents=True, exist_ok=True)
        screening = {d: p.name for d, p in self.screening_runs().items()}
        write_relabelled(LogStore(self.campaign.paths.store).read(), screening, folder / "pairs.parquet")
        return folder

    # --- refit ----------------------------------------------------------------------------------
    def fit(self, k: int) -> dict:
        """A retrain on every pair so far (skipped with under three tested designs)."""
        import hashlib

        from surrogate.errors import SurrogateError
        from surrogate.registry import Registry
        from surrogate.workflow import retrain

        cfg = self.campaign.cfg
        paths = self.campaign.paths
        screening = self.screening_runs()
        if len(screening) < 3:  # design-grouped cross-validation trains on all designs but one fold's
            return {"skipped": f"{len(screening)} tested design(s); retraining needs three or more"}
        try:
            pairs = self.write_pairs()
        except (OSError, ValueError) as exc:
            return {"update": "refit", "error": f"the pairs log could not be written ({exc})"}
        sc = cfg.surrogate
        logs = [pairs, *(folder / "logs" / "pairs" for folder in sc.data)]  # offline pairs join the campaign's
        shas = {hashlib.sha256(p.read_bytes()).hexdigest() for folder in logs for p in sorted(folder.glob("*.parquet"))}
        reg = Registry(paths.registry, create=True)
        versions = reg.versions()
        if versions:  # trained on exactly these logs already (a retrain that finished before a kill)
            card = reg.card(versions[-1])
            if {f["sha256"] for f in (card.get("data") or {}).get("log_files", [])} == shas and \
                    (card.get("metrics") or {}).get("oof") is not None:
                return {"update": "refit", "version": versions[-1], "current": reg.current(), "reused": True,
                        "promoted": reg.current() == versions[-1], "oof": card["metrics"]["oof"]}
        if sc.response:
            from loop.lab.response import ensure_responses

            ensure_responses(sorted(set(screening.values())), cfg.lab.virtual, cfg.lab.vacuum_kPa)
        archive = self.joined_archive() if sc.data else paths.designs
        try:
            out = retrain(logs, archive, paths.registry, kind=sc.kind, params=sc.params,
                          n_folds=min(sc.folds, len(screening)), seed=cfg.seed + k, split="design",
                          metric=sc.metric, min_gain=sc.min_gain, response=sc.response, oof=True,
                          oof_before_cycle=cfg.lab.durability_cycles)
        except SurrogateError as exc:
            return {"update": "refit", "error": str(exc)}
        current = Registry(paths.registry).current()
        return {"update": "refit", "version": current, "trained": out["version"], "promoted": out["promoted"],
                "reason": out["reason"], "current": current, "report": paths.relative(out["report"]),
                "oof": out["oof"]}

    def joined_archive(self) -> Path:
        """``<campaign>/archive``: links to the campaign's run folders and to those of ``[surrogate] data``."""
        import os

        archive = self.campaign.paths.root / "archive"
        archive.mkdir(exist_ok=True)
        for folder in (Path(self.campaign.paths.designs), *(d / "designs" for d in self.campaign.cfg.surrogate.data)):
            for run in sorted(folder.iterdir()):
                link = archive / run.name
                if (run / "result.json").is_file() and not link.exists():  # the same name is the same run
                    link.symlink_to(os.path.relpath(run.resolve(), archive))
        return archive

    # --- the gate's evidence ----------------------------------------------------------------------
    def evidence(self, k: int, version: str, oof: dict | None) -> dict:
        """The tested designs' measured force, out-of-fold prediction and prior (module docstring)."""
        from loop.campaign.acquisition import SurrogateScorer, measured_values, prior_value
        from loop.campaign.adapter import fit_correction, leave_one_out
        from loop.campaign.evaluate import read_result
        from loop.campaign.gate import spearman

        cfg = self.campaign.cfg
        objectives = self.campaign.objectives
        screening = self.screening_runs()
        measured = measured_values(self.campaign.paths.store, objectives, cfg.lab.durability_cycles,
                                   list(screening))
        designs = [d for d in screening if objectives[0].name in measured.get(d, {})]
        out: dict[str, Any] = {"designs": len(designs)}
        if not designs:
            return out
        runs = [screening[d] for d in designs]
        scorer = SurrogateScorer(self.campaign.paths.registry, version, cfg.acquisition, cfg.lab)
        corrections, first = {}, None
        for o in objectives:
            have = [i for i, d in enumerate(designs) if o.name in measured[d]]
            y = np.array([measured[designs[i]][o.name] for i in have])
            mean, std = scorer.predict([runs[i] for i in have], o)
            if cfg.surrogate.update == "correct":
                corrections[o.name] = fit_correction(mean, std, y).as_dict()
                predicted = leave_one_out(mean, std, y)
            elif cfg.surrogate.update == "refit":
                predicted = np.array([(oof or {}).get(runs[i].name, {}).get(o.object, np.nan) for i in have])
            else:
                predicted = mean
            if first is None:
                first = (y, predicted)
        y, predicted = first
        prior = np.array([prior_value(read_result(p), cfg.acquisition.prior) for p in runs])
        finite = np.isfinite(predicted)
        r2 = None
        if finite.sum() >= 2 and np.var(y[finite]) > 0:
            r2 = float(1.0 - np.mean((y[finite] - predicted[finite]) ** 2) / np.var(y[finite]))
        out.update({
            "correction": corrections or None,
            "surrogate_spearman": _round(spearman(predicted[finite], y[finite])),
            "prior_spearman": _round(spearman(prior, y)), "r2": _round(r2),
            "evidence": {"objective": objectives[0].name, "designs": designs, "measured_N": _list(y),
                         "surrogate_oof_N": _list(predicted), "prior": _list(prior)}})
        return out


def _round(value: float | None) -> float | None:
    return None if value is None else round(float(value), 4)


def _list(values: np.ndarray) -> list[float | None]:
    return [None if not np.isfinite(v) else round(float(v), 6) for v in values]


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"
