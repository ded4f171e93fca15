"""Interval calibration: the conformal scale makes intervals cover what they claim, on rows it never saw."""

from __future__ import annotations

from statistics import NormalDist

import numpy as np
import pytest

from surrogate.calibration import MIN_ROWS, calibrate_out_of_fold, conformal_scale
from surrogate.errors import SurrogateError
from surrogate.metrics import coverage


def test_the_scale_is_the_order_statistic_over_the_gaussian_quantile():
    # residuals 1, 2, ..., 99 with sigma 1: k = ceil(0.9 * 100) = 90, so s = 90 / z_0.95
    r = np.arange(1.0, 100.0)
    s = conformal_scale(r, np.zeros_like(r), np.ones_like(r), 0.9)
    assert s == pytest.approx(90.0 / NormalDist().inv_cdf(0.95), rel=1e-12)
    assert conformal_scale(r[: MIN_ROWS - 1], np.zeros(MIN_ROWS - 1), np.ones(MIN_ROWS - 1)) == 1.0
    with pytest.raises(SurrogateError, match="calibration level"):
        conformal_scale(r, r, r, 1.0)


def test_intervals_twice_too_wide_are_brought_to_their_level_on_held_out_rows():
    # forces N(mu, 1) predicted with sigma = 2 (the 90 % interval covers 99.9 %) or 0.5 (it covers 59 %)
    rng = np.random.default_rng(0)
    n = 4000
    mu = rng.uniform(0.0, 5.0, n)
    y = mu + rng.normal(size=n)
    splits = [(np.setdiff1d(np.arange(n), t), t) for t in np.array_split(rng.permutation(n), 5)]
    for wrong in (2.0, 0.5):
        std = np.full(n, wrong)
        calibrated, scales, scale = calibrate_out_of_fold(y, mu, std, splits)
        assert abs(coverage(y, mu, std, 0.9) - 0.9) > 0.09
        assert coverage(y, mu, calibrated, 0.9) == pytest.approx(0.9, abs=0.02)
        assert scale == pytest.approx(1.0 / wrong, rel=0.06) and len(scales) == 5
        # each split's scale came from the other splits' rows only
        for (_, test), s in zip(splits, scales, strict=True):
            others = np.setdiff1d(np.arange(n), test)
            assert s == conformal_scale(y[others], mu[others], std[others])


def test_rows_in_no_test_set_are_left_out():
    y = np.linspace(0.0, 1.0, 60)
    mean = np.where(np.arange(60) < 30, y + 0.1, np.nan)
    calibrated, scales, scale = calibrate_out_of_fold(y, mean, np.full(60, 0.05), [(np.arange(30, 60),
                                                                                   np.arange(30))])
    assert scales == [1.0]  # no other split: nothing to learn the scale from
    assert scale == pytest.approx(0.1 / 0.05 / NormalDist().inv_cdf(0.95))
    np.testing.assert_array_equal(calibrated[:30], 0.05)


def test_a_refit_forgets_the_scale_of_the_previous_fit():
    from surrogate.baselines import PaperLinear
    from surrogate.synthetic import synthetic_dataset

    ds = synthetic_dataset(12, law="easy", resolution=(4, 4, 8), seed=1)
    model = PaperLinear().fit(ds)
    _, std = model.predict(ds)
    model.calibrate_intervals(3.0)
    np.testing.assert_allclose(model.predict(ds)[1], 3.0 * std)
    np.testing.assert_array_equal(model.fit(ds).predict(ds)[1], std)
