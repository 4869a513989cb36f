"""Windows, pair drawing, nearest views, geometry, co-visibility and splits against brute-force
references and closed forms."""

import json
import math
import re

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import brute_force_nearest, look_at_origin, read_field, sphere_views

from nrc_data.contract.codecs import decode_png16
from nrc_data.geometry.camera import pose_from_heading
from nrc_data.geometry import pairs as pairs_module
from nrc_data.geometry.pairs import (
    covisibility,
    covisibility_step,
    draw_pairs,
    empty_splits,
    no_scene_message,
    nearest_pairs,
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


def test_the_optical_axes_of_headings_30_degrees_apart_are_30_degrees_apart():
    a, b = pose_from_heading([0, 0, 0], 0.0), pose_from_heading([1, 0, 0], 30.0, 0.0)
    down = pose_from_heading([0, 0, 0], 0.0, 30.0)  # pitched: the axes turn about x, not y
    np.testing.assert_allclose(optical_axis_angles(np.stack([a, a]), np.stack([b, down])), [30.0, 30.0], atol=1e-9)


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


def test_the_grid_counts_exactly_its_own_pixels(tiny_dataset):
    rows = pq.read_table(tiny_dataset / "frames.parquet").to_pylist()
    for a, b in [(rows[0], rows[3]), (rows[30], rows[34])]:
        rec_a, rec_b = (json.loads(read_field(tiny_dataset, r, "json")) for r in (a, b))
        depth = decode_png16(read_field(tiny_dataset, b, "depth")) * rec_b["depth_scale"]
        args = (np.array(rec_b["K"]), np.array(rec_b["cam2world"]), np.array(rec_a["K"]), np.array(rec_a["cam2world"]))
        on_grid = np.zeros_like(depth)
        on_grid[1::3, 1::3] = depth[1::3, 1::3]  # the centres of 3 x 3 blocks
        got = covisibility(depth, *args, (rec_a["width"], rec_a["height"]), step=3)
        assert got == pytest.approx(brute_force_covisibility(on_grid, *args, rec_a["width"], rec_a["height"]), abs=1e-12)


def test_a_translated_camera_over_a_wall_sees_the_rectangle_overlap_at_640_by_480():
    # A fronto-parallel wall 2 m ahead; the source moved (dx, dy) sideways sees the target's
    # pixels shifted by f * (dx, dy) / 2: the visible share is the overlap of two rectangles.
    w, h, f, z = 640, 480, 500.0, 2.0
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    depth = np.full((h, w), z)
    assert covisibility_step(w, h) == 3 and covisibility_step(128, 128) == 1 and covisibility_step(1920, 1080) == 8
    for dx, dy in [(0.4123, -0.3071), (-0.05, 0.61), (1.1, 0.0)]:
        src = np.eye(4)
        src[:3, 3] = dx, dy, 0.0
        sx, sy = f * dx / z, f * dy / z  # pixels
        exact = (1 - abs(sx) / w) * (1 - abs(sy) / h)
        full = covisibility(depth, K, np.eye(4), K, src, (w, h))
        reduced = covisibility(depth, K, np.eye(4), K, src, (w, h), step=covisibility_step(w, h))
        assert abs(full - exact) <= 1 / w + 1 / h  # whole pixels: at most one column and one row off
        assert abs(reduced - exact) <= 0.02 and abs(reduced - full) <= 0.02
    behind = np.diag([-1.0, 1.0, -1.0, 1.0])  # turned round: nothing in front
    assert covisibility(depth, K, np.eye(4), K, behind, (w, h), step=3) == 0.0


@pytest.mark.parametrize("k,max_angle,min_baseline", [(1, None, None), (3, None, None), (4, 25.0, 0.3)])
def test_nearest_views_on_a_sphere_against_a_pose_by_pose_ranking(k, max_angle, min_baseline, monkeypatch):
    poses = sphere_views(40, seed=1)
    pairs, counts = nearest_pairs(poses, k, max_angle, min_baseline)
    assert [tuple(p) for p in pairs.tolist()] == brute_force_nearest(poses, k, max_angle, min_baseline)
    assert counts["candidates"] == 40 * 39
    monkeypatch.setattr(pairs_module, "NEAREST_BLOCK", 50)  # a target or two a block: the same ranking
    np.testing.assert_array_equal(nearest_pairs(poses, k, max_angle, min_baseline)[0], pairs)


def test_a_ring_of_views_pairs_each_with_its_two_neighbours_both_ways():
    order = [5, 2, 7, 0, 3, 6, 1, 4]  # ring places, shuffled: the views come in no order
    poses = np.stack([look_at_origin([2 * math.sin(i * math.pi / 4), 0.0, 2 * math.cos(i * math.pi / 4)]) for i in order])
    pairs, _ = nearest_pairs(poses, 2)
    place = np.array(order)
    for target in range(8):
        sources = pairs[pairs[:, 1] == target, 0]
        assert sorted((place[sources] - place[target]) % 8) == [1, 7]  # the ring's neighbours, 45 degrees off
        assert sources.tolist() == sorted(sources.tolist())  # equal angle and distance: by position
    assert {(int(b), int(a)) for a, b in pairs} == {(int(a), int(b)) for a, b in pairs}  # (a, b) and (b, a)


def test_nearest_views_tie_by_distance_then_position_and_the_filters_hold():
    ahead = np.eye(4)  # every camera looks along world +z
    target, far, near, turned, same_place = (ahead.copy() for _ in range(5))
    far[:3, 3] = [0.0, 0.0, -1.0]  # same direction, 1 m behind
    near[:3, 3] = [0.5, 0.0, 0.0]  # same direction, 0.5 m aside
    turned[:3, :3] = cv2.Rodrigues(np.array([0.0, math.radians(10.0), 0.0]))[0]  # 10 degrees off, same place
    same_place[:3, 3] = [0.0, 0.0, 0.0]  # a twin of the target (a pure rotation by 0)
    poses = np.stack([target, far, near, turned, same_place])
    pairs, _ = nearest_pairs(poses, 3)
    assert pairs[pairs[:, 1] == 0, 0].tolist() == [4, 2, 1]  # angle 0 for all three: by distance 0, 0.5, 1
    pairs, counts = nearest_pairs(poses, 3, max_angle=5.0, min_baseline=0.25)
    assert pairs[pairs[:, 1] == 0, 0].tolist() == [2, 1]  # the twin too close, the turned one too far round
    assert counts == {"candidates": 20, "after_angle_filter": 12, "after_baseline_filter": 10}  # 4 x 3, less the twins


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
        "val, test: no scene of the 2 (3 splits need at least 3 scenes; `split` train=1 puts every scene in train)"


@pytest.mark.parametrize("text", ["train=0.9,val=0.2", "train", "train=x", "Train=1", "a=0.5,a=0.5"])
def test_bad_split_specs_are_refused(text):
    with pytest.raises(ValueError, match="`split`"):
        parse_split(text)
