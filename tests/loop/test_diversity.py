"""Diversity: pairwise distances with known values, and the set mean."""

from __future__ import annotations

import numpy as np
import pytest

from loop.design.diversity import hamming, jaccard, rms, set_diversity
from loop.errors import LoopError


def test_distances_of_hand_made_maps():
    a = np.array([0, 1, 1, 2, 3, 0])
    b = np.array([0, 1, 2, 2, 0, 3])
    assert hamming(a, b) == pytest.approx(3 / 6)
    # solid union: 5 elements, one of them solid in both but of another material (counted twice)
    assert jaccard(a, b) == pytest.approx(1 - 2 / 6)
    assert jaccard(a, a) == 0.0 and jaccard(np.zeros(4), np.zeros(4)) == 0.0
    assert jaccard(np.array([1, 0]), np.array([0, 2])) == 1.0
    assert rms(np.zeros(4), np.array([1.0, 1.0, 0.0, 0.0])) == pytest.approx(np.sqrt(0.5))


def test_set_diversity_is_the_mean_over_pairs():
    maps = [np.array([0, 1]), np.array([0, 1]), np.array([1, 1])]
    div = set_diversity(maps, [m.astype(float) for m in maps])
    assert div.n_designs == 3
    assert div.hamming == pytest.approx((0 + 0.5 + 0.5) / 3)
    assert div.jaccard == pytest.approx((0 + 0.5 + 0.5) / 3)
    assert div.r1_rms == pytest.approx((0 + 2 * np.sqrt(0.5)) / 3)
    assert set_diversity([maps[0]]).hamming is None and set_diversity(maps).r1_rms is None
    with pytest.raises(LoopError, match="different shapes"):
        hamming(np.zeros(3), np.zeros(4))
