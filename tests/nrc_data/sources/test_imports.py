"""What every importer shares (sources/imports.py): frames resized with their intrinsics, the
scenes' reports merged, the options' own checks."""

import numpy as np
import pytest

from nrc_data.run.errors import ConfigError
from nrc_data.sources.imports import IngestOptions, SourceFrame, resize_frame


def test_resize_scales_intrinsics_per_axis_and_keeps_depth_values():
    K = np.array([[100.0, 0, 64], [0, 90.0, 48], [0, 0, 1]])
    depth = np.random.default_rng(0).integers(1, 5, (96, 128)).astype(np.float32)
    out = resize_frame(SourceFrame("f", np.zeros((96, 128, 3), np.uint8), depth, K, np.eye(4)), (64, 24))
    assert out.rgb.shape == (24, 64, 3) and out.depth.shape == (24, 64)
    np.testing.assert_allclose(out.K, [[50.0, 0, 32], [0, 22.5, 12], [0, 0, 1]])
    assert set(np.unique(out.depth)) <= set(np.unique(depth))  # nearest: no blended depths


def test_scene_reports_merge_in_scene_order_and_survive_their_part():
    from nrc_data.sources.imports import ImportReport

    a, b = ImportReport(), ImportReport()
    for i in range(2):
        a.missing.add(f"a {i}")
    for i in range(3):
        b.missing.add(f"b {i}")
    a.pose(2e-4, "a 5")
    b.pose(5e-4, "b 1")
    b.depth_invalid, b.depth_invalid_frames = 30, 1
    b.note("world scaled by 2")
    merged = ImportReport().merge(ImportReport.from_dict(a.to_dict())).merge(ImportReport.from_dict(b.to_dict()))
    assert merged.missing.count == 5 and merged.missing.first == ["a 0", "a 1", "b 0"]  # the first three in order
    assert (merged.orthonormalised, merged.largest_deviation, merged.largest_deviation_frame) == (2, 5e-4, "b 1")
    assert merged.dropped() == {"frames_missing": 5, "frames_bad": 0, "frames_lost": 0, "depth_invalid": 30,
                                "depth_out_of_range": 0}
    assert merged.lines()[0] == "skipped 5 frame(s) missing a file, first: a 0; a 1; b 0"
    assert merged.lines()[-1] == "world scaled by 2" and ImportReport().lines() == []


def test_a_frame_order_other_than_natural_or_sorted_is_refused():
    with pytest.raises(ConfigError, match="frame_order.*must be natural or sorted, got 'numeric'"):
        IngestOptions(frame_order="numeric")
    assert IngestOptions(frame_order="sorted").frame_order == "sorted"
