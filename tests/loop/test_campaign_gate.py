"""The rank gate and the in-campaign correction: closed forms and synthetic cases with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from loop.campaign.adapter import Correction, fit_correction, leave_one_out
from loop.campaign.gate import MIN_DESIGNS, Belief, decide, spearman


def test_spearman_is_pearson_of_the_average_ranks_and_undefined_where_it_must_be():
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # ties: ranks (1, 2.5, 2.5, 4) against (1, 2, 3, 4): Pearson of those, by hand
    r = np.array([1, 2.5, 2.5, 4.0]) - 2.5
    s = np.array([1, 2, 3, 4.0]) - 2.5
    assert spearman([0, 5, 5, 9], [1, 2, 3, 4]) == pytest.approx(r @ s / np.sqrt((r @ r) * (s @ s)))
    assert spearman([1, 2], [1, 2]) is None  # too few
    assert spearman([1, 1, 1], [1, 2, 3]) is None  # constant
    assert spearman([1, np.nan, 3], [1, 2, 3]) is None


def test_the_gate_picks_the_prior_when_the_surrogate_ranks_the_tested_designs_worse():
    measured = [0.1, 2.0, 5.0, 0.5, 8.0, 3.0]
    prior = [1.0, 2.0, 4.0, 1.5, 6.0, 3.0]  # the prior orders them exactly
    surrogate = [6.0, 1.0, 2.0, 5.0, 0.5, 3.0]  # the surrogate nearly backwards
    d = decide(measured, surrogate, prior, None)
    assert not d.use_surrogate and d.prior_spearman == pytest.approx(1.0) and d.surrogate_spearman < 0
    assert decide(measured, prior, surrogate, None).use_surrogate  # roles swapped: the surrogate wins
    assert decide(measured, prior, prior, None).use_surrogate  # a tie goes to the surrogate ("not worse")


def test_a_belief_decides_alone_before_any_design_is_tested_and_data_outweighs_it_later():
    believed = Belief(surrogate=0.6, prior=0.3, weight=10.0)
    first = decide([], [], [], believed)
    assert first.use_surrogate and first.n_designs == 0 and first.surrogate_belief == pytest.approx(0.6)
    measured = list(range(20))
    backwards = [-v for v in measured]
    # 20 designs where the surrogate is exactly backwards and the prior exact: (10*0.6 - 20) / 30 < (10*0.3 + 20) / 30
    later = decide(measured, backwards, measured, believed)
    assert not later.use_surrogate
    assert later.surrogate_belief == pytest.approx((10 * 0.6 + 20 * -1.0) / 30)
    assert later.prior_belief == pytest.approx((10 * 0.3 + 20 * 1.0) / 30)


def test_without_a_belief_the_surrogate_waits_for_enough_tested_designs():
    few = decide([1.0, 2.0], [1.0, 2.0], [2.0, 1.0], None)
    assert not few.use_surrogate and f"needs {MIN_DESIGNS}" in few.reason


def test_a_card_gives_the_belief_for_the_campaigns_prior():
    card = {"version": "v1", "metrics": {"rank": {"surrogate_spearman": 0.5,
                                                  "prior_spearman": {"cost": -0.2, "closing": 0.4}}}}
    assert Belief.from_card(card, "closing", 7.0) == Belief(0.5, 0.4, 7.0, Belief.from_card(card, "closing", 7).source)
    assert Belief.from_card(card, "cost", 7.0).prior == -0.2
    assert Belief.from_card({"metrics": {}}, "cost", 7.0) is None


def test_the_correction_is_the_identity_without_data_and_recovers_a_linear_bias_with_it():
    assert fit_correction([], [], []) == Correction()
    rng = np.random.default_rng(0)
    mu = rng.uniform(0, 10, 5000)
    y = 1.5 + 0.5 * mu  # the rig gives half the force plus an offset
    corr = fit_correction(mu, np.ones_like(mu), y)
    # the pull to the identity weighs 3 pseudo-designs against 5,000: the fit is close to the truth
    assert corr.a == pytest.approx(1.5, abs=0.05) and corr.b == pytest.approx(0.5, abs=0.01)
    mean, std = corr.apply(np.array([2.0]), np.array([1.0]))
    assert mean[0] == pytest.approx(corr.a + corr.b * 2.0) and std[0] == pytest.approx(corr.c * corr.b)


def test_the_correction_solves_its_penalised_least_squares_exactly():
    mu, y = np.array([1.0, 2.0, 4.0]), np.array([2.0, 2.5, 5.0])
    n0 = 3.0
    corr = fit_correction(mu, np.ones(3), y, n0)
    m2 = np.mean(mu**2)

    def objective(a, b):
        return np.sum((y - a - b * mu) ** 2) + n0 * a**2 + n0 * m2 * (b - 1) ** 2

    best = objective(corr.a, corr.b)
    for da, db in ((1e-4, 0), (-1e-4, 0), (0, 1e-4), (0, -1e-4)):  # a minimum: every nudge costs more
        assert objective(corr.a + da, corr.b + db) > best


def test_the_correction_never_inverts_the_ranking_and_leave_one_out_excludes_each_design():
    many = np.linspace(0.0, 5.0, 60)
    y = 10.0 - 2.0 * many  # the model's order is exactly backwards, on enough designs to outweigh the pull
    corr = fit_correction(many, np.ones(60), y)
    assert corr.b == 0.0 and corr.a == pytest.approx(y.sum() / (60 + 3))
    mu = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    y2 = np.array([1.0, 2.0, 3.5, 3.9, 5.2])
    loo = leave_one_out(mu, np.ones(5), y2)
    for i in range(5):
        keep = np.arange(5) != i
        c = fit_correction(mu[keep], np.ones(4), y2[keep])
        assert loo[i] == pytest.approx(c.a + c.b * mu[i])
