"""ScanNet SensReader exports against known cameras; colour resampled onto the depth grid."""

from __future__ import annotations

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

import capture_writers as fixtures
from capture_writers import blob_centroid, blob_image, expect_error, points_in_front, project_contract, project_opencv

from nrc_data.sources.formats.pixels import resample_to_grid
from nrc_data.sources.formats.scannet import read_scannet

# ScanNet's pixels (centres at integers); values exact in float32 and in '%f'.
K_COLOUR = np.array([[116.25, 0, 64.25], [0, 116.5, 48.5], [0, 0, 1]])
K_DEPTH = np.array([[57.75, 0, 31.5], [0, 57.5, 23.75], [0, 0, 1]])
COLOUR_SIZE, DEPTH_SIZE = (130, 97), (64, 48)
# (cos, sin) pairs with two decimals: rotations built from them are exact in '%f'.
PAIRS = [(0.6, 0.8), (0.8, -0.6), (0.28, 0.96), (-0.96, 0.28), (0.0, 1.0), (1.0, 0.0)]


def exact_pose(i: int) -> np.ndarray:
    """An orthonormal cam2world whose entries have at most 4 decimals."""
    (ca, sa), (cb, sb) = PAIRS[i % 6], PAIRS[(i // 2 + 1) % 6]
    Rz = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, cb, -sb], [0, sb, cb]])
    pose = np.eye(4)
    pose[:3, :3] = Rz @ Rx
    pose[:3, 3] = [0.25 * i, -1.5 + 0.125 * i, 1.375]
    return pose


POSES = [exact_pose(i) for i in range(12)]


@pytest.fixture()
def scene(tmp_path):
    fixtures.write_scannet(tmp_path, POSES, K_COLOUR, K_DEPTH, COLOUR_SIZE, DEPTH_SIZE, lost=(5,))
    return tmp_path


def test_frames_in_numeric_order_and_lost_ones_skipped(scene):
    capture = read_scannet(scene)
    assert [v.name for v in capture.views] == [f"color/{i}.jpg" for i in (0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11)]
    assert capture.skipped == ["5"]
    assert capture.views[-1].image == scene / "color" / "11.jpg"


def test_views_project_like_the_known_depth_camera(scene):
    for view in read_scannet(scene).views:
        number = int(view.name.split("/")[1].split(".")[0])
        pose = POSES[number]
        X = points_in_front(pose, seed=number)
        R, t = fixtures.world_to_camera(pose)
        expected = project_opencv(K_DEPTH, R, t, X) + 0.5  # ScanNet's pixels are OpenCV's
        np.testing.assert_allclose(project_contract(view.K, view.cam2world, X), expected, atol=1e-6)
        assert (view.width, view.height) == DEPTH_SIZE


def test_colour_camera_depth_files_and_scale(scene):
    capture = read_scannet(scene)
    np.testing.assert_array_equal(capture.K_colour[:2, 2], K_COLOUR[:2, 2] + 0.5)
    assert capture.colour_size == COLOUR_SIZE and capture.depth_size == DEPTH_SIZE
    view = capture.views[2]
    raw = cv2.imread(str(view.depth), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == DEPTH_SIZE[::-1]
    metres = raw.astype(np.float32) * view.depth_scale
    assert metres[-1, 0] == pytest.approx(1.52) and metres[0, 0] == 0


def test_resampling_samples_each_depth_pixels_ray(scene):
    """Colour pixels hold their own ScanNet coordinates; after resampling each depth pixel
    must hold the colour coordinate of its ray, K_colour K_depth^-1 (u, v, 1)."""
    capture = read_scannet(scene)
    v, u = np.mgrid[0:COLOUR_SIZE[1], 0:COLOUR_SIZE[0]].astype(np.float32)
    out = resample_to_grid(np.dstack([u, v]), capture.K_colour, capture.views[0].K, capture.depth_size)
    assert out.shape == (DEPTH_SIZE[1], DEPTH_SIZE[0], 2)
    vd, ud = np.mgrid[0:DEPTH_SIZE[1], 0:DEPTH_SIZE[0]].astype(np.float64)
    rays = np.stack([ud.ravel(), vd.ravel(), np.ones(ud.size)])
    expected = (K_COLOUR @ np.linalg.inv(K_DEPTH) @ rays)[:2].T.reshape(DEPTH_SIZE[1], DEPTH_SIZE[0], 2)
    inside = ((expected[..., 0] > 0) & (expected[..., 0] < COLOUR_SIZE[0] - 1) & (expected[..., 1] > 0)
              & (expected[..., 1] < COLOUR_SIZE[1] - 1))
    assert inside.mean() > 0.9
    assert np.abs(out - expected)[inside].max() < 0.02  # warpPerspective's fixed point: 1/32
    # Treating the contract's K as OpenCV's (no half-pixel shift) is off by ~0.5 px: sensitive.
    wrong = cv2.warpPerspective(np.dstack([u, v]), capture.K_colour @ np.linalg.inv(capture.views[0].K),
                                DEPTH_SIZE, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    assert np.abs(wrong - expected)[inside].max() > 0.3


def test_a_point_seen_in_colour_lands_at_its_depth_projection(scene):
    capture = read_scannet(scene)
    X = np.array([[0.3, -0.2, 2.0], [-0.5, 0.3, 3.0], [0.0, 0.0, 2.5], [0.6, 0.35, 2.2]])  # camera frame
    colour_uv = project_opencv(K_COLOUR, np.eye(3), np.zeros(3), X)
    depth_uv = project_opencv(K_DEPTH, np.eye(3), np.zeros(3), X)
    colour = blob_image(COLOUR_SIZE[::-1], colour_uv, sigma=2.5)
    out = resample_to_grid(colour, capture.K_colour, capture.views[0].K, capture.depth_size)
    for expected in depth_uv:
        np.testing.assert_allclose(blob_centroid(out, expected, radius=4), expected, atol=0.1)


# --- bad input ------------------------------------------------------------------------------

def test_a_missing_pose_or_depth_is_a_missing_frame(scene):
    (scene / "pose" / "7.txt").unlink()
    (scene / "depth" / "10.png").unlink()
    capture = read_scannet(scene)
    assert capture.missing == [f"{scene} frame 7: {scene / 'pose/7.txt'} missing",
                               f"{scene} frame 10: {scene / 'depth/10.png'} missing"]
    assert [v.name for v in capture.views][-2:] == ["color/9.jpg", "color/11.jpg"]


def test_bad_intrinsics(scene):
    path = scene / "intrinsic" / "intrinsic_depth.txt"
    text = path.read_text()
    path.write_text(text.replace("57.750000", "nan", 1))
    expect_error(lambda: read_scannet(scene), "intrinsic_depth.txt", "finite")
    path.write_text(text.replace("0.000000", "0.500000", 1))  # a skew
    expect_error(lambda: read_scannet(scene), "intrinsic_depth.txt", "no skew")
    path.write_text("\n".join(text.splitlines()[:3]))
    expect_error(lambda: read_scannet(scene), "intrinsic_depth.txt", "4 rows of 4")
    path.unlink()
    expect_error(lambda: read_scannet(scene), "intrinsic_depth.txt", "missing")


def test_colour_exported_resized(tmp_path):
    fixtures.write_scannet(tmp_path, POSES[:3], K_COLOUR, K_DEPTH, (64, 48), DEPTH_SIZE)
    expect_error(lambda: read_scannet(tmp_path), "intrinsic_color.txt", "principal point", "64x48")


def test_a_pose_that_is_not_rigid_and_a_name_that_is_not_a_number(scene):
    (scene / "pose" / "3.txt").write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    expect_error(lambda: read_scannet(scene), "pose/3.txt", "not a rotation")
    (scene / "pose" / "3.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    expect_error(lambda: read_scannet(scene), "pose/3.txt", "4 rows of 4")
    (scene / "color" / "frame.jpg").write_bytes(b"")
    expect_error(lambda: read_scannet(scene), "frame.jpg", "frame number")


def test_extrinsics_that_are_not_identity_and_all_frames_lost(tmp_path):
    fixtures.write_scannet(tmp_path, POSES[:3], K_COLOUR, K_DEPTH, COLOUR_SIZE, DEPTH_SIZE, lost=(0, 1, 2))
    expect_error(lambda: read_scannet(tmp_path), "pose", "no frame has a valid pose", "3 lost")
    (tmp_path / "intrinsic" / "extrinsic_depth.txt").write_text("1 0 0 0.05\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    expect_error(lambda: read_scannet(tmp_path), "extrinsic_depth.txt", "not identity")


def test_frames_of_different_sizes(scene):
    fixtures.write_image(scene / "color" / "4.jpg", 120, 90)
    expect_error(lambda: read_scannet(scene), "color/4.jpg", "120x90", "130x97")


def test_an_imported_export_projects_like_its_depth_camera_with_its_depth_in_metres(scene, tmp_path):
    """Lost frame 5 skipped and counted; a 65535 reading (no depth) dropped and counted; the
    colour image on the depth grid; depth in metres where the writer put it."""
    from capture_writers import assert_projects_like, import_shard_verify

    from nrc_data.contract.reader import FrameReader
    from nrc_data.sources.formats import ingest
    from nrc_data.sources.imports import IngestOptions

    depth = cv2.imread(str(scene / "depth" / "3.png"), cv2.IMREAD_UNCHANGED)
    depth[-3:, :5] = 65535
    cv2.imwrite(str(scene / "depth" / "3.png"), depth)
    manifest, frames = import_shard_verify("scannet", scene, tmp_path)
    assert manifest["sources"]["0"]["dropped"] == {"depth_invalid": 15, "depth_out_of_range": 0, "frames_bad": 0,
                                                   "frames_lost": 1, "frames_missing": 0}
    assert [f.record["source"] for f in frames] == [f"color/{i}.jpg" for i in (0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11)]
    for frame in frames:
        i = int(frame.record["source"][6:-4])
        R, t = fixtures.world_to_camera(POSES[i])
        assert_projects_like(frame, K_DEPTH, R, t, points_in_front(POSES[i], seed=i))
        assert frame.rgb.shape == (DEPTH_SIZE[1], DEPTH_SIZE[0], 3)
        expected = np.full(DEPTH_SIZE[::-1], (1500 + 10 * i) / 1000.0)
        expected[: DEPTH_SIZE[1] // 4] = 0  # the writer's band without depth
        if i == 3:
            expected[-3:, :5] = 0
        np.testing.assert_allclose(frame.depth, expected, atol=1e-9)
    _, report = ingest("scannet", scene, tmp_path / "again", IngestOptions(depth_invalid=()))
    assert report.depth_invalid == report.depth_dropped == 0  # told 65535 is a reading: 65.535 m, as the issue met it
    with FrameReader(tmp_path / "again") as reader:
        row = next(r for r in pq.read_table(tmp_path / "again/frames.parquet").to_pylist() if r["t"] == 3)
        np.testing.assert_allclose(reader.frame(row).depth[-3:, :5], 65.535)
