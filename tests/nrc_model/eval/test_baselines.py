"""The global colour k-means baseline (nrc_model/eval/baselines.py)."""

import numpy as np

from nrc_data.contract.records import Frame
from nrc_model.eval.baselines import GlobalColourKMeans

# instance id -> class: two chairs, a table, the floor
INSTANCES = {"1": {"class_id": 1, "class_name": "Floor"}, "2": {"class_id": 8, "class_name": "Chair"},
             "3": {"class_id": 8, "class_name": "Chair"}, "4": {"class_id": 9, "class_name": "DiningTable"}}


def frame(bands, key="k", scene=0):
    """A 4 x 2*len(bands) frame: vertical bands of instance ids, 2 pixels wide."""
    inst = np.repeat(np.repeat(np.array([bands], np.uint16), 2, 1), 4, 0)
    return Frame({"instances": INSTANCES, "scene": scene}, {"rgb": np.zeros((*inst.shape, 3), np.uint8), "inst": inst}, key)


def coloured_frame(rgb_of_instance, bands, key):
    f = frame(bands, key)
    f.rgb = np.array(rgb_of_instance, np.uint8)[f.inst.astype(int)]
    return f


def test_global_kmeans_is_deterministic_for_a_seed_and_shared_across_frames():
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (16, 16, 3), dtype=np.uint8) for _ in range(5)]
    a = GlobalColourKMeans.fit(iter(images), 5, k=6, samples=300, seed=4)
    b = GlobalColourKMeans.fit(iter(images), 5, k=6, samples=300, seed=4)
    assert np.array_equal(a.centres, b.centres) and len(a.centres) == 6
    assert all(np.array_equal(a.labels(x), b.labels(x)) for x in images)
    # two frames of the same colours in other places: the same colour, the same cluster
    palette = [(0, 0, 0), (200, 30, 30), (30, 200, 30), (30, 30, 200), (220, 220, 40)]
    f1, f2 = coloured_frame(palette, [1, 2, 3, 4], "a"), coloured_frame(palette, [4, 3, 2, 1], "b")
    km = GlobalColourKMeans.fit(iter([f1.rgb, f2.rgb]), 2, k=4, samples=64, seed=0)
    l1, l2 = km.labels(f1.rgb), km.labels(f2.rgb)
    for i in (1, 2, 3, 4):
        assert len(set(l1[f1.inst == i]) | set(l2[f2.inst == i])) == 1
