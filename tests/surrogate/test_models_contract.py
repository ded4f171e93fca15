"""One contract every surrogate model passes: linear fit, boosted trees, torch ensemble.

The contract (scikit-learn's, plus ours): parameters stored unchanged and
left unchanged by ``fit``; fitted attributes end in ``_``; ``predict`` gives a
finite mean and a positive std per row; the same seed gives the same
predictions; on an easy synthetic law the model beats the mean predictor on
designs it never saw; on a force that is an exact function of the inputs it
reaches near-zero error; the registry round trip predicts identically.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from sklearn.base import clone

from surrogate.baselines import GradientBoostingSurrogate, PaperLinear
from surrogate.errors import SurrogateError
from surrogate.metrics import r2, rmse
from surrogate.models import DeepEnsemble
from surrogate.registry import Registry
from surrogate.splits import design_folds
from surrogate.synthetic import synthetic_dataset

RES = (8, 8, 16)


def _split(law: str, noise: float):
    ds = synthetic_dataset(48, law=law, noise_N=noise, resolution=RES, seed=5)
    train, test = design_folds(ds, 4, 0)[0]
    return ds.subset(train), ds.subset(test)


@pytest.fixture(scope="module")
def easy():
    """F = 1 + 4 SE + 0.5 |D| + object offset + N(0, 0.1^2); 36 training and 12 held-out designs."""
    return _split("easy", 0.1)


@pytest.fixture(scope="module")
def exact():
    """F = 1 + 4 SE + 0.5 |D| exactly (no noise)."""
    return _split("exact_linear", 0.0)


class ModelContract:
    """Subclasses give ``make_model`` and the near-zero tolerance ``exact_tol`` (in-sample RMSE / sd(F))."""

    exact_tol: float = 0.0

    @classmethod
    def make_model(cls, exact: bool = False):  # pragma: no cover - overridden
        raise NotImplementedError

    @pytest.fixture(scope="class")
    @classmethod
    def fitted(cls, easy):
        model = cls.make_model()
        params = model.get_params(deep=False)
        attrs = set(vars(model))
        model.fit(easy[0])
        return model, params, attrs

    def test_params_are_stored_unchanged_and_fit_leaves_them(self, fitted):
        model, params, _ = fitted
        after = model.get_params(deep=False)
        assert after.keys() == params.keys()
        for k, v in params.items():
            assert after[k] is v or after[k] == v, k
        assert clone(model).get_params(deep=False) == after

    def test_fitted_attributes_end_in_underscore(self, fitted):
        model, params, before = fitted
        assert before == set(params)  # __init__ sets the parameters and nothing else
        new = set(vars(model)) - before
        assert new and all(a.endswith("_") and not a.startswith("_") for a in new), new

    def test_predict_gives_one_mean_and_positive_std_per_row(self, fitted, easy):
        model, _, _ = fitted
        mean, std = model.predict(easy[1])
        assert mean.shape == std.shape == (len(easy[1]),)
        assert np.all(np.isfinite(mean)) and np.all(std > 0) and np.all(np.isfinite(std))

    def test_same_seed_same_predictions(self, fitted, easy):
        model, _, _ = fitted
        again = clone(model).fit(easy[0])
        for a, b in zip(model.predict(easy[1]), again.predict(easy[1]), strict=True):
            np.testing.assert_array_equal(a, b)

    def test_beats_the_mean_predictor_on_held_out_designs(self, fitted, easy):
        model, _, _ = fitted
        train, test = easy
        assert not set(train.design_ids) & set(test.design_ids)
        mean, _ = model.predict(test)
        assert rmse(test.y, mean) < 0.7 * rmse(test.y, np.full(len(test), train.y.mean()))

    def test_exact_function_reaches_near_zero_error(self, exact):
        train, _ = exact
        model = self.make_model(exact=True).fit(train)
        mean, _ = model.predict(train)
        assert rmse(train.y, mean) <= self.exact_tol * train.y.std()

    def test_registry_round_trip_predicts_identically(self, fitted, easy, tmp_path):
        model, _, _ = fitted
        reg = Registry(tmp_path / "reg", create=True)
        version = reg.save(model, easy[0], metrics={"note": "contract"})
        loaded, card = reg.load(version)
        assert type(loaded) is type(model) and card["kind"] == model.kind
        assert loaded.get_params() == model.get_params()
        for a, b in zip(model.predict(easy[1]), loaded.predict(easy[1]), strict=True):
            np.testing.assert_array_equal(a, b)

    def test_an_interval_scale_multiplies_the_std_and_survives_the_registry(self, fitted, easy, tmp_path):
        model, _, _ = fitted
        mean, std = model.predict(easy[1])
        calibrated = copy.deepcopy(model).calibrate_intervals(0.5)
        cal_mean, cal_std = calibrated.predict(easy[1])
        np.testing.assert_array_equal(cal_mean, mean)
        np.testing.assert_allclose(cal_std, 0.5 * std, rtol=1e-15)
        reg = Registry(tmp_path / "reg", create=True)
        loaded, card = reg.load(reg.save(calibrated, easy[0]))
        assert card["interval_scale"] == 0.5
        np.testing.assert_array_equal(loaded.predict(easy[1])[1], cal_std)
        for bad in (0.0, -1.0, float("nan"), True, "2"):
            with pytest.raises(SurrogateError, match="interval scale"):
                copy.deepcopy(model).calibrate_intervals(bad)

    def test_unfitted_and_mismatched_data_are_refused(self, fitted):
        model, _, _ = fitted
        other = synthetic_dataset(6, law="easy", resolution=(4, 4, 8))
        with pytest.raises(SurrogateError, match="not fitted"):
            self.make_model().predict(other)
        with pytest.raises(SurrogateError, match="differ from the model's"):
            model.predict(other)
        with pytest.raises(SurrogateError, match="GraspDataset"):
            self.make_model().fit(np.zeros((4, 3)))


class TestPaperLinear(ModelContract):
    exact_tol = 1e-8

    @classmethod
    def make_model(cls, exact: bool = False):
        return PaperLinear()

    def test_fits_at_the_centre_pose_only(self, easy):
        model = PaperLinear().fit(easy[0])
        assert model.n_train_ == int(easy[0].centre_mask().sum()) < len(easy[0])
        np.testing.assert_allclose(model.coef_, [4.0, -0.5], atol=0.6)  # D is negative in the logs: -0.5 * D


class TestGradientBoosting(ModelContract):
    exact_tol = 0.02

    @classmethod
    def make_model(cls, exact: bool = False):
        return GradientBoostingSurrogate(n_estimators=150, random_state=3)

    def test_exported_trees_match_scikit_learn(self, easy):
        from sklearn.ensemble import GradientBoostingRegressor

        from surrogate._trees import export_forest, predict_forest

        X, y = easy[0].tabular(), easy[0].y
        gbr = GradientBoostingRegressor(n_estimators=40, max_depth=3, random_state=0).fit(X, y)
        forest = export_forest(gbr, X)
        np.testing.assert_allclose(predict_forest(forest, easy[1].tabular()), gbr.predict(easy[1].tabular()),
                                   rtol=1e-12, atol=1e-12)


class TestDeepEnsemble(ModelContract):
    exact_tol = 0.15

    @classmethod
    def make_model(cls, exact: bool = False):
        return DeepEnsemble(n_members=2, channels=4, hidden=32, max_epochs=80, patience=15, lr=3e-3,
                            stop_on="mse" if exact else "nll", seed=11)

    def test_fit_leaves_torch_settings_and_rng_alone(self, easy):
        threads, det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
        torch.manual_seed(123)
        expected = torch.rand(3)
        torch.manual_seed(123)
        DeepEnsemble(n_members=1, channels=2, hidden=8, max_epochs=2).fit(easy[0])
        np.testing.assert_array_equal(torch.rand(3).numpy(), expected.numpy())
        assert torch.get_num_threads() == threads and torch.are_deterministic_algorithms_enabled() == det

    def test_members_disagree_and_the_seed_matters(self, fitted, easy):
        model, _, _ = fitted
        means, _ = model._member_predictions(easy[1])
        assert np.std(means, axis=0).mean() > 0
        other = clone(model).set_params(seed=12).fit(easy[0])
        assert not np.array_equal(other.predict(easy[1])[0], model.predict(easy[1])[0])
        assert all(m["best_epoch"] >= 1 for m in model.history_)


class TestHurdleEnsemble(ModelContract):
    """The ensemble with the hurdle likelihood (hold or not, then a log-normal force) passes the same contract."""

    exact_tol = 0.15

    @classmethod
    def make_model(cls, exact: bool = False):
        return DeepEnsemble(n_members=2, channels=4, hidden=32, max_epochs=80, patience=15, lr=3e-3,
                            stop_on="mse" if exact else "nll", likelihood="hurdle", seed=11)

    def test_on_forces_that_are_mostly_zero_it_beats_the_gaussian_ensemble(self):
        """Hurdle law: 45 % of the grasps hold nothing; whether a design holds only its voxels and D tell."""
        ds = synthetic_dataset(60, law="hurdle", noise_N=0.01, resolution=RES, seed=5)
        train, test = (ds.subset(rows) for rows in design_folds(ds, 4, 0)[0])
        scores = {}
        for likelihood in ("gaussian", "hurdle"):
            model = DeepEnsemble(n_members=2, channels=4, hidden=32, max_epochs=80, patience=15, lr=3e-3,
                                 likelihood=likelihood, seed=11).fit(train)
            mean, std = model.predict(test)
            scores[likelihood] = r2(test.y, mean)
            assert np.all(np.isfinite(mean)) and np.all(std > 0)
        assert scores["hurdle"] > 0.85 and scores["hurdle"] > scores["gaussian"] + 0.05, scores

    def test_bad_likelihood_and_threshold_name_the_parameter(self, easy):
        with pytest.raises(SurrogateError, match="likelihood"):
            DeepEnsemble(likelihood="poisson").fit(easy[0])
        with pytest.raises(SurrogateError, match="hold_threshold_N"):
            DeepEnsemble(likelihood="hurdle", hold_threshold_N=-1.0).fit(easy[0])
