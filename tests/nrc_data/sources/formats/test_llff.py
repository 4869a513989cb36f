"""LLFF poses_bounds.npy against known cameras and against NeRF's loader."""

from __future__ import annotations

import numpy as np
import pytest

import capture_writers as fixtures
from capture_writers import expect_error, points_in_front, project_contract, project_opencv, shifted

from nrc_data.sources.formats.llff import read_llff

HWF = (48.0, 64.0, 55.0)  # h, w, focal of the images the poses were computed for
NAMES = ["IMG_0001.JPG", "IMG_0002.JPG", "img_0003.jpg", "img_0004.png", "z_0005.png"]  # sorted


@pytest.fixture()
def capture(tmp_path):
    poses = fixtures.orbit_poses(len(NAMES), centre=(0.5, -1.0, 0.2), seed=3)
    bounds = [(1.5 + 0.1 * i, 8.0 + i) for i in range(len(NAMES))]
    fixtures.write_llff(tmp_path, poses, HWF, bounds, NAMES, {"images": (64, 48), "images_4": (16, 12)})
    return tmp_path, poses, bounds


def full_size_truth(pose: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Contract pixels at the poses' size: principal point at the centre (w/2, h/2)."""
    h, w, f = HWF
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    R, t = fixtures.world_to_camera(pose)
    return project_opencv(shifted(K, -0.5), R, t, X) + 0.5


@pytest.mark.parametrize("folder, scale", [("images", 1.0), ("images_4", 0.25)])
def test_views_project_like_the_known_cameras(capture, folder, scale):
    root, poses, bounds = capture
    result = read_llff(root, images=folder)
    assert [v.name for v in result.views] == NAMES
    for view, pose, bound in zip(result.views, poses, bounds):
        X = points_in_front(pose)
        # a pixel-area resize by s maps contract coordinates u to s * u
        np.testing.assert_allclose(project_contract(view.K, view.cam2world, X), full_size_truth(pose, X) * scale,
                                   atol=1e-6)
        assert (view.width, view.height) == (int(64 * scale), int(48 * scale))
        assert view.near_far == bound
    np.testing.assert_array_equal(result.bounds, bounds)
    np.testing.assert_array_equal(result.hwf, np.tile(HWF, (len(NAMES), 1)))


def test_a_camera_looking_along_world_y(tmp_path):
    pose = fixtures.look_at([1.0, 2.0, 3.0], [1.0, 7.0, 3.0])  # forward +y, up +z
    fixtures.write_llff(tmp_path, [pose], HWF, [(1.0, 5.0)], ["a.png"], {"images": (64, 48)})
    # The stored LLFF columns are (down, right, backwards) in the world.
    stored = np.load(tmp_path / "poses_bounds.npy")[0, :15].reshape(3, 5)
    np.testing.assert_allclose(stored[:, :3].T, [[0, 0, -1], [1, 0, 0], [0, -1, 0]], atol=1e-12)
    view = read_llff(tmp_path).views[0]
    np.testing.assert_allclose(view.cam2world[:3, 2], [0, 1, 0], atol=1e-12)  # forward
    np.testing.assert_allclose(view.cam2world[:3, 0], [1, 0, 0], atol=1e-12)  # right
    np.testing.assert_allclose(view.cam2world[:3, 1], [0, 0, -1], atol=1e-12)  # image down = world down
    np.testing.assert_allclose(view.cam2world[:3, 3], [1, 2, 3], atol=1e-12)


def test_same_as_nerfs_loader_then_opengl_to_opencv(capture):
    """NeRF's load_llff.py reorders to OpenGL (right, up, back); negating y and z of that
    must give the reader's OpenCV pose."""
    root = capture[0]
    arr = np.load(root / "poses_bounds.npy")
    poses = arr[:, :-2].reshape([-1, 3, 5]).transpose([1, 2, 0])
    poses = np.concatenate([poses[:, 1:2, :], -poses[:, 0:1, :], poses[:, 2:, :]], 1)
    poses = np.moveaxis(poses, -1, 0)
    for view, gl in zip(read_llff(root).views, poses):
        np.testing.assert_allclose(view.cam2world[:3, :4], gl[:, :4] @ np.diag([1.0, -1.0, -1.0, 1.0]), atol=1e-12)


def test_only_llffs_image_files_count(capture):
    root = capture[0]
    for name in ("notes.txt", "zz.jpeg", "zz.PNG"):  # LLFF takes only *JPG, *jpg, *png
        (root / "images" / name).write_bytes(b"not an image")
    assert [v.name for v in read_llff(root).views] == NAMES


def test_a_downscale_that_is_not_exact(tmp_path):
    """66x50 poses, images_8 at 8x6 (LLFF rounds): fx and fy scale by the real ratios."""
    pose = fixtures.look_at([0, 0, 0], [0, 5, 1])
    fixtures.write_llff(tmp_path, [pose], (50.0, 66.0, 60.0), [(1.0, 9.0)], ["a.png"], {"images_8": (8, 6)})
    view = read_llff(tmp_path, images="images_8").views[0]
    np.testing.assert_allclose(np.diag(view.K)[:2], [60 * 8 / 66, 60 * 6 / 50])
    np.testing.assert_allclose(view.K[:2, 2], [4.0, 3.0])


# --- bad input ------------------------------------------------------------------------------

def test_count_mismatch(capture):
    root = capture[0]
    (root / "images" / "img_0003.jpg").unlink()
    expect_error(lambda: read_llff(root), "poses_bounds.npy", "5 poses", "4 images")


def rewrite(root, change):
    table = np.load(root / "poses_bounds.npy")
    table = change(table)
    np.save(root / "poses_bounds.npy", table)


@pytest.mark.parametrize("change, fragments", [
    (lambda t: t[:, :15], ["N x 17", "(5, 15)"]),
    (lambda t: t.__setitem__((2, 7), np.nan) or t, ["finite", "nan"]),
    (lambda t: t.__setitem__((1, 4), 48.5) or t, ["row 1", "hwf height", "48.5"]),
    (lambda t: t.__setitem__((1, 9), 0.0) or t, ["row 1", "hwf width"]),
    (lambda t: t.__setitem__((0, 14), -55.0) or t, ["row 0", "focal"]),
    (lambda t: t.__setitem__((3, 15), 0.0) or t, ["row 3", "near"]),
    (lambda t: t.__setitem__((3, 16), 1.0) or t, ["row 3", "far"]),
    (lambda t: t.__setitem__((0, slice(0, 3)), t[0, 0:3] * 1.5) or t, ["row 0", "not a rotation"]),
    (lambda t: t.__setitem__((0, 4), 64.0) or t, ["row 0", "64x48", "64x64"]),
])
def test_bad_tables(capture, change, fragments):
    root = capture[0]
    rewrite(root, change)
    expect_error(lambda: read_llff(root), "poses_bounds.npy", *fragments)


def test_missing_files(tmp_path):
    expect_error(lambda: read_llff(tmp_path), "poses_bounds.npy", "missing")
    (tmp_path / "poses_bounds.npy").write_bytes(b"garbage")
    expect_error(lambda: read_llff(tmp_path), "poses_bounds.npy", "not a .npy")
    np.save(tmp_path / "poses_bounds.npy", np.zeros((2, 17)))
    expect_error(lambda: read_llff(tmp_path, images="images_2"), "images_2", "missing")


def test_an_imported_capture_projects_like_its_known_cameras_in_the_scaled_world(capture, tmp_path):
    """images_4 imported with the world scale 2: the camera centres, near and far doubled, the
    projection of doubled world points unchanged."""
    from capture_writers import assert_projects_like, import_shard_verify

    root, poses, bounds = capture
    manifest, frames = import_shard_verify("llff", root, tmp_path, image_dir="images_4", scale=2.0)
    assert manifest["generator"]["scale"] == 2.0 and manifest["generator"]["image_dir"] == "images_4"
    np.testing.assert_allclose(manifest["sources"]["0"]["to_source"], np.diag([0.5, 0.5, 0.5, 1.0]))
    h, w, f = HWF
    K = np.array([[f / 4, 0, w / 8], [0, f / 4, h / 8], [0, 0, 1]])  # a quarter of the poses' images
    for frame, pose, bound in zip(frames, poses, bounds):
        R, t = fixtures.world_to_camera(pose)
        X = points_in_front(pose)
        assert_projects_like(frame, shifted(K, -0.5), R, 2 * t, 2 * X)
        assert frame.record["near_far"] == [2 * bound[0], 2 * bound[1]] and frame.rgb.shape == (12, 16, 3)
    assert [f.record["source"] for f in frames] == NAMES


# --- the COLMAP camera of sparse/0 -----------------------------------------------------------

RADIAL = fixtures.ColmapCamera(1, "SIMPLE_RADIAL", 64, 48, [55.0, 31.2, 24.7, -0.08])  # hwf's size and focal


def simple_radial(camera, pose, X, scale=1.0):
    """COLMAP's SIMPLE_RADIAL written out (x_d = x (1 + k r^2), u = f x_d + cx), its pixels (the
    contract's) scaled by ``scale`` for a downscaled image."""
    R, t = fixtures.world_to_camera(pose)
    Xc = X @ R.T + t
    x, y = Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2]
    f, cx, cy, k = camera.params
    d = 1 + k * (x * x + y * y)
    return np.column_stack([f * x * d + cx, f * y * d + cy]) * scale


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("folder, scale", [("images", 1.0), ("images_4", 0.25)])
def test_the_camera_of_sparse_0_replaces_hwfs_and_projects_like_colmaps_formula(capture, binary, folder, scale):
    root, poses, _ = capture
    writer = fixtures.write_colmap_binary if binary else fixtures.write_colmap_text
    writer(root / "sparse/0", [RADIAL], [])
    result = read_llff(root, images=folder)
    assert result.camera == colmap_camera(RADIAL) and result.camera_file.name == ("cameras.bin" if binary else "cameras.txt")
    for view, pose in zip(result.views, poses):
        X = points_in_front(pose, spread=0.4)
        R, t = fixtures.world_to_camera(view.cam2world)
        got = project_opencv(shifted(view.K, -0.5), R, t, X, view.distortion.coeffs) + 0.5
        np.testing.assert_allclose(got, simple_radial(RADIAL, pose, X, scale), atol=1e-6)
    plain = read_llff(root, images=folder, undistort=False)  # LLFF's own pinhole camera, as before
    assert plain.camera is None and all(v.distortion is None for v in plain.views)
    np.testing.assert_allclose(plain.views[0].K[:2, 2], [32 * scale, 24 * scale])


def colmap_camera(c):
    from nrc_data.sources.formats.colmap_cameras import Camera

    return Camera(c.camera_id, c.model, c.width, c.height, tuple(c.params))


@pytest.mark.parametrize("cameras, fragments", [
    ([RADIAL, fixtures.ColmapCamera(2, "PINHOLE", 64, 48, [55.0, 55.0, 32.0, 24.0])],
     ["cameras.bin: holds 2 cameras", "pass `undistort`"]),
    ([fixtures.ColmapCamera(1, "SIMPLE_RADIAL", 64, 48, [50.0, 32.0, 24.0, -0.1])],
     ["camera 1: a 64x48 camera of focal length 50", "row 0", "focal length 55", "not the camera of the poses"]),
    ([fixtures.ColmapCamera(1, "SIMPLE_RADIAL", 128, 96, [55.0, 64.0, 48.0, -0.1])], ["a 128x96 camera", "64x48"]),
    ([fixtures.ColmapCamera(1, "FOV", 64, 48, [55.0, 55.0, 32.0, 24.0, 0.9])],
     ["camera 1", "FOV, which is not supported"]),
])
def test_a_sparse_model_that_is_not_the_poses_camera_is_refused(capture, cameras, fragments):
    root = capture[0]
    fixtures.write_colmap_binary(root / "sparse/0", cameras, [])
    expect_error(lambda: read_llff(root), *fragments)
    assert read_llff(root, undistort=False).camera is None  # not read at all


def test_an_imported_capture_with_a_distorting_camera_is_undistorted_to_its_pinhole(tmp_path):
    """Dots drawn where the SIMPLE_RADIAL lens puts known points; once imported, each dot lies
    where the frame's record (K, cam2world) projects its point."""
    import cv2
    from capture_writers import blob_centroid, blob_image, import_shard_verify

    camera = fixtures.ColmapCamera(1, "SIMPLE_RADIAL", 160, 120, [120.0, 81.0, 59.0, -0.2])
    poses = fixtures.orbit_poses(3, seed=5)
    fixtures.write_llff(tmp_path / "c", poses, (120.0, 160.0, 120.0), [(1.0, 9.0)] * 3, ["a.png", "b.png", "c.png"], {})
    x, y = np.meshgrid(np.linspace(-0.5, 0.5, 4), np.linspace(-0.33, 0.33, 3))  # dots well apart, to the edges
    grid = np.column_stack([3 * x.ravel(), 3 * y.ravel(), np.full(x.size, 3.0)])  # 3 m in front of the camera
    points = [grid @ pose[:3, :3].T + pose[:3, 3] for pose in poses]
    for name, pose, X in zip("abc", poses, points):
        image = blob_image((120, 160), simple_radial(camera, pose, X) - 0.5)  # OpenCV pixels
        (tmp_path / "c/images").mkdir(exist_ok=True)
        cv2.imwrite(str(tmp_path / f"c/images/{name}.png"), (255 * np.clip(image, 0, 1)).astype(np.uint8))
    fixtures.write_colmap_binary(tmp_path / "c/sparse/0", [camera], [])
    _, frames = import_shard_verify("llff", tmp_path / "c", tmp_path)
    for frame, X in zip(frames, points):
        grey = frame.rgb[..., 0].astype(np.float32)
        for expected in project_contract(np.array(frame.record["K"]), np.array(frame.record["cam2world"]), X) - 0.5:
            np.testing.assert_allclose(blob_centroid(grey, expected), expected, atol=0.3)
