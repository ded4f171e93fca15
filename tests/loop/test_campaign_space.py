"""Campaign parts without TO: the search space round trip, the config's one-line errors, ranking and batches."""

from __future__ import annotations

import math

import numpy as np
import optuna
import pytest

from loop import cli
from loop.campaign.config import load_config
from loop.campaign.selection import pareto_ranks, rank, select_batch
from loop.campaign.space import Z_BOUND, SearchSpace, design_from_params, genome_from_trial, suggest_design
from loop.campaign.storage import make_sampler, open_storage
from loop.design.cppn import Genome, pattern
from loop.errors import LoopError
from tests.loop.campaign_helpers import write_campaign

optuna.logging.set_verbosity(optuna.logging.WARNING)
SPACE = SearchSpace(layers=(1, 3), units=(1, 5), cost_n=(1.0, 4.0), limits={"A-30": (0.1, 0.3)})


def _study(storage=None, sampler=None, name=None):
    return optuna.create_study(storage=storage, study_name=name, directions=["maximize"],
                               sampler=sampler or optuna.samplers.RandomSampler(seed=0))


def test_every_trial_reads_back_into_the_genome_it_evaluated(tmp_path):
    storage = open_storage(f"journal:{tmp_path / 'space.journal'}")
    study = _study(storage, name="space")
    seen = {}

    def objective(trial):
        d = suggest_design(trial, SPACE)
        seen[trial.number] = d
        return float(pattern(d.genome, (6, 8)).mean())

    study.optimize(objective, n_trials=12)
    # read back through a fresh storage object, as a resumed campaign or `campaign status` would
    again = optuna.load_study(study_name="space", storage=open_storage(f"journal:{tmp_path / 'space.journal'}"))
    layers = set()
    for t in again.get_trials():
        d = design_from_params(t.params)
        assert d == seen[t.number]  # genome, cost exponent and limits, float for float
        assert genome_from_trial(t) == seen[t.number].genome
        assert Genome.from_json(d.genome.to_json()) == d.genome
        assert 1.0 <= d.cost_n <= 4.0 and 0.1 <= d.limits["A-30"] <= 0.3
        layers.add(d.genome.n_layers)
        # fan-in scaling: W = z sigma_w / sqrt(n_in), |z| <= sqrt(3)
        n_in = 4
        for layer in d.genome.layers:
            assert np.abs(np.asarray(layer.weights)).max() <= Z_BOUND * SPACE.weight_std / math.sqrt(n_in) + 1e-12
            n_in = layer.units
    assert layers == {1, 2, 3}


def test_enqueued_params_give_the_same_genome_and_tpe_handles_the_conditional_space():
    study = _study(sampler=make_sampler("tpe", {"n_startup_trials": 3}, seed=1))
    study.optimize(lambda t: suggest_design(t, SPACE).genome.n_layers + t.params["coord_scale"], n_trials=8)
    first = study.trials[2]
    study.enqueue_trial(first.params, user_attrs={"retry_of": first.number})
    trial = study.ask()
    assert trial.user_attrs["retry_of"] == 2
    assert suggest_design(trial, SPACE).genome == genome_from_trial(first)
    nsga = _study(sampler=make_sampler("nsga2", {"population_size": 4}, seed=1))
    nsga.optimize(lambda t: float(suggest_design(t, SPACE).genome.n_layers), n_trials=6)
    assert len(nsga.trials) == 6


def test_params_of_another_space_are_refused():
    study = _study()
    study.optimize(lambda t: float(suggest_design(t, SearchSpace()).genome.n_layers), n_trials=1)
    params = dict(study.trials[0].params)
    with pytest.raises(LoopError, match="weight_std"):
        design_from_params({k: v for k, v in params.items() if k != "weight_std"})
    with pytest.raises(LoopError, match="fit no field"):
        design_from_params({**params, "l7.b0": 0.1})


def _prepend(line):
    return lambda text: line + "\n" + text


def _append(table):
    return lambda text: text + "\n" + table + "\n"


def _replace(old, new):
    return lambda text: text.replace(old, new, 1)


BAD = [
    (_prepend("colour = 'red'"), "unknown key(s) ['colour'] at the top level"),
    (_replace("rounds = 2", "rounds = 0"), "rounds must be a positive integer"),
    (_replace('gate = "off"', 'gate = "r2"'), "surrogate.gate"),
    (_replace('gate = "off"', 'min_cv_r2 = 0.0'), "surrogate.min_cv_r2 was replaced by the rank-correlation gate"),
    (_replace('update = "refit"', 'update = "correct"'), 'surrogate.update = "correct" corrects a pretrained model'),
    (_replace('init = "none"', 'init = "no/such/registry"'), "surrogate.init = 'no/such/registry'"),
    (_append("[acquisition]\nkind = 'pi'"), "acquisition.kind = 'pi'"),
    (_append("[acquisition]\nobjectives = ['cube']"), "acquisition.objectives name 'cube'"),
    (lambda t: _replace("[sampler]\n", "[sampler]\nkind = 'cmaes'\n")(t)
     + "\n[acquisition]\nobjectives = ['sphere', 'sphere@robust']\n", "sampler.kind = 'cmaes' is single-objective"),
    (_append("[selection]\ndiversity = 1"), "selection.diversity must be bool"),
    (_replace("units = [2, 3]", "units = [4, 2]"), "space.units"),
    (_append("[space.limits]\nA-99 = [0.1, 0.2]"), "space.limits names ['A-99']"),
    (_prepend("storage = 'redis'"), "storage = 'redis'"),
    (_prepend("mode = 'open_loop'"), "trials_per_round = 3, promote = 2"),
    (_replace("max_iter = 3\ncheckpoint_every", "max_iters = 3\ncheckpoint_every"), "unknown key(s) ['max_iters']"),
    (_replace('scene = "full.toml"', 'scene = "nowhere.toml"'), "fidelity.full.scene"),
    (_replace('scene = "full.toml"', 'scene = "full.toml"\nlevel = "3mm"'), "fidelity.full.level = '3mm'"),
    (_replace('scene = "full.toml"', 'scene = "full.toml"\nlevel = "2d"'), "choose a 3D level (4mm, 2mm or 1mm)"),
    (_replace('scene = "full.toml"', 'scene = "full.toml"\npressure = "fixed"'),
     "fidelity.full.pressure needs a level"),
    (_replace('scene = "screen.toml"', 'scene = "screen.toml"\nlevel = "4mm"\npressure = "fixed"'),
     "fidelity.screening.pressure = 'fixed' has no Darcy model, so cost 'lin'"),
]


@pytest.mark.parametrize("edit, message", BAD)
def test_bad_config_values_fail_in_one_line_naming_the_key(tmp_path, edit, message, monkeypatch, capsys):
    path = write_campaign(tmp_path)
    path.write_text(edit(path.read_text()))
    with pytest.raises(LoopError) as info:
        load_config(path)
    assert message in str(info.value) and "\n" not in str(info.value)
    monkeypatch.setattr(cli, "COMMAND_MODULES", ("loop.commands.campaign",))
    assert cli.main(["campaign", "run", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gripforge campaign: error:") and message in err[0]


def test_ranking_and_a_diverse_batch(tmp_path):
    assert pareto_ranks(np.array([[1, 1], [2, 0], [0, 2], [0, 0], [2, 2]])).tolist() == [1, 1, 1, 2, 0]
    assert rank([[1.0], [3.0], [2.0]]) == [1, 2, 0]
    maps = [np.zeros((4, 4, 8), int), np.zeros((4, 4, 8), int), np.ones((4, 4, 8), int)]
    maps[1][0, 0, 0] = 1  # nearly the same as the best
    dirs = []
    for i, m in enumerate(maps):
        d = tmp_path / f"d{i}"
        d.mkdir()
        np.savez(d / "design.npz", material_map=m)
        dirs.append(d)
    assert select_batch(dirs, [0, 1, 2], 2, diversity=True) == [0, 2]
    assert select_batch(dirs, [0, 1, 2], 2, diversity=False) == [0, 1]


@pytest.mark.parametrize("name", ["closed_loop", "open_loop", "bench_closed", "bench_open"])
def test_the_benchmark_configs_load(name):
    from tests.loop.campaign_helpers import ROOT

    cfg = load_config(ROOT / "experiments" / "campaigns" / f"{name}.toml")
    assert cfg.rounds * cfg.designs_per_round == 20 and cfg.two_levels
    assert cfg.open_loop == (name in ("open_loop", "bench_open"))
    assert cfg.surrogate.enabled != cfg.open_loop
