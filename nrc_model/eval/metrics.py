"""Agreement between a predicted labeling and the truth, and depth-ordering accuracy.

ARI follows scikit-learn's ``adjusted_rand_score`` exactly, special cases included: when both
labelings put every pixel in one cluster (or each pixel in its own), the agreement is perfect
and ARI is 1.0. FG-ARI is ARI over foreground pixels only (``masked_ari``); a frame with no
foreground pixel has no FG-ARI (NaN), and means skip it.

NMI and purity are computed from a contingency table (pixel counts by predicted label and
class), so that a whole evaluation can be pooled frame by frame (``Contingency``) without
keeping its pixels. NMI is scikit-learn's ``normalized_mutual_info_score`` with its default
arithmetic normalisation, special cases included.
"""

from __future__ import annotations

import numpy as np


def contingency_table(true: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """(P, T) int64 pixel counts by predicted label (rows) and true label (columns), over the
    labels that occur; labelings of the same pixels, any integer labels, any shape."""
    true, pred = np.asarray(true).ravel(), np.asarray(pred).ravel()
    if true.shape != pred.shape:
        raise ValueError(f"labelings differ in size: {true.size} and {pred.size}")
    _, t = np.unique(true, return_inverse=True)
    _, p = np.unique(pred, return_inverse=True)
    rows, cols = int(p.max(initial=-1)) + 1, int(t.max(initial=-1)) + 1
    return np.bincount(p.ravel() * cols + t.ravel(), minlength=rows * cols).reshape(rows, cols)


def _comb2(n: np.ndarray) -> float:
    n = n.astype(np.float64)
    return float((n * (n - 1) / 2).sum())


def adjusted_rand_index(true: np.ndarray, pred: np.ndarray) -> float:
    """ARI of two labelings of the same pixels (any integer labels, any shape)."""
    table = contingency_table(true, pred)
    n = int(table.sum())
    if n == 0 or table.shape == (1, 1):
        return 1.0  # one cluster each (or nothing): perfect agreement, as scikit-learn says
    sum_cells = _comb2(table)
    sum_rows = _comb2(table.sum(1))
    sum_cols = _comb2(table.sum(0))
    total = n * (n - 1) / 2
    expected = sum_rows * sum_cols / total
    maximum = (sum_rows + sum_cols) / 2
    if maximum == expected:  # e.g. every pixel its own cluster in both labelings
        return 1.0
    return (sum_cells - expected) / (maximum - expected)


def masked_ari(true: np.ndarray, pred: np.ndarray, mask: np.ndarray) -> float:
    """ARI over the pixels where ``mask`` (bool) holds (the scored, or the foreground ones);
    NaN when there are none."""
    if not mask.any():
        return float("nan")
    return adjusted_rand_index(true[mask], pred[mask])


def best_iou(region: np.ndarray, labels: np.ndarray) -> float:
    """The largest IoU (Jaccard index) of any one label's pixels with ``region`` (H, W) bool: how
    well the labeling's best segment covers it; NaN for an empty region."""
    if not region.any():
        return float("nan")
    _, label = np.unique(labels, return_inverse=True)  # each pixel's label, numbered 0..P-1
    label = label.ravel()
    pixels = np.bincount(label)  # (P,) each label's pixels
    inside = np.bincount(label[region.ravel()], minlength=len(pixels))  # (P,) those in the region
    return float((inside / (pixels + inside.sum() - inside)).max())


def _entropy(counts: np.ndarray) -> float:
    p = counts[counts > 0] / counts.sum()
    return float(-(p * np.log(p)).sum())


def normalized_mutual_info(table: np.ndarray) -> float:
    """NMI of the two labelings counted in ``table`` (P, T): mutual information over the
    arithmetic mean of the two entropies (natural logarithms)."""
    table = np.asarray(table, np.float64)
    table = table[table.sum(1) > 0][:, table.sum(0) > 0]  # labels that occur
    if table.shape[0] == table.shape[1] and table.shape[0] <= 1:
        return 1.0  # one cluster each (or nothing): perfect agreement, as scikit-learn says
    n = table.sum()
    rows, cols = table.sum(1), table.sum(0)
    i, j = np.nonzero(table)
    cells = table[i, j]
    mi = float((cells / n * np.log(cells * n / (rows[i] * cols[j]))).sum())
    if min(table.shape) == 1 or mi <= 0:
        return 0.0  # one labeling is a single cluster: it tells nothing of the other
    return mi / ((_entropy(rows) + _entropy(cols)) / 2)


def purity(table: np.ndarray) -> float:
    """Share of the pixels counted in ``table`` (P, T) that lie in their predicted label's
    majority true label; NaN for an empty table."""
    table = np.asarray(table)
    n = table.sum()
    return float(table.max(1, initial=0).sum() / n) if n else float("nan")


class Contingency:
    """Pixel counts by (predicted label, class id), accumulated frame by frame: pooled
    statistics of a whole evaluation in memory that grows with the distinct (label, class)
    pairs, not with the pixels."""

    def __init__(self):
        self._keys = np.zeros(0, np.int64)  # label << 32 | class, sorted
        self._counts = np.zeros(0, np.int64)

    def add(self, labels: np.ndarray, classes: np.ndarray) -> None:
        """Count the pixels of ``labels`` and ``classes`` (same shape, integers in 0..2^31)."""
        labels, classes = np.asarray(labels).ravel(), np.asarray(classes).ravel()
        if labels.shape != classes.shape:
            raise ValueError(f"labelings differ in size: {labels.size} and {classes.size}")
        if labels.size and (labels.min() < 0 or classes.min() < 0 or max(labels.max(), classes.max()) >= 2**31):
            raise ValueError("labels and classes must be integers in 0..2^31")
        keys, counts = np.unique(labels.astype(np.int64) << 32 | classes.astype(np.int64), return_counts=True)
        merged, where = np.unique(np.concatenate([self._keys, keys]), return_inverse=True)
        self._counts = np.bincount(where, np.concatenate([self._counts, counts]), len(merged)).astype(np.int64)
        self._keys = merged

    @property
    def pixels(self) -> int:
        return int(self._counts.sum())

    def table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(labels (P,), classes (T,), counts (P, T) int64), labels and classes sorted."""
        labels, l = np.unique(self._keys >> 32, return_inverse=True)
        classes, c = np.unique(self._keys & 0xFFFFFFFF, return_inverse=True)
        counts = np.zeros((len(labels), len(classes)), np.int64)
        counts[l, c] = self._counts
        return labels, classes, counts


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
