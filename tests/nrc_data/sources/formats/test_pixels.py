"""undistort_to_pinhole against closed forms: OpenCV's own forward distortion."""

from __future__ import annotations

import cv2
import numpy as np

from capture_writers import blob_centroid, blob_image, project_opencv, shifted

from nrc_data.sources.formats.pixels import undistort_to_pinhole
from nrc_data.sources.formats.views import Distortion

W, H = 160, 120
K = np.array([[120.0, 0, 80.0], [0, 118.0, 60.0], [0, 0, 1]])  # contract pixels
COEFFS = np.array([-0.25, 0.06, 0.001, -0.0015, 0.0])
DISTORTION = Distortion("OPENCV", COEFFS)
IDENTITY = (np.eye(3), np.zeros(3))


def grid_points() -> np.ndarray:
    """Camera-frame points over most of the image, z = 3."""
    x, y = np.meshgrid(np.linspace(-0.5, 0.5, 5), np.linspace(-0.38, 0.38, 4))
    return np.column_stack([x.ravel() * 3, y.ravel() * 3, np.full(x.size, 3.0)])


def test_a_dot_lands_at_the_pinhole_projection():
    X = grid_points()
    distorted = project_opencv(shifted(K, -0.5), *IDENTITY, X, COEFFS)  # where the lens put them
    pinhole = project_opencv(shifted(K, -0.5), *IDENTITY, X)  # where an ideal camera would
    image = blob_image((H, W), distorted)
    out, missing = undistort_to_pinhole(image, K, DISTORTION)
    assert out.shape == image.shape and out.dtype == image.dtype
    for expected in pinhole:
        np.testing.assert_allclose(blob_centroid(out, expected), expected, atol=0.15)
    assert 0 <= missing < 0.2


def test_every_pixel_samples_where_the_lens_put_its_ray():
    """Source pixels hold their own (OpenCV) coordinates; bilinear keeps that exact, so each
    output pixel reads back the source point its contract-pixel centre's ray hits."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    source = np.dstack([u, v])
    out, _ = undistort_to_pinhole(source, K, DISTORTION)
    rays = np.column_stack([(u.ravel() + 0.5 - K[0, 2]) / K[0, 0], (v.ravel() + 0.5 - K[1, 2]) / K[1, 1],
                            np.ones(u.size)])
    expected = project_opencv(shifted(K, -0.5), *IDENTITY, rays, COEFFS).reshape(H, W, 2)
    inside = ((expected[..., 0] > 0) & (expected[..., 0] < W - 1) & (expected[..., 1] > 0)
              & (expected[..., 1] < H - 1))
    assert inside.mean() > 0.8
    error = np.abs(out - expected)[inside]
    assert error.max() < 0.02  # remap's fixed point: 1/32 pixel
    # Without the half-pixel shift to OpenCV's pixels the same check fails: it is sensitive.
    map_x, map_y = cv2.initUndistortRectifyMap(K, COEFFS, None, K, (W, H), cv2.CV_32FC1)
    unshifted = cv2.remap(source, map_x, map_y, cv2.INTER_LINEAR)
    assert np.abs(unshifted - expected)[inside].max() > 0.05


def test_extreme_distortion_leaves_most_pixels_without_source():
    image = np.full((H, W, 3), 200, np.uint8)
    out, missing = undistort_to_pinhole(image, K, Distortion("SIMPLE_RADIAL", np.array([1e10, 0, 0, 0, 0.0])))
    assert missing > 0.5
    assert (out == 0).all(axis=-1).mean() == missing  # no-source pixels are black, the rest not
    _, mild = undistort_to_pinhole(image, K, np.array([-1e-3, 0, 0, 0, 0.0]))
    assert mild == 0.0


def test_no_distortion_is_the_identity():
    image = np.random.default_rng(1).integers(0, 255, (H, W, 3), dtype=np.uint8)
    out, missing = undistort_to_pinhole(image, K, np.zeros(5))
    assert missing == 0.0 and np.array_equal(out, image)
