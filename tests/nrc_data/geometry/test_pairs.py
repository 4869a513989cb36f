"""Windows, pair drawing, geometry and splits against brute-force references."""

import json
import math
import re

import numpy as np
import pyarrow.parquet as pq
import pytest

from nrc_data.contract.codecs import decode_png16
from nrc_data.contract.reader import read_field
from nrc_data.geometry.pairs import (
    covisibility,
    draw_pairs,
    empty_splits,
    no_scene_message,
    optical_axis_angles,
    parse_split,
    split_scenes,
    window_starts,
)


def test_windows_slide_by_the_stride_and_stay_inside_the_video():
    assert window_starts(10, 5, 1).tolist() == [0, 1, 2, 3, 4, 5]
    assert window_starts(10, 5, 3).tolist() == [0, 3]
    assert window_starts(4, 5, 1).tolist() == []


def test_pairs_are_distinct_frames_of_one_window_and_repeat_with_the_seed():
    pairs = draw_pairs(300, 5, 1, 2, np.random.default_rng(1))
    src, tgt = pairs[:, 0], pairs[:, 1]
    assert (src != tgt).all() and (np.abs(src - tgt) < 5).all() and pairs.min() >= 0 and pairs.max() < 300
    assert len({tuple(p) for p in pairs}) == len(pairs)  # no pair twice
    assert 0.8 * 296 * 2 < len(pairs) <= 296 * 2
    np.testing.assert_array_equal(pairs, draw_pairs(300, 5, 1, 2, np.random.default_rng(1)))
    assert not np.array_equal(pairs, draw_pairs(300, 5, 1, 2, np.random.default_rng(2)))
    # Both orders occur: source before and after the target.
    assert (src < tgt).any() and (src > tgt).any()
    with pytest.raises(ValueError, match="exceeds"):
        draw_pairs(10, 3, 1, 7, np.random.default_rng(0))


def test_every_window_contributes_when_pairs_cannot_repeat():
    pairs = draw_pairs(20, 5, 5, 1, np.random.default_rng(0))  # disjoint windows
    assert sorted(int(p.min()) // 5 for p in pairs) == [0, 1, 2, 3]


def test_angles_against_a_per_pair_reference(tiny_dataset):
    table = pq.read_table(tiny_dataset / "frames.parquet")
    poses = np.array(table.column("cam2world").to_pylist(), float).reshape(-1, 4, 4)
    a, b = poses[:-3], poses[3:]
    ref = [math.degrees(math.acos(max(-1, min(1, float(np.dot(p[:3, 2], q[:3, 2]))
                                             / (np.linalg.norm(p[:3, 2]) * np.linalg.norm(q[:3, 2]))))))
           for p, q in zip(a, b)]
    np.testing.assert_allclose(optical_axis_angles(a, b), ref, atol=1e-6)


def brute_force_covisibility(depth, K_t, T_t, K_s, T_s, w, h):
    seen = total = 0
    world2src = np.linalg.inv(T_s)
    for v in range(depth.shape[0]):
        for u in range(depth.shape[1]):
            z = depth[v, u]
            if z <= 0:
                continue
            total += 1
            x = np.array([(u + 0.5 - K_t[0, 2]) / K_t[0, 0] * z, (v + 0.5 - K_t[1, 2]) / K_t[1, 1] * z, z, 1.0])
            p = world2src @ (T_t @ x)
            if p[2] > 0:
                us, vs = K_s[0, 0] * p[0] / p[2] + K_s[0, 2], K_s[1, 1] * p[1] / p[2] + K_s[1, 2]
                seen += 0 <= us < w and 0 <= vs < h
    return seen / total if total else 0.0


def test_covisibility_against_a_per_pixel_reference(tiny_dataset):
    rows = pq.read_table(tiny_dataset / "frames.parquet").to_pylist()
    for a, b in [(rows[0], rows[3]), (rows[5], rows[1]), (rows[30], rows[34])]:
        rec_a, rec_b = (json.loads(read_field(tiny_dataset, r, "json")) for r in (a, b))
        depth = decode_png16(read_field(tiny_dataset, b, "depth")) * rec_b["depth_scale"]
        args = (np.array(rec_b["K"]), np.array(rec_b["cam2world"]), np.array(rec_a["K"]), np.array(rec_a["cam2world"]))
        got = covisibility(depth, *args, (rec_a["width"], rec_a["height"]))
        assert got == pytest.approx(brute_force_covisibility(depth, *args, rec_a["width"], rec_a["height"]), abs=1e-12)
    assert covisibility(np.zeros((4, 4)), *args, (4, 4)) == 0.0


def test_splits_are_disjoint_cover_every_scene_and_follow_the_seed():
    scenes = list(range(50))
    split = {"train": 0.9, "val": 0.05, "test": 0.05}
    a = split_scenes(scenes, split, seed=0)
    assert sorted(sum(a.values(), [])) == scenes
    assert [len(v) for v in a.values()] == [45, 3, 2] or [len(v) for v in a.values()] == [45, 2, 3]
    assert a == split_scenes(scenes, split, seed=0) and a != split_scenes(scenes, split, seed=1)
    small = split_scenes([0, 1, 2, 3], split, seed=0)
    assert [len(v) for v in small.values()] == [2, 1, 1]  # every split gets a scene


def test_a_named_scene_falls_in_its_split_by_its_name_and_the_seed_alone():
    split = {"train": 0.8, "val": 0.0, "test": 0.2}
    names = {i: f"scan{i:05d}" for i in range(10000)}
    whole = split_scenes(list(names), split, 0, names)
    assert whole["val"] == [] and sorted(whole["train"] + whole["test"]) == list(names)
    assert 1840 <= len(whole["test"]) <= 2160  # 2000 within 4 standard deviations of the binomial
    of = {names[s]: name for name, scenes in whole.items() for s in scenes}  # scene name -> split

    def by_name(subset):  # {scene id: name} -> {name: split}
        parts = split_scenes(list(subset), split, 0, subset)
        return {subset[s]: name for name, scenes in parts.items() for s in scenes}

    five = {7: names[3], 2: names[1], 40: names[4], 0: names[0], 9: names[2]}  # other ids, other order
    assert by_name(five) == {name: of[name] for name in five.values()}
    six = by_name({**five, 11: "a scene added later"})
    assert {name: s for name, s in six.items() if name in five.values()} == by_name(five)
    assert split_scenes(list(names), split, 1, names) != whole


def test_an_empty_split_is_explained_with_a_seed_that_fills_every_split():
    split = {"train": 0.8, "test": 0.2}
    names = {i: f"room{i}" for i in range(5)}
    seed = next(s for s in range(100) if empty_splits(split_scenes(list(names), split, s, names), split))
    empty = empty_splits(split_scenes(list(names), split, seed, names), split)
    message = no_scene_message(empty, split, seed, names, 5)
    hint = int(re.search(r"`seed` (\d+) gives every split a scene", message).group(1))
    assert message.startswith(f"{', '.join(empty)}: no scene of the 5") and hint > seed
    assert empty_splits(split_scenes(list(names), split, hint, names), split) == []
    by_id = split_scenes([0, 1], {"train": 0.9, "val": 0.05, "test": 0.05}, 0)
    assert empty_splits(by_id, {"train": 0.9, "val": 0.05, "test": 0.05}) == ["val", "test"]
    assert no_scene_message(["val", "test"], {"train": 0.9, "val": 0.05, "test": 0.05}, 0, None, 2) == \
        "val, test: no scene of the 2 (3 splits need at least 3 scenes)"


@pytest.mark.parametrize("text", ["train=0.9,val=0.2", "train", "train=x", "Train=1", "a=0.5,a=0.5"])
def test_bad_split_specs_are_refused(text):
    with pytest.raises(ValueError, match="`split`"):
        parse_split(text)
