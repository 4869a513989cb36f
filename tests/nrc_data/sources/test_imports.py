"""What every importer shares (sources/imports.py): frames resized with their intrinsics, the
scenes' reports merged, the options' own checks."""

import numpy as np
import pytest

from nrc_data.run.errors import ConfigError
from nrc_data.sources.imports import ImportReport, IngestError, IngestOptions, SourceFrame, resize_frame, to_frames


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


def test_a_depth_map_at_another_resolution_is_resized_with_the_image_where_resize_is_given():
    """rgbd-folder frames of 32x24 images and 64x48 depth: --resize was suggested, then refused
    ("depth is 64x48, image 32x24"). The map's grid is the image's at twice the resolution."""
    K = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    blocks = np.arange(1, 16 * 12 + 1, dtype=np.float32).reshape(12, 16) / 10  # a value per 4x4 block of the map
    depth = np.kron(blocks, np.ones((4, 4), np.float32))  # 64x48: the 2x2 blocks of the 32x24 image, twice over
    frame = SourceFrame("f", np.zeros((24, 32, 3), np.uint8), depth, K, np.eye(4))
    with pytest.raises(IngestError, match=r"^f: depth is 64x48, image 32x24: pass `resize` \(e.g. `resize` 32x24\) to "
                                          "bring both to one size, the depth nearest"):
        list(to_frames([frame], 0, 0, None, ImportReport()))
    (out,) = to_frames([frame], 0, 0, (16, 12), ImportReport())
    np.testing.assert_array_equal(out.depth, blocks)  # each 16x12 pixel: the block it covers
    np.testing.assert_allclose(out.record["K"], [[15.0, 0, 8], [0, 15.0, 6], [0, 0, 1]])
    other = SourceFrame("g", np.zeros((24, 32, 3), np.uint8), np.ones((48, 48), np.float32), K, np.eye(4))
    with pytest.raises(IngestError, match="g: depth is 48x48, image 32x24: it must be registered to the image"):
        list(to_frames([other], 0, 0, (16, 12), ImportReport()))


def test_the_repair_of_poses_is_said_only_past_a_deviation_that_moves_a_point_visibly():
    """50 poses written to 7 digits (off by 1e-6) were said as "orthonormalised 50 pose(s)"."""
    from nrc_data.geometry.camera import orthonormalise_pose
    from nrc_data.sources.imports import VISIBLE_DEVIATION

    rng = np.random.default_rng(0)
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R *= np.sign(np.linalg.det(R))
    pose = np.eye(4)
    pose[:3, :3] = R + rng.normal(0, VISIBLE_DEVIATION / 3, (3, 3))
    repaired, deviation = orthonormalise_pose(pose)
    turned = np.linalg.norm(repaired[:3, :3] - pose[:3, :3], 2)  # the most the repair turns a ray (radians)
    assert 1000 * turned < 0.15 * deviation / VISIBLE_DEVIATION  # at 1000 px: under 0.15 px per VISIBLE_DEVIATION
    quiet, said = ImportReport(), ImportReport()
    for i in range(50):
        quiet.pose(1e-6, f"frame {i}")
        said.pose(1e-6 if i else 3e-4, f"frame {i}")
    assert quiet.orthonormalised == 50 and quiet.lines() == []  # counted (the part keeps it), not said
    assert said.lines() == ["orthonormalised 50 pose(s) to the nearest rotation; largest deviation of R^T R from "
                            "identity 3.0e-04 (frame 0)"]
