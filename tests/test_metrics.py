"""Metrics against scikit-learn and on edge cases."""

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from nrc_model.metrics import adjusted_rand_index, depth_order_accuracy, foreground_ari


@pytest.mark.parametrize("seed", range(8))
def test_ari_matches_scikit_learn_on_random_labelings(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 3000))
    a = rng.integers(0, rng.integers(1, 20), n)
    b = np.where(rng.random(n) < 0.6, a, rng.integers(0, rng.integers(1, 20), n))
    assert adjusted_rand_index(a, b) == pytest.approx(adjusted_rand_score(a, b), abs=1e-12)


@pytest.mark.parametrize("a,b", [
    ([0, 0, 0, 0], [5, 5, 5, 5]),          # one cluster each
    ([0, 0, 0, 0], [0, 1, 2, 3]),          # one object against every pixel its own
    ([0, 1, 2, 3], [3, 2, 1, 0]),          # every pixel its own in both
    ([1, 1, 2, 2], [1, 2, 1, 2]),          # worse than chance
    ([7], [3]),                             # a single pixel
])
def test_ari_edge_cases_match_scikit_learn(a, b):
    assert adjusted_rand_index(np.array(a), np.array(b)) == pytest.approx(adjusted_rand_score(a, b))


def test_ari_is_invariant_to_label_names_and_shape():
    a = np.array([[3, 3, 8], [8, 1, 1]])
    assert adjusted_rand_index(a, a * 10 + 7) == 1.0
    with pytest.raises(ValueError):
        adjusted_rand_index(np.zeros(3), np.zeros(4))


def test_fg_ari_uses_only_foreground_and_is_nan_without_it():
    inst = np.array([1, 1, 2, 2, 9, 9])
    pred = np.array([0, 0, 1, 1, 0, 1])
    fg = np.array([True, True, True, True, False, False])
    assert foreground_ari(inst, pred, fg) == 1.0
    assert np.isnan(foreground_ari(inst, pred, np.zeros(6, bool)))


def test_depth_order_accuracy_counts_ties_half():
    # pairs: right, wrong, right, tie
    assert depth_order_accuracy([True, False, True, True], [1.0, 1.0, 2.0, 3.0], [2.0, 2.0, 3.0, 3.0]) == 2.5 / 4
    assert np.isnan(depth_order_accuracy([], [], []))
