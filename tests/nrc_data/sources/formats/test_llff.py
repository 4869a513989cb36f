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
