"""IDR / NeuS cameras_sphere.npz against known cameras and cv2.decomposeProjectionMatrix."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import capture_writers as fixtures
from capture_writers import expect_error, project_contract, project_opencv

from nrc_data.sources.formats.idr import read_idr

SIZE = (64, 48)
CENTRE, RADIUS = np.array([0.3, -0.2, 1.1]), 0.7  # the object's bounding sphere in the world
SCALE_MAT = fixtures.scale_matrix(CENTRE, RADIUS * 1.1)  # unit sphere -> a bit more than the object


def K_idr(i: int, skew: float = 0.0) -> np.ndarray:
    """IDR's pixels: centres at integers, so 31.5, 23.5 is the centre of a 64x48 image."""
    return np.array([[60.0 + i, skew, 31.5 + 0.2 * i], [0, 62.0 - i, 23.5 - 0.1 * i], [0, 0, 1]])


def object_points(n: int = 40, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return CENTRE + RADIUS * rng.uniform(0, 1, (n, 1)) ** (1 / 3) * directions


def write(root, n=4, skews=None, scale=2.5, **kwargs):
    poses = fixtures.orbit_poses(n, centre=CENTRE, radius=3.0, seed=5)
    Ks = [K_idr(i, skews[i] if skews else 0.0) for i in range(n)]
    arrays = fixtures.write_idr(root, Ks, poses, SCALE_MAT, SIZE, projective_scale=scale, **kwargs)
    return poses, Ks, arrays


def to_normalised(X: np.ndarray) -> np.ndarray:
    homogeneous = np.column_stack([X, np.ones(len(X))]) @ np.linalg.inv(SCALE_MAT).T
    return homogeneous[:, :3]


@pytest.mark.parametrize("scale", [2.5, -1.7])
def test_views_project_like_the_known_cameras(tmp_path, scale):
    poses, Ks, _ = write(tmp_path, scale=scale)
    capture = read_idr(tmp_path)
    assert [v.name for v in capture.views] == [f"{i:06d}.png" for i in range(4)]
    X = object_points()
    for view, pose, K in zip(capture.views, poses, Ks):
        R, t = fixtures.world_to_camera(pose)
        expected = project_opencv(K, R, t, X) + 0.5  # IDR's pixels are OpenCV's: + 0.5
        np.testing.assert_allclose(project_contract(view.K, view.cam2world, to_normalised(X)), expected, atol=1e-6)
        assert (view.width, view.height) == SIZE
        assert view.mask == tmp_path / "mask" / f"{capture.views.index(view):03d}.png"


def test_same_as_decomposing_independently(tmp_path):
    write(tmp_path)
    npz = np.load(tmp_path / "cameras_sphere.npz")
    for i, view in enumerate(read_idr(tmp_path).views):
        P = (npz[f"world_mat_{i}"] @ npz[f"scale_mat_{i}"])[:3, :4]
        K, R, c = cv2.decomposeProjectionMatrix(P)[:3]
        K = K / K[2, 2]
        np.testing.assert_allclose(view.K[:2, :2], K[:2, :2], atol=1e-9)
        np.testing.assert_allclose(view.K[:2, 2], K[:2, 2] + 0.5, atol=1e-9)
        np.testing.assert_allclose(view.cam2world[:3, :3], R.T, atol=1e-9)
        np.testing.assert_allclose(view.cam2world[:3, 3], c[:3, 0] / c[3, 0], atol=1e-9)


def test_the_unit_sphere_is_the_objects_sphere(tmp_path):
    poses, _, _ = write(tmp_path)
    capture = read_idr(tmp_path)
    # the object lies inside the unit sphere of the views' world
    assert np.linalg.norm(to_normalised(object_points()), axis=1).max() <= 1 / 1.1 + 1e-12
    # the unit sphere's points map, by the returned scale_mats, into the object's world bounds
    rng = np.random.default_rng(2)
    unit = rng.normal(size=(50, 3))
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    for S in capture.scale_mats:
        world = unit @ S[:3, :3].T + S[:3, 3]
        assert (np.abs(world - CENTRE) <= RADIUS * 1.1 + 1e-9).all()
    # and the camera centres go back to where the cameras are in the world
    for view, pose, S in zip(capture.views, poses, capture.scale_mats):
        np.testing.assert_allclose(S[:3, :3] @ view.cam2world[:3, 3] + S[:3, 3], pose[:3, 3], atol=1e-9)
        assert np.linalg.norm(view.cam2world[:3, 3]) > 1  # cameras outside the unit sphere


def test_neus_rays_through_integer_pixels_are_the_contracts_pixel_centres(tmp_path):
    """NeuS: ray of pixel (px, py) = pose R @ K_idr^-1 (px, py, 1); contract: pixel centre
    (px + 0.5, py + 0.5) through K^-1. Same direction."""
    write(tmp_path)
    npz = np.load(tmp_path / "cameras_sphere.npz")
    view = read_idr(tmp_path).views[1]
    K, R, _ = cv2.decomposeProjectionMatrix((npz["world_mat_1"] @ npz["scale_mat_1"])[:3, :4])[:3]
    K = K / K[2, 2]
    px, py = np.meshgrid(np.arange(SIZE[0]), np.arange(SIZE[1]))
    pixels = np.stack([px.ravel(), py.ravel(), np.ones(px.size)])
    neus = R.T @ np.linalg.inv(K) @ pixels
    ours = view.cam2world[:3, :3] @ np.linalg.inv(view.K) @ (pixels + [[0.5], [0.5], [0]])
    neus /= np.linalg.norm(neus, axis=0)
    ours /= np.linalg.norm(ours, axis=0)
    np.testing.assert_allclose(ours, neus, atol=1e-9)
    assert view.K[0, 2] == pytest.approx(31.7 + 0.5)


def test_images_folder_cameras_npz_and_no_masks(tmp_path):
    write(tmp_path, image_dir="images", masks=False, name="cameras.npz")
    capture = read_idr(tmp_path)
    assert len(capture.views) == 4 and all(v.mask is None for v in capture.views)
    assert capture.cameras_file.name == "cameras.npz"


def test_a_tiny_skew_is_dropped(tmp_path):
    write(tmp_path, skews=[1e-4, 0, 0, 0])
    assert read_idr(tmp_path).views[0].K[0, 1] == 0


# --- bad input ------------------------------------------------------------------------------

def rewrite(root, change):
    arrays = dict(np.load(root / "cameras_sphere.npz"))
    change(arrays)
    np.savez(root / "cameras_sphere.npz", **arrays)


def test_an_npz_without_scale_mat(tmp_path):
    write(tmp_path)
    rewrite(tmp_path, lambda a: a.pop("scale_mat_1"))
    expect_error(lambda: read_idr(tmp_path), "cameras_sphere.npz", "no scale_mat_1")


def test_a_projection_that_is_not_invertible(tmp_path):
    write(tmp_path)

    def degenerate(arrays):
        arrays["world_mat_2"][:3, 2] = arrays["world_mat_2"][:3, 0]

    rewrite(tmp_path, degenerate)
    expect_error(lambda: read_idr(tmp_path), "cameras_sphere.npz camera 2", "not invertible")


def test_nan_and_bad_shapes(tmp_path):
    write(tmp_path)
    rewrite(tmp_path, lambda a: a["world_mat_3"].__setitem__((1, 2), np.nan))
    expect_error(lambda: read_idr(tmp_path), "cameras_sphere.npz world_mat_3", "finite", "nan")
    rewrite(tmp_path, lambda a: a.__setitem__("world_mat_3", np.eye(3)))
    expect_error(lambda: read_idr(tmp_path), "cameras_sphere.npz", "world_mat_3", "4x4 or 3x4")


def test_skew_beyond_the_tolerance(tmp_path):
    write(tmp_path, skews=[0, 0.5, 0, 0])
    expect_error(lambda: read_idr(tmp_path), "camera 1", "skew")


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_mirrored_camera(tmp_path, sign):
    """u -> -u (first row negated), with either overall sign: decomposes into a camera facing
    away from the object."""
    write(tmp_path)
    rewrite(tmp_path, lambda a: a.__setitem__("world_mat_0", sign * np.diag([-1.0, 1, 1, 1]) @ a["world_mat_0"]))
    expect_error(lambda: read_idr(tmp_path), "camera 0", "behind the camera", "mirrored")


def test_counts_and_missing_files(tmp_path):
    expect_error(lambda: read_idr(tmp_path), "cameras_sphere.npz", "missing")
    write(tmp_path)
    (tmp_path / "image" / "000002.png").unlink()
    expect_error(lambda: read_idr(tmp_path), "mask", "4 masks but 3 images")
    (tmp_path / "mask" / "002.png").unlink()
    expect_error(lambda: read_idr(tmp_path), "cameras_sphere.npz", "4 world_mat entries but 3 images")
    (tmp_path / "cameras_sphere.npz").write_bytes(b"garbage")
    expect_error(lambda: read_idr(tmp_path), "cameras_sphere.npz", "not an .npz")


def test_an_imported_capture_projects_like_its_known_cameras_with_its_masks_as_instances(tmp_path):
    """The imported world is IDR's normalised one; the manifest's to_source (scale_mat) takes
    it back, and the masks are instance 1 of class Foreground."""
    from capture_writers import import_shard_verify

    poses, Ks, _ = write(tmp_path / "scan24")
    manifest, frames = import_shard_verify("idr", tmp_path / "scan24", tmp_path)
    np.testing.assert_allclose(manifest["sources"]["0"]["to_source"], SCALE_MAT, atol=1e-12)
    assert manifest["classes"] == {"1": "Foreground"}
    X = object_points()
    for i, (frame, pose, K) in enumerate(zip(frames, poses, Ks)):
        R, t = fixtures.world_to_camera(pose)
        # a point of the source world X is to_source^-1 X in the imported world
        got = project_contract(np.array(frame.record["K"]), np.array(frame.record["cam2world"]), to_normalised(X))
        np.testing.assert_allclose(got, project_opencv(K, R, t, X) + 0.5, atol=1e-6)
        mask = cv2.imread(str(tmp_path / "scan24" / "mask" / f"{i:03d}.png"), cv2.IMREAD_GRAYSCALE)
        np.testing.assert_array_equal(frame.inst, (mask > 127).astype(np.uint16))
        assert frame.record["instances"] == {"1": {"class_id": 1, "class_name": "Foreground"}}
