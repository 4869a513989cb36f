"""Shared pieces: image sizes from headers, the CameraView contract guard, pose checks."""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture_writers import expect_error

from nrc_data.sources.formats.checks import checked_pose, image_size, number, pose_from_rt, positive_int
from nrc_data.sources.formats.views import CameraView
from nrc_data.sources.imports import IngestError


@pytest.mark.parametrize("suffix, shape, dtype, params", [
    (".png", (17, 23, 3), np.uint8, []),
    (".png", (17, 23), np.uint16, []),
    (".png", (5, 9, 4), np.uint8, []),
    (".jpg", (31, 45, 3), np.uint8, []),
    (".jpg", (31, 45), np.uint8, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]),
    (".bmp", (12, 7, 3), np.uint8, []),
    (".tiff", (12, 7), np.uint16, []),
])
def test_image_size_matches_decoding(tmp_path, suffix, shape, dtype, params):
    path = tmp_path / f"a{suffix}"
    assert cv2.imwrite(str(path), np.random.default_rng(0).integers(0, 200, shape).astype(dtype), params)
    decoded = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image_size(path) == (decoded.shape[1], decoded.shape[0]) == (shape[1], shape[0])


def test_a_jpeg_with_an_app_segment_before_the_frame(tmp_path):
    ok, data = cv2.imencode(".jpg", np.zeros((11, 13, 3), np.uint8))
    data = data.tobytes()
    app1 = b"\xff\xe1" + struct.pack(">H", 2 + 300) + b"Exif\0\0" + b"\xff" * 294  # 0xFF bytes inside
    (tmp_path / "a.jpg").write_bytes(data[:2] + app1 + data[2:])
    assert image_size(tmp_path / "a.jpg") == (13, 11)


def test_unreadable_images(tmp_path):
    expect_error(lambda: image_size(tmp_path / "none.png"), "none.png", "missing")
    (tmp_path / "cut.jpg").write_bytes(b"\xff\xd8\xff\xe0\x00")
    expect_error(lambda: image_size(tmp_path / "cut.jpg"), "cut.jpg", "JPEG")
    (tmp_path / "junk.webp").write_bytes(b"junk")
    expect_error(lambda: image_size(tmp_path / "junk.webp"), "junk.webp", "not an image")


def test_camera_view_guards_the_contract():
    K, pose = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]), np.eye(4)
    view = CameraView("a.png", "v a", Path("a.png"), K, pose, np.int64(64), 48)
    assert type(view.width) is int and view.K.dtype == np.float64
    bad = [dict(K=np.array([[50.0, 1, 32], [0, 50, 24], [0, 0, 1]])), dict(K=-K * [[1], [1], [-1]]),
           dict(cam2world=np.diag([1.0, 1, -1, 1])), dict(cam2world=pose * 2), dict(width=64.0),
           dict(height=0), dict(K=K * np.nan)]
    for change in bad:
        fields = dict(name="a.png", where="v a", image=Path("a.png"), K=K, cam2world=pose, width=64, height=48) | change
        with pytest.raises(IngestError, match="^v a: "):
            CameraView(**fields)


def test_poses_are_repaired_to_rotations_only_when_nearly_rigid_and_say_by_how_much():
    R = cv2.Rodrigues(np.array([0.2, 0.3, -0.1]))[0]
    noisy = R + 1e-5 * np.random.default_rng(0).normal(size=(3, 3))
    pose, deviation = pose_from_rt(noisy, [1, 2, 3], "x")
    assert np.abs(pose[:3, :3].T @ pose[:3, :3] - np.eye(3)).max() < 1e-12
    assert np.abs(pose[:3, :3] - R).max() < 1e-4
    assert deviation == pytest.approx(np.abs(noisy.T @ noisy - np.eye(3)).max())
    assert pose_from_rt(R, [1, 2, 3], "x")[1] < 1e-12
    expect_error(lambda: pose_from_rt(R * 1.02, [0, 0, 0], "x"), "x", "not a rotation")
    expect_error(lambda: pose_from_rt(-R, [0, 0, 0], "x"), "reflection")
    expect_error(lambda: pose_from_rt(R, [0, 0, 2e6], "x"), "x", "farther than 1e+06")
    matrix = np.eye(4)
    matrix[3, 0] = 0.5
    expect_error(lambda: checked_pose(matrix, "y"), "y", "not a rigid transform")
    expect_error(lambda: checked_pose(np.eye(3), "y"), "y", "4x4")


@pytest.mark.parametrize("value", ["128.5", "-4", "0", "", 128.5, 0, True, float("nan"), 65536, 10**400])
def test_positive_int_refuses(value):
    message = expect_error(lambda: positive_int(value, "f", "WIDTH"), "f", "WIDTH")
    assert len(message) < 100


def test_positive_int_accepts():
    for value in ("640", 640.0, np.uint64(640), np.float64(640), 65535):
        assert positive_int(value, "f", "w") in (640, 65535)


@pytest.mark.parametrize("value, fragment", [(1e308, "in (0, 1e+06]"), (0.0, "in (0, 1e+06]"), (float("nan"), "finite"),
                                             (10**400, "401 digits"), ("50", "a number"), (True, "a number")])
def test_numbers_out_of_their_range_are_refused_in_one_line(value, fragment):
    expect_error(lambda: number(value, "f frame 3", "fl_x", 0.0, 1e6, open_low=True), "f frame 3", "fl_x", fragment)
