"""Feature matches (geometry/matches.py) against what is known by construction: an image and
its own shifted copy, and RANSAC's inliers among exact matches of two cameras and made-up ones."""

import numpy as np

from nrc_data.geometry.camera import intrinsics_from_fov, pose_from_heading, project_points
from nrc_data.geometry.matches import mutual_matches, ransac_inliers, sift_features


def textured(size=(200, 260), seed=0):
    """A random blotchy picture (blurred noise): plenty of SIFT corners."""
    import cv2

    noise = np.random.default_rng(seed).integers(0, 256, (size[0] // 4, size[1] // 4, 3), dtype=np.uint8)
    return cv2.GaussianBlur(cv2.resize(noise, size[::-1], interpolation=cv2.INTER_NEAREST), (5, 5), 1.5)


def test_an_images_matches_in_its_shifted_copy_are_shifted_by_as_much():
    image = textured()
    shifted = np.roll(image, (3, 7), axis=(0, 1))  # content moves 7 px right, 3 px down
    a, b = mutual_matches(sift_features(image[10:-10, 10:-10]), sift_features(shifted[10:-10, 10:-10]))
    assert len(a) > 50
    offsets = b - a
    assert np.mean(np.linalg.norm(offsets - [7, 3], axis=1) < 0.5) > 0.95


def test_an_image_with_no_texture_has_no_features_and_no_matches():
    flat = np.full((64, 64, 3), 128, np.uint8)
    features = sift_features(flat)
    assert features.points.shape == (0, 2) and features.descriptors.shape == (0, 128)
    a, b = mutual_matches(features, sift_features(textured()))
    assert a.shape == b.shape == (0, 2)


def test_ransac_keeps_the_exact_matches_of_two_cameras_and_drops_the_made_up_ones():
    import cv2

    rng = np.random.default_rng(0)
    K = intrinsics_from_fov(320, 240, 60.0)
    a, b = pose_from_heading([0.0, 1.5, 0.0], 0.0), pose_from_heading([0.4, 1.6, 0.2], -8.0, 4.0)
    world = np.c_[rng.uniform(-2, 2, 60), rng.uniform(0.5, 2.5, 60), rng.uniform(3, 6, 60)]  # a cloud in front
    (uv_a, _), (uv_b, _) = project_points(world, K, a), project_points(world, K, b)
    wrong = rng.uniform([0, 0], [320, 240], (40, 2))  # made-up matches of the first 40 points
    F, _ = cv2.findFundamentalMat(uv_a, uv_b, cv2.FM_8POINT)  # from the exact matches alone
    lines = cv2.computeCorrespondEpilines(uv_a[:40].reshape(-1, 1, 2), 1, F).reshape(-1, 3)
    off = np.abs(np.sum(lines[:, :2] * wrong, 1) + lines[:, 2]) > 5  # those 5 px or more off their lines
    inliers = ransac_inliers(np.r_[uv_a, uv_a[:40][off]], np.r_[uv_b, wrong[off]], threshold=1.0)
    assert off.sum() > 30 and inliers[:60].all() and not inliers[60:].any()
    assert not ransac_inliers(uv_a[:7], uv_b[:7], 1.0).any()  # fewer than 8: no fundamental matrix
