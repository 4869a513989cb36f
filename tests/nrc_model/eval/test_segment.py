"""nrc_model/eval/segment.py: scores on hand-made frames with known answers, against scikit-learn."""

import numpy as np
import pytest
from conftest import hand_made
from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score

from nrc_data.contract.records import Frame
from nrc_model.eval.protocol import frame_truth
from nrc_model.eval.segment import MethodScores, class_table, code_table, score_frame

# instance id -> class: two chairs, a table, the floor
INSTANCES = {"1": {"class_id": 1, "class_name": "Floor"}, "2": {"class_id": 8, "class_name": "Chair"},
             "3": {"class_id": 8, "class_name": "Chair"}, "4": {"class_id": 9, "class_name": "DiningTable"}}


NAMES = {1: "Floor", 8: "Chair", 9: "DiningTable"}


def frame(bands, key="k", scene=0):
    """A 4 x 2*len(bands) frame: vertical bands of instance ids, 2 pixels wide."""
    inst = np.repeat(np.repeat(np.array([bands], np.uint16), 2, 1), 4, 0)
    return Frame({"instances": INSTANCES, "scene": scene}, {"rgb": np.zeros((*inst.shape, 3), np.uint8), "inst": inst}, key)


def labels_of(f, mapping):
    return np.vectorize(mapping.get)(f.inst.astype(np.int64))


def test_one_segment_over_two_chairs_is_right_at_class_level_only():
    f = frame([1, 2, 3, 4])
    labels = labels_of(f, {1: 0, 2: 5, 3: 5, 4: 6})  # both chairs one segment
    truth = frame_truth(f, "all")
    s = score_frame(truth, labels)
    fg = truth.foreground
    assert s["fg_ari_class"] == 1.0
    assert s["fg_ari_instance"] == pytest.approx(adjusted_rand_score(f.inst[fg], labels[fg]))
    assert s["fg_ari_instance"] < 1
    assert s["fg_ari"] == 1.0 == s["ari"] == s["ari_class"]  # the paper: correct at either level
    assert s["ari_instance"] == pytest.approx(adjusted_rand_score(f.inst.ravel(), labels.ravel()))
    split = labels_of(f, {1: 0, 2: 5, 3: 7, 4: 6})  # each chair its own segment
    s = score_frame(truth, split)
    assert s["fg_ari_instance"] == 1.0 == s["fg_ari"] and s["fg_ari_class"] < 1


def test_frames_without_scored_pixels_have_no_score_and_means_skip_them():
    scores = MethodScores(shared_labels=True)
    floor_only = frame([1, 1])
    scores.add("a", frame_truth(floor_only, "all"), np.zeros((4, 4), int))
    both = frame([1, 2, 3, 4])
    scores.add("b", frame_truth(both, "all"), labels_of(both, {1: 0, 2: 5, 3: 5, 4: 6}))
    summary = scores.summary()
    assert summary["per_frame"][0]["fg_ari"] is None and summary["fg_ari"] == 1.0


def pooled(frames, labelings):
    scores = MethodScores(shared_labels=True)
    for i, (f, labels) in enumerate(zip(frames, labelings)):
        scores.add(str(i), frame_truth(f, "all"), labels)
    return scores.summary()


def scene_frames():
    """Three frames of different layouts, all classes in each."""
    return [frame([1, 2, 3, 4], "a", 0), frame([4, 1, 1, 2], "b", 1), frame([3, 4, 2, 1, 1], "c", 2)]


def noisy_codes(frames, seed=0):
    """Codes that follow the class, with some pixels wrong."""
    rng = np.random.default_rng(seed)
    out = []
    for f in frames:
        codes = labels_of(f, {1: 0, 2: 1, 3: 1, 4: 2})
        wrong = rng.random(codes.shape) < 0.2
        out.append(np.where(wrong, rng.integers(0, 3, codes.shape), codes))
    return out


def test_category_nmi_pools_all_frames_as_scikit_learn_does():
    frames, codes = scene_frames(), noisy_codes(scene_frames())
    summary = pooled(frames, codes)
    classes = np.concatenate([frame_truth(f, "all").classes.ravel() for f in frames])
    labels = np.concatenate([c.ravel() for c in codes])
    assert summary["category_nmi"] == pytest.approx(normalized_mutual_info_score(classes, labels), abs=1e-12)
    fg = classes != 1
    assert summary["category_nmi_fg"] == pytest.approx(normalized_mutual_info_score(classes[fg], labels[fg]), abs=1e-12)


def test_labels_permuted_alike_in_every_frame_keep_category_nmi():
    frames, codes = scene_frames(), noisy_codes(scene_frames())
    perm = np.array([2, 0, 1])
    before, after = pooled(frames, codes), pooled(frames, [perm[c] for c in codes])
    for name in ("category_nmi", "category_nmi_fg", "code_purity_fg", "ari", "fg_ari"):
        assert after[name] == pytest.approx(before[name], abs=1e-12)


def test_labels_permuted_per_frame_keep_per_frame_ari_but_lose_category_nmi():
    frames, codes = scene_frames(), noisy_codes(scene_frames())
    perms = [np.array([0, 1, 2]), np.array([1, 2, 0]), np.array([2, 0, 1])]
    before, after = pooled(frames, codes), pooled(frames, [p[c] for p, c in zip(perms, codes)])
    for name in ("ari", "fg_ari", "ari_instance", "fg_ari_class"):
        assert after[name] == pytest.approx(before[name], abs=1e-12)
    assert after["category_nmi"] < before["category_nmi"] - 0.3
    assert after["category_nmi_fg"] < before["category_nmi_fg"] - 0.3


def test_class_table_says_which_code_holds_each_class():
    """Chairs of two scenes share code 5 (but one pixel, on the table's code 6); the floor is
    code 0, but one pixel on code 5."""
    frames = [frame([1, 2, 3, 4], "a", 0), frame([1, 1, 2, 4], "b", 1)]
    codes = [labels_of(f, {1: 0, 2: 5, 3: 5, 4: 6}) for f in frames]
    codes[0][0, 2] = 6  # a chair pixel on the table's code
    codes[1][0, 0] = 5  # a floor pixel on the chair's code
    scores = MethodScores(shared_labels=True)
    for f, c in zip(frames, codes):
        scores.add(f.key, frame_truth(f, "all"), c)
    rows = {r["class_name"]: r for r in class_table(scores.pooled["scored"], NAMES)}
    assert [r["class_name"] for r in class_table(scores.pooled["scored"], NAMES)] == ["Floor", "Chair", "DiningTable"]
    chair = rows["Chair"]
    assert chair["pixels"] == 24 and chair["code"] == 5 and chair["code_share_of_class"] == 23 / 24
    assert chair["code_purity"] == 23 / 24 and chair["share"] == 24 / 64  # code 5: 23 chair pixels, 1 floor
    assert rows["DiningTable"]["code"] == 6 and rows["DiningTable"]["code_purity"] == 16 / 17
    codes_used = code_table(scores.pooled["scored"], NAMES)
    assert [(c["code"], c["pixels"], c["majority_class_name"]) for c in codes_used] == [
        (5, 24, "Chair"), (0, 23, "Floor"), (6, 17, "DiningTable")]
    assert [c["purity"] for c in codes_used] == [23 / 24, 1.0, 16 / 17]


def test_scores_of_known_labelings():
    frame = hand_made()
    truth = frame_truth(frame, "all")
    assert set(score_frame(truth, frame.inst.astype(np.int64)).values()) == {1.0}
    one = np.zeros_like(frame.inst, dtype=np.int64)
    s = score_frame(truth, one)
    assert s["ari"] == 0.0 and s["fg_ari"] == 0.0  # one segment for several objects: chance level


def test_every_metric_of_the_table_is_in_a_methods_summary_measured_as_the_table_says():
    """results.METRICS drives segment: each metric of frames with instance maps, by its truth,
    pixels, per frame or pooled, against scikit-learn on the pixels it names (purity in closed
    form); the mask-only metrics are test_model_mask_only's."""
    from nrc_model.eval.results import segment_metrics

    metrics = segment_metrics(mask=False)

    frames, codes = scene_frames(), noisy_codes(scene_frames(), seed=3)
    summary = pooled(frames, codes)
    assert set(summary) - {"shared_labels", "per_frame"} == {m.name for m in metrics}
    truths = [frame_truth(f, "all") for f in frames]
    sklearn = {"ARI": adjusted_rand_score, "NMI": normalized_mutual_info_score,
               "purity": lambda t, p: sum(np.bincount(t[p == c]).max() for c in np.unique(p)) / len(p)}
    for m in metrics:
        against = ("instances", "classes") if m.truth == "either" else (m.truth,)

        def reference(parts):  # parts: (truth, labels) of one frame, or of all pooled
            masks = [getattr(t, m.pixels) for t, _ in parts]
            return max(sklearn[m.measure](np.concatenate([getattr(t, a)[k].astype(np.int64) for (t, _), k in zip(parts, masks)]),
                                          np.concatenate([c[k] for (_, c), k in zip(parts, masks)])) for a in against)

        parts = list(zip(truths, codes))
        expected = reference(parts) if m.pooled else np.mean([reference([p]) for p in parts])
        assert summary[m.name] == pytest.approx(expected, abs=1e-12), m.name
