"""A view's pixels (sources/formats/pixels.py): undistortion against OpenCV's own forward
distortion, depth in the scaled world with its no-depth values dropped, EXIF-rotated images
checked against their camera, bad files refused or skipped, labels as the record's instances."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from capture_writers import blob_centroid, blob_image, project_opencv, shifted, with_exif_orientation

from nrc_data.sources.formats.pixels import read_view, undistort_to_pinhole
from nrc_data.sources.formats.views import CameraView, Distortion
from nrc_data.sources.imports import ImportReport, IngestError, IngestOptions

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


# --- a view's frame --------------------------------------------------------------------------

def view_of(tmp_path, image_bytes=None, size=(32, 24), **fields):
    """A view of a 32x24 picture (or ``image_bytes``) with the camera K, at (1, 2, 3)."""
    path = Path(tmp_path) / "frame.jpg"
    if image_bytes is None:
        v, u = np.mgrid[0:24, 0:32]
        image_bytes = cv2.imencode(".jpg", np.dstack([u * 7, v * 9, u + v]).astype(np.uint8))[1].tobytes()
    path.write_bytes(image_bytes)
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 3.0]
    Kv = np.array([[30.0, 0, size[0] / 2], [0, 30.0, size[1] / 2], [0, 0, 1]])
    return CameraView("frame.jpg", "seq frame 7", path, Kv, pose, *size, **fields)


def test_depth_is_the_files_values_times_its_scale_and_the_worlds_with_no_depth_values_dropped(tmp_path):
    raw = np.tile(np.array([0, 65535, 1000, 2500], np.uint16), (24, 8))
    cv2.imwrite(str(tmp_path / "d.png"), raw)
    report = ImportReport()
    frame = read_view(view_of(tmp_path, depth=tmp_path / "d.png", depth_scale=1e-3), IngestOptions(scale=2.0), report)
    expected = np.where(raw == 65535, 0, raw.astype(np.float64) * 1e-3 * 2.0)
    np.testing.assert_allclose(frame.depth, expected, rtol=1e-6)
    assert report.depth_invalid == (raw == 65535).sum() == 192 and report.depth_invalid_frames == 1
    np.testing.assert_array_equal(frame.cam2world[:3, 3], [2.0, 4.0, 6.0])
    kept = read_view(view_of(tmp_path, depth=tmp_path / "d.png", depth_scale=1e-3), IngestOptions(depth_invalid=()),
                     ImportReport())
    np.testing.assert_allclose(kept.depth, raw * 1e-3, rtol=1e-6)


def test_an_exif_rotated_image_is_turned_upright_and_its_camera_must_describe_it_so(tmp_path):
    stored = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8))[1].tobytes()
    tagged = with_exif_orientation(stored, 6)  # rotate 90 degrees clockwise to display
    report = ImportReport()
    frame = read_view(view_of(tmp_path, tagged, size=(24, 32)), IngestOptions(), report)
    upright = cv2.imdecode(np.frombuffer(tagged, np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(frame.rgb, upright[..., ::-1])
    assert report.oriented == 1 and frame.rgb.shape == (32, 24, 3)
    with pytest.raises(IngestError, match=r"^seq frame 7: .*frame.jpg is 24x32 once turned upright by its EXIF "
                                          r"orientation 6, but its camera is 32x24: the intrinsics must describe"):
        read_view(view_of(tmp_path, tagged), IngestOptions(), ImportReport())


def test_a_wild_distortion_that_would_leave_the_image_black_is_refused(tmp_path):
    wild = Distortion("OPENCV", np.array([1e10, 0, 0, 0, 0.0]))
    with pytest.raises(IngestError, match=r"^seq frame 7: undistortion leaves (9\d|100)% of the image without source"):
        read_view(view_of(tmp_path, distortion=wild), IngestOptions(), ImportReport())
    report = ImportReport()
    read_view(view_of(tmp_path, distortion=DISTORTION), IngestOptions(), report)
    assert report.undistorted == 1 and 0 <= report.largest_unseen < 0.5  # barrel distortion: every pixel seen


def test_a_frame_whose_file_does_not_decode_is_refused_or_skipped_and_counted(tmp_path):
    good = view_of(tmp_path).image.read_bytes()
    view = view_of(tmp_path, good[: len(good) // 2])
    with pytest.raises(IngestError, match=r"frame.jpg is a damaged JPEG .* \(pass `skip_bad` to skip such frames\)$"):
        read_view(view, IngestOptions(), ImportReport())
    report = ImportReport()
    assert read_view(view, IngestOptions(skip_bad=True), report) is None
    assert report.bad.count == 1 and "seq frame 7" in report.bad.first[0]


def test_label_ids_become_the_records_instances_and_an_unnamed_id_is_refused(tmp_path):
    ids = np.zeros((24, 32), np.uint16)
    ids[:, 10:] = 7
    ids[:4, :4] = 300
    cv2.imwrite(str(tmp_path / "inst.png"), ids)
    known = {7: {"class_id": 2, "class_name": "Chair"}, 300: {"class_id": 1, "class_name": "Bed"}, 9: {}}
    frame = read_view(view_of(tmp_path, labels=tmp_path / "inst.png"), IngestOptions(), ImportReport(), known)
    np.testing.assert_array_equal(frame.inst, ids)
    assert frame.instances == {"7": known[7], "300": known[300]}
    with pytest.raises(IngestError, match="instance id 300 of inst.png is not in its scene's classes.json"):
        read_view(view_of(tmp_path, labels=tmp_path / "inst.png"), IngestOptions(), ImportReport(), {7: known[7]})


def test_a_depth_map_at_twice_the_images_resolution_is_undistorted_on_its_own_grid(tmp_path):
    """Each depth pixel holds its own (column, row) + 1 (mm); undistorted, each reads back where
    OpenCV's lens puts its ray on the map's grid: K with fx, cx, fy, cy doubled."""
    v, u = np.mgrid[0:48, 0:64]
    cv2.imwrite(str(tmp_path / "d.png"), (1 + u + 100 * v).astype(np.uint16))  # decodable back to (u, v)
    frame = read_view(view_of(tmp_path, distortion=DISTORTION, depth=tmp_path / "d.png", depth_scale=1e-3),
                      IngestOptions(), ImportReport())
    read = np.rint(frame.depth * 1000).astype(int) - 1
    K_map = np.diag([2.0, 2.0, 1.0]) @ np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    rays = np.column_stack([(u.ravel() + 0.5 - K_map[0, 2]) / K_map[0, 0], (v.ravel() + 0.5 - K_map[1, 2]) / K_map[1, 1],
                            np.ones(u.size)])
    lens = project_opencv(shifted(K_map, -0.5), *IDENTITY, rays, COEFFS).reshape(48, 64, 2)  # OpenCV pixels
    inside = (lens[..., 0] > 1) & (lens[..., 0] < 62) & (lens[..., 1] > 1) & (lens[..., 1] < 46)
    assert inside.mean() > 0.8 and frame.depth.shape == (48, 64)
    np.testing.assert_allclose(np.stack([read % 100, read // 100], -1)[inside], lens[inside], atol=0.51)  # nearest
