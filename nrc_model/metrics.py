"""Segmentation and depth-ordering metrics.

ARI follows scikit-learn's ``adjusted_rand_score`` exactly, special cases included: when both
labelings put every pixel in one cluster (or each pixel in its own), the agreement is perfect
and ARI is 1.0. FG-ARI is ARI over foreground pixels only (not Wall, Floor, Ceiling); a frame
with no foreground pixel has no FG-ARI (NaN), and means skip it.
"""

from __future__ import annotations

import numpy as np

BACKGROUND_CLASSES = ("Wall", "Floor", "Ceiling")


def _comb2(n: np.ndarray) -> float:
    n = n.astype(np.float64)
    return float((n * (n - 1) / 2).sum())


def adjusted_rand_index(true: np.ndarray, pred: np.ndarray) -> float:
    """ARI of two labelings of the same pixels (any integer labels, any shape)."""
    true, pred = np.asarray(true).ravel(), np.asarray(pred).ravel()
    if true.shape != pred.shape:
        raise ValueError(f"labelings differ in size: {true.size} and {pred.size}")
    n = true.size
    _, t = np.unique(true, return_inverse=True)
    _, p = np.unique(pred, return_inverse=True)
    if n == 0 or (t.max(initial=0) == 0 and p.max(initial=0) == 0):
        return 1.0  # one cluster each (or nothing): perfect agreement, as scikit-learn says
    table = np.bincount(t * (p.max() + 1) + p, minlength=(t.max() + 1) * (p.max() + 1))
    sum_cells = _comb2(table)
    sum_rows = _comb2(np.bincount(t))
    sum_cols = _comb2(np.bincount(p))
    total = n * (n - 1) / 2
    expected = sum_rows * sum_cols / total
    maximum = (sum_rows + sum_cols) / 2
    if maximum == expected:  # e.g. every pixel its own cluster in both labelings
        return 1.0
    return (sum_cells - expected) / (maximum - expected)


def foreground_ari(instances: np.ndarray, pred: np.ndarray, foreground: np.ndarray) -> float:
    """ARI over the pixels where ``foreground`` (bool) holds; NaN when there are none."""
    if not foreground.any():
        return float("nan")
    return adjusted_rand_index(instances[foreground], pred[foreground])


def depth_order_accuracy(gt_a_nearer, pred_a, pred_b) -> float:
    """Fraction of object pairs (a, b) whose predicted depths order them as the truth does
    (``gt_a_nearer``); a tie in the prediction (both objects' best segment is the same) counts
    half, as a coin toss would."""
    gt = np.asarray(gt_a_nearer, bool)
    pa, pb = np.asarray(pred_a, float), np.asarray(pred_b, float)
    if gt.size == 0:
        return float("nan")
    score = np.where(pa == pb, 0.5, ((pa < pb) == gt).astype(float))
    return float(score.mean())
