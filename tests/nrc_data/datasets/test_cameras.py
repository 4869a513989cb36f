"""The cameras picture (datasets/cameras.py): the principal axes of known centres against
numpy's SVD and the construction, directions in the plan and the side view, and each camera
drawn where it projects."""

import math

import cv2
import numpy as np
import pytest
from conftest import look_at_origin, write_frames

from nrc_data.datasets import cameras
from nrc_data.datasets.cameras import draw_cameras, principal_axes, project_cameras, scene_cameras


def tilted_ellipse(n=24):
    """Centres on an ellipse of semi-axes 3 and 1 in a plane tilted 30 degrees about world x,
    off the origin; and the plane's axes u (long), v (short)."""
    tilt = math.radians(30)
    u, v = np.array([1.0, 0.0, 0.0]), np.array([0.0, math.cos(tilt), math.sin(tilt)])
    theta = np.arange(n) * 2 * math.pi / n
    return np.array([4.0, -1.0, 2.0]) + 3 * np.cos(theta)[:, None] * u + np.sin(theta)[:, None] * v, u, v


def test_the_principal_axes_of_known_centres_are_numpys_svd_and_the_construction():
    centres, u, v = tilted_ellipse()
    mean, axes, shares = principal_axes(centres)
    _, s, vt = np.linalg.svd(centres - centres.mean(0))
    np.testing.assert_allclose(np.abs(np.sum(axes * vt, 1)), 1, atol=1e-12)  # the same axes, up to sign
    np.testing.assert_allclose(shares, s**2 / np.sum(s**2), atol=1e-12)
    np.testing.assert_allclose(np.abs(axes @ u), [1, 0, 0], atol=1e-12)  # the long axis first
    np.testing.assert_allclose(np.abs(axes @ v), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(np.abs(axes[2]), np.abs(np.cross(u, v)), atol=1e-12)  # the plane's normal last
    np.testing.assert_allclose(shares, [0.9, 0.1, 0.0], atol=1e-12)  # variances 9/2 and 1/2
    np.testing.assert_allclose(mean, [4.0, -1.0, 2.0], atol=1e-12)
    assert (axes[np.arange(3), np.abs(axes).argmax(1)] > 0).all()  # signed: largest component positive
    one_place = np.repeat([[1.0, 2.0, 3.0]], 5, 0)  # a pure rotation: no spread
    assert principal_axes(one_place)[1].tolist() == np.eye(3).tolist()


def test_cameras_round_an_object_look_into_the_ring_they_make():
    centres, _, _ = tilted_ellipse()
    poses = np.stack([look_at_origin(c - [4.0, -1.0, 2.0]) for c in centres])  # at the ellipse, about its centre
    poses[:, :3, 3] = centres
    xy, direction, _, _ = project_cameras(poses)
    inward = -xy / np.linalg.norm(xy, axis=1, keepdims=True)
    np.testing.assert_allclose(direction, inward * np.linalg.norm(direction, axis=1, keepdims=True), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(direction, axis=1), 1, atol=1e-9)  # in the plane: full length


def test_a_forward_facing_capture_shows_where_it_looks_in_the_side_view():
    # cameras on a 3 x 2 grid in the world's x-y plane, looking along +z (LLFF's layout), and
    # the same turned round: the plan shows dots alone, the side view which way they look
    grid = [(x, y) for x in np.linspace(-1.5, 1.5, 4) for y in np.linspace(-1.0, 1.0, 3)]
    ahead = np.stack([np.eye(4) for _ in grid])
    ahead[:, :2, 3] = grid
    behind = ahead.copy()
    behind[:, :3, :3] = np.diag([-1.0, 1.0, -1.0])  # turned 180 degrees about y: looking along -z
    sides = []
    for poses in (ahead, behind):
        plan_direction = project_cameras(poses)[1]
        np.testing.assert_allclose(plan_direction, 0, atol=1e-9)  # across the plan: no arrow
        _, direction, axes, _ = project_cameras(poses, (0, 2))
        np.testing.assert_allclose(np.abs(direction), [[0, 1]] * len(grid), atol=1e-9)  # full length, along up
        sides.append(direction[:, 1] * (axes[2] @ [0, 0, 1]))  # +1: along the world's +z
    assert np.allclose(sides[0], 1) and np.allclose(sides[1], -1)


def test_each_camera_is_drawn_where_it_projects_in_its_videos_colour(tmp_path, monkeypatch):
    ring = [look_at_origin([2 * math.sin(a), 0.3 * math.cos(a), 2 * math.cos(a)]) for a in np.arange(8) * math.pi / 4]
    data = write_frames(tmp_path / "d", ring)
    monkeypatch.setattr(cameras, "ARROW", 0.0)  # dots alone, so that each centre's pixel is its dot's
    out = draw_cameras(data, tmp_path / "cams.png")
    image = cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB)
    scene, keys, videos, poses, pairs = scene_cameras(data, None)
    assert (scene, len(keys), pairs) == (0, 8, [])
    band = image.shape[0] - cameras.SIZE  # the caption and headings above the views
    side = cameras.SIZE - 2 * cameras.MARGIN
    extent = np.ptp(project_cameras(poses)[0], 0).max()  # both views at the plan's scale
    for left, view in ((0, (0, 1)), (cameras.SIZE + cameras.GAP, (0, 2))):  # the plan, then the side view
        xy = project_cameras(poses, view)[0]
        low = (xy.min(0) + xy.max(0)) / 2 - extent / 2  # the view's middle at the square's
        for p in xy:
            x = left + round(cameras.MARGIN + (p[0] - low[0]) / extent * side)
            y = band + round(cameras.SIZE - cameras.MARGIN - (p[1] - low[1]) / extent * side)
            assert image[y, x].tolist() == list(cameras.VIDEO_COLOURS[0]), view


def test_a_pair_datasets_cameras_are_its_records_and_its_pairs_the_lines(tiny_pairs, tiny_dataset):
    import pyarrow.parquet as pq

    scene, keys, videos, poses, pairs = scene_cameras(tiny_pairs, 1)
    frames = {r["key"]: r for r in pq.read_table(tiny_dataset / "frames.parquet").to_pylist()}
    index = [r for r in pq.read_table(tiny_pairs / "pairs.parquet").to_pylist() if r["scene"] == 1]
    assert sorted((keys[a], keys[b]) for a, b in pairs) == sorted((r["src_key"], r["tgt_key"]) for r in index)
    for key, v, pose in zip(keys, videos, poses):
        assert v == frames[key]["video"]
        np.testing.assert_allclose(pose.ravel(), frames[key]["cam2world"], atol=1e-6)  # the index holds float32
    with pytest.raises(ValueError, match="no frames of scene 7"):
        scene_cameras(tiny_pairs, 7)
