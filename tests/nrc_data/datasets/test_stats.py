"""Dataset statistics (datasets/stats.py): histogram bins."""

import numpy as np


def test_histograms_count_values_on_a_threshold_in_the_bin_that_ends_there():
    from nrc_data.datasets.stats import _histogram

    hist = _histogram(np.array([0.0, 0.0, 10.0, 10.5, 30.0, 30.0, 35.0]), np.arange(0, 50, 10))
    assert hist == [(0.0, 10.0, 3), (10.0, 20.0, 1), (20.0, 30.0, 2), (30.0, 40.0, 1)]


def test_baseline_bins_follow_the_datasets_units():
    from nrc_data.datasets.stats import baseline_edges

    np.testing.assert_allclose(baseline_edges(1.2), np.arange(0, 2.01, 0.25))  # metres: a planner's step is 0.25 m
    np.testing.assert_allclose(baseline_edges(1770.27), np.arange(9) * 250.0)  # millimetres: 8 steps past it
    np.testing.assert_allclose(baseline_edges(0.05), np.arange(9) * 0.01)  # a small object capture
    np.testing.assert_allclose(baseline_edges(8.0), np.arange(9) * 1.0)  # a step that ends on it exactly
    np.testing.assert_allclose(baseline_edges(0.0), np.arange(0, 2.01, 0.25))  # pure rotations only
