"""Epipolar geometry (geometry/epipolar.py) against OpenCV's fundamental matrix and epilines, and
against the closed form: a target pixel's ray, projected into the source, lies on its line."""

import cv2
import numpy as np
import pytest

from nrc_data.geometry.camera import intrinsics_from_fov, pose_from_heading, project_points
from nrc_data.geometry.epipolar import (
    clip_line,
    epipolar_distances,
    epipolar_lines,
    epipole,
    fundamental_matrix,
    rotation_matches,
)

K_T = intrinsics_from_fov(64, 48, 60.0)
K_S = np.array([[70.0, 0.0, 30.0], [0.0, 72.0, 25.0], [0.0, 0.0, 1.0]])
TGT = pose_from_heading([0.2, 1.5, -0.3], 15.0, 5.0)
SRC = pose_from_heading([0.9, 1.3, 0.1], -20.0, -10.0)


def ray_points(K, c2w, pixels, depths):
    """World points at z-depths ``depths`` along the rays through (N, 2) continuous ``pixels``."""
    d = np.c_[(pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(pixels))]
    return np.concatenate([(d * z) @ c2w[:3, :3].T + c2w[:3, 3] for z in depths])


def test_the_lines_are_opencvs_from_a_fundamental_matrix_it_fits_to_matches():
    rng = np.random.default_rng(0)
    points = ray_points(K_T, TGT, rng.uniform([0, 0], [64, 48], (40, 2)), [3.0])
    points += rng.normal(0, 0.5, points.shape)  # a cloud, not one plane
    (uv_t, z_t), (uv_s, z_s) = project_points(points, K_T, TGT), project_points(points, K_S, SRC)
    assert (z_t > 0).all() and (z_s > 0).all()
    F_cv, _ = cv2.findFundamentalMat(uv_t, uv_s, cv2.FM_8POINT)  # uv_s^T F uv_t = 0 from exact matches
    ours = epipolar_lines(uv_t[:8], fundamental_matrix(K_T, TGT, K_S, SRC))
    theirs = cv2.computeCorrespondEpilines(uv_t[:8].reshape(-1, 1, 2), 1, F_cv).reshape(-1, 3)
    # OpenCV fits F in float32-normalised coordinates: equal to 1e-4 px (c holds up to ~100 px).
    np.testing.assert_allclose(ours * np.sign(np.sum(ours * theirs, 1, keepdims=True)), theirs, atol=1e-4)
    np.testing.assert_allclose(np.sum(np.c_[uv_s[:8], np.ones(8)] * ours, 1), 0, atol=1e-9)  # matches on their lines


def test_a_pixels_ray_at_every_depth_and_the_epipole_lie_on_its_line():
    pixels = np.array([[10.5, 7.5], [40.0, 30.0], [63.0, 1.0]])
    lines = epipolar_lines(pixels, fundamental_matrix(K_T, TGT, K_S, SRC))
    for depth in (0.5, 2.0, 40.0):
        uv, _ = project_points(ray_points(K_T, TGT, pixels, [depth]), K_S, SRC)
        np.testing.assert_allclose(np.sum(np.c_[uv, np.ones(3)] * lines, 1), 0, atol=1e-9)
    e = epipole(TGT, K_S, SRC)
    np.testing.assert_allclose(lines[:, :2] @ e + lines[:, 2], 0, atol=1e-9)  # every line meets there


def test_a_pure_rotation_has_no_line_and_maps_a_pixel_to_one_point_at_any_depth():
    turned = pose_from_heading(TGT[:3, 3], 40.0, -5.0)  # the target's place, another heading
    pixels = np.array([[20.5, 10.5], [32.0, 24.0]])
    assert np.isnan(epipolar_lines(pixels, fundamental_matrix(K_T, TGT, K_S, turned))).all()
    matches = rotation_matches(pixels, K_T, TGT, K_S, turned)
    for depth in (0.7, 9.0):
        uv, _ = project_points(ray_points(K_T, TGT, pixels, [depth]), K_S, turned)
        np.testing.assert_allclose(uv, matches, atol=1e-9)


def test_a_turn_past_90_degrees_has_no_match_for_rays_behind_the_source():
    turned = pose_from_heading(TGT[:3, 3], 15.0 + 120.0, 5.0)  # the target's place, turned 120 degrees
    pixels = np.array([[32.0, 24.0], [0.5, 24.0], [63.5, 24.0]])
    matches = rotation_matches(pixels, K_T, TGT, K_S, turned)
    uv, z = project_points(ray_points(K_T, TGT, pixels, [2.0]), K_S, turned)
    behind = z <= 0
    assert behind.any() and not behind.all()  # the centre's ray behind it, an edge's in front
    assert np.isnan(matches[behind]).all()
    np.testing.assert_allclose(matches[~behind], uv[~behind], atol=1e-9)


def test_a_forward_move_gives_the_pixel_straight_ahead_no_line_and_its_matches_the_epipole():
    behind = pose_from_heading([0, 1.5, 0], 0.0)
    ahead = pose_from_heading([0, 1.5, 1.0], 0.0)  # 1 m along the optical axis
    K = intrinsics_from_fov(64, 48, 60.0)
    lines = epipolar_lines(np.array([[32.0, 24.0], [10.0, 10.0]]), fundamental_matrix(K, ahead, K, behind))
    assert np.isnan(lines[0]).all() and not np.isnan(lines[1]).any()
    np.testing.assert_allclose(epipole(ahead, K, behind), [32.0, 24.0], atol=1e-12)


@pytest.mark.parametrize("line,ends", [
    ((0.0, 1.0, -10.0), ((0.0, 10.0), (100.0, 10.0))),  # v = 10
    ((1.0, 0.0, -25.0), ((25.0, 0.0), (25.0, 50.0))),  # u = 25
    ((1.0, -1.0, 0.0), ((0.0, 0.0), (50.0, 50.0))),  # the diagonal from the corner
    ((0.0, 1.0, 10.0), None),  # v = -10: above the image
])
def test_a_line_is_clipped_to_the_image(line, ends):
    got = clip_line(np.array(line), 100, 50)
    assert (got is None) if ends is None else np.allclose(got, ends)


def test_a_matchs_distance_is_the_mean_of_its_distances_to_the_lines_opencv_draws_both_ways():
    rng = np.random.default_rng(1)
    points = ray_points(K_T, TGT, rng.uniform([0, 0], [64, 48], (40, 2)), [3.0])
    points += rng.normal(0, 0.5, points.shape)
    (uv_t, _), (uv_s, _) = project_points(points, K_T, TGT), project_points(points, K_S, SRC)
    F_cv, _ = cv2.findFundamentalMat(uv_t, uv_s, cv2.FM_8POINT)  # from the exact matches alone
    moved_s = uv_s + rng.normal(0, 2.0, uv_s.shape)  # matches off their lines, as a wrong pose leaves them

    def to_lines(points, which, xy):
        lines = cv2.computeCorrespondEpilines(points.reshape(-1, 1, 2), which, F_cv).reshape(-1, 3)
        return np.abs(np.sum(lines[:, :2] * xy, 1) + lines[:, 2])  # OpenCV's lines have unit normals

    expected = (to_lines(uv_t, 1, moved_s) + to_lines(moved_s, 2, uv_t)) / 2
    np.testing.assert_allclose(epipolar_distances(uv_t, moved_s, K_T, TGT, K_S, SRC), expected, atol=1e-3)
    np.testing.assert_allclose(epipolar_distances(uv_t, uv_s, K_T, TGT, K_S, SRC), 0, atol=1e-9)


def test_under_a_pure_rotation_a_matchs_distance_is_from_where_the_rotation_takes_it():
    turned = pose_from_heading(TGT[:3, 3], 40.0, -5.0)
    pixels = np.array([[20.5, 10.5], [32.0, 24.0], [50.0, 40.0]])
    uv, _ = project_points(ray_points(K_T, TGT, pixels, [2.0]), K_S, turned)  # the true matches
    off = np.array([[3.0, 4.0], [0.0, 0.0], [-1.0, 0.0]])
    got = epipolar_distances(pixels, uv + off, K_T, TGT, K_S, turned)
    # and back in the target, from where the inverse rotation takes the moved match
    back, _ = project_points(ray_points(K_S, turned, uv + off, [2.0]), K_T, TGT)
    np.testing.assert_allclose(got, (np.linalg.norm(off, axis=1) + np.linalg.norm(back - pixels, axis=1)) / 2,
                               atol=1e-9)
