import math
import warnings

import cv2
import numpy as np
import pytest

from nrc_data.geometry import camera


def test_intrinsics_centre_the_principal_point_and_match_the_fov():
    K = camera.intrinsics_from_fov(128, 96, 90.0)
    assert K[0, 2] == 64 and K[1, 2] == 48
    assert K[1, 1] == pytest.approx(48.0)  # tan(45 deg) = 1: f = H / 2
    with pytest.raises(ValueError):
        camera.intrinsics_from_fov(128, 128, 180.0)


@pytest.mark.parametrize("yaw,pitch", [(0, 0), (30, 0), (-120, 30), (275, -30)])
def test_pose_is_rigid_right_handed_and_looks_where_the_heading_says(yaw, pitch):
    pose = camera.pose_from_heading([1.0, 1.5, 2.0], yaw, pitch)
    assert camera.rigid_mask(pose).all()
    R = pose[:3, :3]
    assert np.linalg.det(R) == pytest.approx(1.0)
    forward = R[:, 2]
    y, p = math.radians(yaw), math.radians(pitch)
    assert forward == pytest.approx([math.sin(y) * math.cos(p), -math.sin(p), math.cos(y) * math.cos(p)])
    assert R[:, 1] @ [0, 1, 0] <= 0  # camera +y points down (or level) in a y-up world


def test_yaw_zero_looks_along_z_and_positive_yaw_turns_left():
    pose = camera.pose_from_heading([0, 0, 0], 0.0)
    assert pose[:3, 2] == pytest.approx([0, 0, 1])
    assert pose[:3, 0] == pytest.approx([-1, 0, 0])  # right is -x when looking along +z, y up
    left = camera.pose_from_heading([0, 0, 0], 30.0)
    assert left[0, 2] > 0  # turned towards +x, which is the camera's left


def test_project_points_agrees_with_opencv():
    rng = np.random.default_rng(0)
    K = camera.intrinsics_from_fov(64, 48, 70.0)
    pose = camera.pose_from_heading([0.3, 1.2, -0.4], 40.0, 15.0)
    pts = camera.backproject_depth(rng.uniform(0.5, 4.0, (48, 64)), K, pose).reshape(-1, 3)
    uv, z = camera.project_points(pts, K, pose)
    w2c = camera.invert_pose(pose)
    rvec, _ = cv2.Rodrigues(w2c[:3, :3])
    ref, _ = cv2.projectPoints(pts, rvec, w2c[:3, 3], K, None)
    assert np.all(z > 0)
    np.testing.assert_allclose(uv, ref[:, 0], atol=1e-6)


def test_backprojected_pixel_centres_project_back_to_pixel_centres():
    K = camera.intrinsics_from_fov(16, 12, 60.0)
    pose = camera.pose_from_heading([0, 1.5, 0], 10.0, 5.0)
    pts = camera.backproject_depth(np.full((12, 16), 2.0), K, pose).reshape(-1, 3)
    uv, z = camera.project_points(pts, K, pose)
    vv, uu = np.mgrid[0:12, 0:16]
    np.testing.assert_allclose(uv, np.stack([uu.ravel() + 0.5, vv.ravel() + 0.5], -1), atol=1e-9)
    np.testing.assert_allclose(z, 2.0)


def test_a_backprojected_grid_projects_back_to_its_block_centres():
    K = camera.intrinsics_from_fov(16, 12, 60.0)
    pose = camera.pose_from_heading([0, 1.5, 0], 10.0, 5.0)
    pts = camera.backproject_depth(np.full((12, 16), 2.0), K, pose, step=3)
    assert pts.shape == (4, 5, 3)  # rows 1, 4, 7, 10; columns 1, 4, 7, 10, 13
    uv, _ = camera.project_points(pts.reshape(-1, 3), K, pose)
    vv, uu = np.mgrid[1:12:3, 1:16:3]
    np.testing.assert_allclose(uv, np.stack([uu.ravel() + 0.5, vv.ravel() + 0.5], -1), atol=1e-9)


def test_opengl_to_opencv_flips_camera_y_and_z():
    gl = np.eye(4)
    cv = camera.opengl_to_opencv(gl)
    assert cv[:3, 1] == pytest.approx([0, -1, 0]) and cv[:3, 2] == pytest.approx([0, 0, -1])
    assert camera.rigid_mask(cv).all()


def test_rigid_mask_is_true_for_rigid_poses_alone_each_fault_found_without_warnings():
    good = camera.pose_from_heading([1.0, 1.5, 2.0], 30.0, 10.0)
    bad = [np.diag([1.0, 1.0, -1.0, 1.0]),  # a reflection
           np.diag([2.0, 1.0, 1.0, 1.0]),  # a scale
           np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]),  # a last row not [0, 0, 0, 1]
           np.full((4, 4), np.nan), np.full((4, 4), 1e300)]  # wild values
    bent = good.copy()
    bent[:3, :3] *= 1 + 2e-4  # off orthonormal by 4e-4: rigid to 1e-3, not to 1e-4
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert camera.rigid_mask(np.stack([good, *bad, good])).tolist() == [True] + [False] * len(bad) + [True]
        assert camera.rigid_mask(bent).tolist() == [False] and camera.rigid_mask(bent, tol=1e-3).tolist() == [True]


def _perturbed(R0: np.ndarray, rng, size: float) -> np.ndarray:
    """R0 @ S with S symmetric positive definite near identity: by the polar decomposition,
    R0 is the nearest rotation to it (Frobenius norm), a closed-form answer."""
    A = rng.normal(0, size, (3, 3))
    return R0 @ (np.eye(3) + (A + A.T) / 2)


def test_a_pose_off_orthonormal_is_orthonormalised_to_the_nearest_rotation():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    for yaw, pitch in ((0, 0), (130, 20), (-75, -30)):
        pose = camera.pose_from_heading([0.5, 1.4, -2.0], yaw, pitch)
        bent = pose.copy()
        bent[:3, :3] = _perturbed(pose[:3, :3], rng, 1e-4)
        fixed, deviation = camera.orthonormalise_pose(bent)
        np.testing.assert_allclose(fixed[:3, :3], pose[:3, :3], atol=1e-12)  # the closed form
        np.testing.assert_allclose(fixed[:3, :3], Rotation.from_matrix(bent[:3, :3]).as_matrix(), atol=1e-12)
        np.testing.assert_array_equal(fixed[:3, 3], bent[:3, 3])
        assert deviation == pytest.approx(np.abs(bent[:3, :3].T @ bent[:3, :3] - np.eye(3)).max())
        assert 1e-5 < deviation < 1e-3
        assert camera.rigid_mask(fixed, tol=1e-12).all()


def test_an_orthonormal_pose_is_kept_bit_for_bit_and_what_is_not_a_rotation_is_refused():
    pose = camera.pose_from_heading([1.0, 1.5, 2.0], 30.0, 10.0)
    kept, deviation = camera.orthonormalise_pose(pose)
    assert deviation < 1e-12 and kept.tobytes() == pose.tobytes()
    bent = pose.copy()
    bent[:3, :3] = _perturbed(pose[:3, :3], np.random.default_rng(1), 3e-2)
    with pytest.raises(ValueError, match="not a rotation"):
        camera.orthonormalise_pose(bent)
    for bad, message in ((np.diag([1.0, 1.0, -1.0, 1.0]), "reflection"), (np.diag([2.0, 1.0, 1.0, 1.0]), "not a rotation"),
                         (np.eye(3), "4x4"), (np.full((4, 4), -np.inf), "non-finite"),
                         (np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]), "last row")):
        with pytest.raises(ValueError, match=message):
            camera.orthonormalise_pose(bad)
