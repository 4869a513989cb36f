"""nrc_model/eval/metrics.py: ARI, NMI, purity and the pooled counts against scikit-learn and on edge cases."""

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score
from sklearn.metrics.cluster import contingency_matrix

from nrc_model.eval.metrics import (
    Contingency,
    adjusted_rand_index,
    contingency_table,
    depth_order_accuracy,
    masked_ari,
    normalized_mutual_info,
    purity,
)


def random_labelings(seed):
    """Two related labelings of a random size and label count."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 3000))
    a = rng.integers(0, rng.integers(1, 20), n)
    b = np.where(rng.random(n) < 0.6, a, rng.integers(0, rng.integers(1, 20), n))
    return a, b


@pytest.mark.parametrize("seed", range(8))
def test_ari_matches_scikit_learn_on_random_labelings(seed):
    a, b = random_labelings(seed)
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


@pytest.mark.parametrize("seed", range(8))
def test_nmi_and_purity_match_scikit_learn_on_random_labelings(seed):
    classes, labels = random_labelings(seed)
    table = contingency_table(classes, labels)
    assert np.array_equal(table, contingency_matrix(classes, labels).T)
    assert normalized_mutual_info(table) == pytest.approx(normalized_mutual_info_score(classes, labels), abs=1e-12)
    majority = contingency_matrix(classes, labels).max(0).sum() / len(labels)  # per label (column), its largest class
    assert purity(table) == pytest.approx(majority, abs=1e-12)


@pytest.mark.parametrize("a,b", [
    ([0, 0, 0, 0], [5, 5, 5, 5]),          # one cluster each
    ([0, 0, 0, 0], [0, 1, 2, 3]),          # one class split into every pixel
    ([0, 1, 2, 3], [3, 2, 1, 0]),          # every pixel its own in both
    ([1, 1, 2, 2], [1, 2, 1, 2]),          # independent
    ([0, 0, 1, 1], [0, 0, 0, 0]),          # one label for two classes
    ([7], [3]),                             # a single pixel
])
def test_nmi_edge_cases_match_scikit_learn(a, b):
    assert normalized_mutual_info(contingency_table(a, b)) == pytest.approx(normalized_mutual_info_score(a, b))


def test_purity_closed_forms():
    assert purity(contingency_table([0, 0, 1, 1], [0, 0, 0, 0])) == 0.5  # one label, two equal classes
    assert purity(contingency_table([0, 0, 1, 1], [0, 1, 2, 3])) == 1.0  # every pixel its own label
    assert np.isnan(purity(np.zeros((0, 0), np.int64)))


def test_pooled_contingency_equals_scikit_learn_on_the_raw_labels():
    """Counts added frame by frame give the NMI and purity of all pixels at once."""
    rng = np.random.default_rng(3)
    frames = [(rng.integers(0, 9, (12, 16)), rng.integers(0, 5, (12, 16)) * 7) for _ in range(6)]
    for labels, classes in frames[::2]:
        labels[classes == 14] = 3  # some agreement, in some frames
    pooled = Contingency()
    for labels, classes in frames:
        pooled.add(labels, classes)
    labels = np.concatenate([f[0].ravel() for f in frames])
    classes = np.concatenate([f[1].ravel() for f in frames])
    got_labels, got_classes, table = pooled.table()
    assert pooled.pixels == labels.size and list(got_classes) == [0, 7, 14, 21, 28]
    assert np.array_equal(table, contingency_matrix(classes, labels).T) and list(got_labels) == list(range(9))
    assert normalized_mutual_info(table) == pytest.approx(normalized_mutual_info_score(classes, labels), abs=1e-12)
    assert purity(table) == pytest.approx(contingency_matrix(classes, labels).max(0).sum() / labels.size)


def test_contingency_refuses_what_it_cannot_key():
    with pytest.raises(ValueError, match="0..2"):
        Contingency().add(np.array([-1]), np.array([0]))
    with pytest.raises(ValueError, match="differ in size"):
        Contingency().add(np.zeros(3, int), np.zeros(4, int))


def test_ari_is_invariant_to_label_names_and_shape():
    a = np.array([[3, 3, 8], [8, 1, 1]])
    assert adjusted_rand_index(a, a * 10 + 7) == 1.0
    with pytest.raises(ValueError):
        adjusted_rand_index(np.zeros(3), np.zeros(4))


def test_masked_ari_uses_only_the_masked_pixels_and_is_nan_without_them():
    inst = np.array([1, 1, 2, 2, 9, 9])
    pred = np.array([0, 0, 1, 1, 0, 1])
    fg = np.array([True, True, True, True, False, False])
    assert masked_ari(inst, pred, fg) == 1.0
    assert np.isnan(masked_ari(inst, pred, np.zeros(6, bool)))


def test_depth_order_accuracy_counts_ties_half():
    # pairs: right, wrong, right, tie
    assert depth_order_accuracy([True, False, True, True], [1.0, 1.0, 2.0, 3.0], [2.0, 2.0, 3.0, 3.0]) == 2.5 / 4
    assert np.isnan(depth_order_accuracy([], [], []))


@pytest.mark.parametrize("seed", range(4))
def test_best_iou_is_scikit_learns_largest_jaccard_score_of_one_label(seed):
    from sklearn.metrics import jaccard_score

    from nrc_model.eval.metrics import best_iou

    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 5, (9, 11))
    region = rng.random((9, 11)) < 0.3
    region[:4, :4] |= labels[:4, :4] == 2  # one label mostly inside
    expected = max(jaccard_score(region.ravel(), (labels == v).ravel()) for v in np.unique(labels))
    assert best_iou(region, labels) == pytest.approx(expected)
    everything = np.ones_like(region)
    assert best_iou(everything, labels) == pytest.approx(max(jaccard_score(everything.ravel(), (labels == v).ravel())
                                                             for v in np.unique(labels)))
    assert np.isnan(best_iou(np.zeros_like(region), labels))
