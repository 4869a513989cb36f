"""What every importer shares (sources/imports.py): frames resized with their intrinsics."""

import numpy as np

from nrc_data.sources.imports import SourceFrame, resize_frame


def test_resize_scales_intrinsics_per_axis_and_keeps_depth_values():
    K = np.array([[100.0, 0, 64], [0, 90.0, 48], [0, 0, 1]])
    depth = np.random.default_rng(0).integers(1, 5, (96, 128)).astype(np.float32)
    out = resize_frame(SourceFrame("f", np.zeros((96, 128, 3), np.uint8), depth, K, np.eye(4)), (64, 24))
    assert out.rgb.shape == (24, 64, 3) and out.depth.shape == (24, 64)
    np.testing.assert_allclose(out.K, [[50.0, 0, 32], [0, 22.5, 12], [0, 0, 1]])
    assert set(np.unique(out.depth)) <= set(np.unique(depth))  # nearest: no blended depths
