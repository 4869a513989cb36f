"""Dataset statistics (datasets/stats.py): histogram bins."""

import numpy as np


def test_histograms_count_values_on_a_threshold_in_the_bin_that_ends_there():
    from nrc_data.datasets.stats import _histogram

    hist = _histogram(np.array([0.0, 0.0, 10.0, 10.5, 30.0, 30.0, 35.0]), np.arange(0, 50, 10))
    assert hist == [(0.0, 10.0, 3), (10.0, 20.0, 1), (20.0, 30.0, 2), (30.0, 40.0, 1)]
