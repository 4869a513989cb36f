"""COLMAP text and binary models against known cameras."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

import capture_writers as fixtures
from capture_writers import (ColmapCamera, ColmapImage, expect_error, points_in_front, project_contract, project_opencv,
                             shifted)

from nrc_data.sources.formats.colmap import list_video, read_colmap
from nrc_data.sources.formats.pixels import read_view
from nrc_data.sources.imports import ImportReport, IngestOptions


ONE_FOCAL = ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "SIMPLE_FISHEYE")


def truth_K(camera: ColmapCamera) -> np.ndarray:
    """K from the params as COLMAP defines them (its pixels are the contract's)."""
    p = camera.params
    if camera.model in ONE_FOCAL:
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    else:
        fx, fy, cx, cy = p[:4]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def truth_distortion(camera: ColmapCamera) -> tuple[bool, np.ndarray]:
    """(fisheye, OpenCV's coefficients) of a camera, from the parameters' order in COLMAP's
    models.h: OpenCV's standard model's (k1, k2, p1, p2[, k3, k4, k5, k6]), or cv2.fisheye's
    (k1, k2, k3, k4)."""
    p, model = list(camera.params), camera.model
    standard = {"SIMPLE_PINHOLE": [], "PINHOLE": [], "SIMPLE_RADIAL": p[3:4], "RADIAL": p[3:5], "OPENCV": p[4:8],
                "FULL_OPENCV": p[4:12]}
    fisheye = {"OPENCV_FISHEYE": p[4:8], "SIMPLE_RADIAL_FISHEYE": p[3:4], "RADIAL_FISHEYE": p[3:5],
               "SIMPLE_FISHEYE": [], "FISHEYE": []}
    coeffs = standard.get(model, fisheye.get(model))
    n = 4 if model in fisheye else max(5, len(coeffs))
    return model in fisheye, np.array(coeffs + [0.0] * (n - len(coeffs)))


def colmap_project(camera: ColmapCamera, R, t, X) -> np.ndarray:
    """COLMAP's ImgFromCam (src/colmap/sensor/models.h) written out: its pixels."""
    Xc = X @ R.T + t
    u, v = Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2]
    p = camera.params
    k1 = k2 = p1 = p2 = 0.0
    if camera.model == "SIMPLE_RADIAL":
        k1 = p[3]
    elif camera.model == "RADIAL":
        k1, k2 = p[3], p[4]
    elif camera.model == "OPENCV":
        k1, k2, p1, p2 = p[4:8]
    r2 = u * u + v * v
    radial = k1 * r2 + k2 * r2 * r2
    du = u * radial + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
    dv = v * radial + 2 * p2 * u * v + p1 * (r2 + 2 * v * v)
    K = truth_K(camera)
    return np.column_stack([K[0, 0] * (u + du) + K[0, 2], K[1, 1] * (v + dv) + K[1, 2]])


@pytest.fixture()
def scene(tmp_path):
    cameras, images, poses = fixtures.colmap_scene()
    fixtures.write_colmap_capture(tmp_path, cameras, images)
    return tmp_path, cameras, images, poses


@pytest.mark.parametrize("fmt", ["binary", "text"])
def test_views_project_like_the_known_cameras(scene, fmt):
    root, cameras, images, poses = scene
    model = read_colmap(root, fmt=fmt)
    assert model.binary == (fmt == "binary")
    by_id = {c.camera_id: c for c in cameras}
    truth = {im.name: (im, pose) for im, pose in zip(images, poses)}
    assert [v.name for v in model.views] == sorted(truth)  # ids scrambled, names sorted
    for view in model.views:
        image, pose = truth[view.name]
        camera = by_id[image.camera_id]
        X = points_in_front(pose, seed=len(view.name))
        expected = project_opencv(shifted(truth_K(camera), -0.5), image.R, image.t, X) + 0.5
        np.testing.assert_allclose(project_contract(view.K, view.cam2world, X), expected, atol=1e-6)
        assert (view.width, view.height) == (camera.width, camera.height)
        assert view.image == root / "images" / view.name and view.image.is_file()
        np.testing.assert_allclose(view.cam2world[:3, 3], pose[:3, 3], atol=1e-9)


def test_distortion_maps_to_opencv_coefficients(scene):
    """OpenCV's projection with the reader's K and coefficients = COLMAP's own formula."""
    root, cameras, images, poses = scene
    by_id = {c.camera_id: c for c in cameras}
    views = {v.name: v for v in read_colmap(root).views}
    models_seen = set()
    for image, pose in zip(images, poses):
        camera, view = by_id[image.camera_id], views[image.name]
        models_seen.add(camera.model)
        if camera.model in ("SIMPLE_PINHOLE", "PINHOLE"):
            assert view.distortion is None
            continue
        assert view.distortion.model == camera.model
        R, t = fixtures.world_to_camera(view.cam2world)
        X = points_in_front(pose, spread=0.4)
        got = project_opencv(shifted(view.K, -0.5), R, t, X, view.distortion.coeffs) + 0.5
        np.testing.assert_allclose(got, colmap_project(camera, image.R, image.t, X), atol=1e-6)
    assert models_seen == {"SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"}


# --- camera models: COLMAP's own (pycolmap), undone by OpenCV ---------------------------------

# One camera of each imported model, parameters in COLMAP's order (doc/cameras.rst, models.h).
IMPORTED = {"SIMPLE_PINHOLE": [100.0, 80.0, 60.0], "PINHOLE": [100.0, 104.0, 81.0, 59.0],
            "SIMPLE_RADIAL": [100.0, 80.0, 60.0, -0.1], "RADIAL": [100.0, 80.0, 60.0, -0.1, 0.02],
            "OPENCV": [100.0, 104.0, 81.0, 59.0, -0.1, 0.02, 0.003, -0.002],
            "OPENCV_FISHEYE": [90.0, 92.0, 81.0, 59.0, 0.05, -0.02, 0.004, -0.001],
            "FULL_OPENCV": [100.0, 104.0, 81.0, 59.0, -0.1, 0.02, 0.003, -0.002, 0.004, 0.05, -0.01, 0.003],
            "SIMPLE_RADIAL_FISHEYE": [90.0, 80.0, 60.0, 0.04], "RADIAL_FISHEYE": [90.0, 80.0, 60.0, 0.04, -0.01],
            "SIMPLE_FISHEYE": [90.0, 80.0, 60.0], "FISHEYE": [90.0, 93.0, 81.0, 59.0]}


def test_the_camera_models_are_colmaps():
    """Ids, names and parameters as COLMAP's own library has them; every model it has is known."""
    import pycolmap

    from nrc_data.sources.formats.colmap_cameras import MODELS

    theirs = {m.value: name for name, m in pycolmap.CameraModelId.__members__.items() if m.value >= 0}
    assert {m.model_id: m.name for m in MODELS} == theirs
    for m in MODELS:
        camera = pycolmap.Camera(model=m.name, width=160, height=120)
        assert tuple(camera.params_info.replace(" ", "").split(",")) == m.params
    assert {m.name for m in MODELS if m.lens} == set(IMPORTED)


def opencv_pixels(K: np.ndarray, distortion, Xc: np.ndarray) -> np.ndarray:
    """OpenCV's projection (projectPoints, its fisheye one for a fisheye) of camera points Xc
    (N, 3) with the contract's K: contract pixels."""
    K_cv, zero = shifted(K, -0.5), np.zeros(3)
    points = Xc.reshape(-1, 1, 3).astype(np.float64)
    if distortion is None:
        uv, _ = cv2.projectPoints(points, zero, zero, K_cv, None)
    elif distortion.fisheye:
        uv, _ = cv2.fisheye.projectPoints(points, zero, zero, K_cv, distortion.coeffs)
    else:
        uv, _ = cv2.projectPoints(points, zero, zero, K_cv, distortion.coeffs)
    return uv.reshape(-1, 2) + 0.5


def camera_points(n: int = 40, max_angle: float = 50.0, seed: int = 0) -> np.ndarray:
    """(n, 3) camera-frame points up to ``max_angle`` degrees off the optical axis, 1-5 m away."""
    rng = np.random.default_rng(seed)
    theta = np.radians(rng.uniform(0, max_angle, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    rays = np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    return rays * rng.uniform(1.0, 5.0, n)[:, None]


@pytest.mark.parametrize("model", sorted(IMPORTED))
def test_each_model_read_projects_through_opencv_where_colmap_projects(model):
    """The reader's K and coefficients, put through OpenCV's distortion functions, give the
    pixels COLMAP's own projection (pycolmap's img_from_cam) gives: the parameters' mapping."""
    import pycolmap

    from nrc_data.sources.formats.colmap_cameras import Camera, intrinsics

    params = IMPORTED[model]
    K, distortion = intrinsics(Camera(1, model, 160, 120, tuple(params)), "test")
    assert (distortion is None) == (model in ("SIMPLE_PINHOLE", "PINHOLE"))
    assert distortion is None or distortion.fisheye == ("FISHEYE" in model)
    Xc = camera_points()
    colmaps = pycolmap.Camera(model=model, width=160, height=120, params=params).img_from_cam(Xc)
    np.testing.assert_allclose(opencv_pixels(K, distortion, Xc), colmaps, atol=1e-6)


def test_text_and_binary_give_identical_views(scene):
    root = scene[0]
    a, b = read_colmap(root, fmt="binary").views, read_colmap(root, fmt="text").views
    assert len(a) == len(b) == 6
    for x, y in zip(a, b):
        assert (x.name, x.image, x.width, x.height) == (y.name, y.image, y.width, y.height)
        np.testing.assert_allclose(x.K, y.K, rtol=0, atol=1e-12)
        np.testing.assert_allclose(x.cam2world, y.cam2world, rtol=0, atol=1e-12)
        assert (x.distortion is None) == (y.distortion is None)
        if x.distortion is not None:
            assert x.distortion.model == y.distortion.model
            np.testing.assert_array_equal(x.distortion.coeffs, y.distortion.coeffs)


def test_auto_prefers_binary_and_finds_the_model_folder(tmp_path):
    cameras, images, _ = fixtures.colmap_scene()
    fixtures.write_colmap_capture(tmp_path, cameras, images, model_dir="sparse", binary=False)
    model = read_colmap(tmp_path)
    assert not model.binary and model.model_dir == tmp_path / "sparse"
    fixtures.write_colmap_binary(tmp_path / "sparse", cameras, images)
    assert read_colmap(tmp_path).binary
    fixtures.write_colmap_binary(tmp_path / "sparse" / "2", cameras, images[:2])
    model = read_colmap(tmp_path)  # a numbered model goes before sparse/ itself
    assert model.binary and model.model_dir == tmp_path / "sparse" / "2" and len(model.views) == 2


# --- several models -------------------------------------------------------------------------

def several_models(root, sizes: dict[str, int], binary=True):
    """A capture whose sparse/<name> holds the first ``sizes[name]`` images of colmap_scene."""
    cameras, images, _ = fixtures.colmap_scene()
    fixtures.write_colmap_capture(root, cameras, images, model_dir="sparse/0", binary=binary, text=not binary)
    for name, n in sizes.items():
        writer = fixtures.write_colmap_binary if binary else fixtures.write_colmap_text
        writer(root / "sparse" / name, cameras, images[:n])


@pytest.mark.parametrize("binary", [True, False])
def test_the_largest_of_several_models_is_read_and_said_with_the_others_sizes(tmp_path, binary):
    """COLMAP's mapper numbers models as it starts them: sparse/0 is not always the largest."""
    several_models(tmp_path, {"0": 2, "1": 5, "2": 3, "10": 4}, binary)
    model = read_colmap(tmp_path)
    assert model.model_dir == tmp_path / "sparse" / "1" and len(model.views) == 5  # was sparse/0's 2
    assert model.notes == ["read sparse/1 (5 images), the largest of 4 models (sparse/0: 2, sparse/2: 3, "
                           "sparse/10: 4); `colmap_model` N reads sparse/N"]
    chosen = read_colmap(tmp_path, model=0)
    assert chosen.model_dir == tmp_path / "sparse" / "0" and len(chosen.views) == 2 and chosen.notes == []
    listing = list_video(tmp_path, tmp_path, IngestOptions())
    assert listing.notes == model.notes and len(listing.views) == 5


def test_models_of_as_many_images_give_the_lowest_number_and_folders_without_one_are_passed_over(tmp_path):
    several_models(tmp_path, {"0": 2, "3": 4, "1": 4, "2": 1})
    (tmp_path / "sparse" / "7").mkdir()  # no model in it
    (tmp_path / "sparse" / "notes").mkdir()
    fixtures.write_colmap_binary(tmp_path / "sparse" / "geo", *fixtures.colmap_scene()[:2])  # not a number
    model = read_colmap(tmp_path)
    assert model.model_dir == tmp_path / "sparse" / "1"
    assert model.notes[0].startswith("read sparse/1 (4 images), the largest of 4 models (sparse/0: 2, sparse/2: 1, "
                                     "sparse/3: 4)")


def test_one_numbered_model_says_nothing(tmp_path):
    cameras, images, _ = fixtures.colmap_scene()
    fixtures.write_colmap_capture(tmp_path, cameras, images)
    assert read_colmap(tmp_path).notes == []


def test_the_pose_is_the_inverse_of_world_to_camera(tmp_path):
    """A camera at (1, 2, 3) looking along world +y: forward +y, centre (1, 2, 3)."""
    pose = fixtures.look_at([1, 2, 3], [1, 10, 3])
    R, t = fixtures.world_to_camera(pose)
    cameras = [ColmapCamera(1, "PINHOLE", 64, 48, [50, 50, 32, 24])]
    fixtures.write_colmap_capture(tmp_path, cameras, [ColmapImage(1, R, t, 1, "a.png")])
    view = read_colmap(tmp_path).views[0]
    np.testing.assert_allclose(view.cam2world[:3, 3], [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(view.cam2world[:3, 2], [0, 1, 0], atol=1e-12)  # forward
    np.testing.assert_allclose(view.cam2world[:3, 1], [0, 0, -1], atol=1e-12)  # image down = world down
    assert np.linalg.det(view.cam2world[:3, :3]) == pytest.approx(1.0)
    # the world origin-to-camera offset, X_c = R X_w + t, seen from the view
    np.testing.assert_allclose(np.linalg.inv(view.cam2world)[:3, 3], t, atol=1e-12)


def distorted_pixels(camera: ColmapCamera, R, t, X) -> np.ndarray:
    """Where the lens puts world points X (N, 3), by OpenCV's own functions (projectPoints with
    the full coefficient vector; cv2.fisheye.projectPoints for a fisheye): OpenCV pixels."""
    fisheye, coeffs = truth_distortion(camera)
    K_cv = shifted(truth_K(camera), -0.5)
    rvec, _ = cv2.Rodrigues(R)
    points = X.reshape(-1, 1, 3).astype(np.float64)
    if fisheye:
        uv, _ = cv2.fisheye.projectPoints(points, rvec, t, K_cv, coeffs)
    else:
        uv, _ = cv2.projectPoints(points, rvec, t, K_cv, coeffs)
    return uv.reshape(-1, 2)


def dots_capture(root, models: list[str]) -> tuple[dict, dict]:
    """A 160x120 image per camera model of dots where its lens puts known points (a grid 3 m in
    front, reaching towards the pinhole view's edges); {name: camera}, {name: (R, t, X)}."""
    cameras, truth = [], {}
    poses = fixtures.orbit_poses(len(models), seed=3)
    x, y = np.meshgrid(np.linspace(-0.55, 0.55, 4), np.linspace(-0.45, 0.45, 3))
    grid = np.column_stack([3 * x.ravel(), 3 * y.ravel(), np.full(x.size, 3.0)])
    for i, (model, pose) in enumerate(zip(models, poses)):
        camera = ColmapCamera(i + 1, model, 160, 120, IMPORTED[model])
        R, t = fixtures.world_to_camera(pose)
        X = grid @ pose[:3, :3].T + pose[:3, 3]
        name = f"{model.lower()}.png"
        image = fixtures.blob_image((120, 160), distorted_pixels(camera, R, t, X))
        (root / "images").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / "images" / name), (255 * np.clip(image, 0, 1)).astype(np.uint8))
        cameras.append(camera)
        truth[name] = (camera, R, t, X)
    images = [ColmapImage(i + 1, R, t, camera.camera_id, name) for i, (name, (camera, R, t, _)) in enumerate(truth.items())]
    fixtures.write_colmap_binary(root / "sparse" / "0", cameras, images)
    return truth


def dot_errors(frame, X: np.ndarray) -> np.ndarray:
    """(N,) pixel distances from each dot's centroid in an imported frame to where its record's
    pinhole camera projects the dot's point."""
    expected = project_contract(np.array(frame.record["K"]), np.array(frame.record["cam2world"]), X) - 0.5
    grey = frame.rgb[..., 0].astype(np.float32)
    return np.array([np.linalg.norm(fixtures.blob_centroid(grey, e) - e) for e in expected])


def test_each_model_undistorted_puts_the_dots_where_its_pinhole_projects_them(tmp_path):
    """Dots drawn where each lens puts known points (OpenCV's own distortion functions, from
    COLMAP's parameter order); once imported, each lies where the frame's record (K, cam2world)
    projects its point: the undistorted image is that pinhole camera's."""
    from capture_writers import import_shard_verify

    models = [m for m in IMPORTED if m not in ("SIMPLE_PINHOLE", "PINHOLE")]
    truth = dots_capture(tmp_path / "c", models)
    _, frames = import_shard_verify("colmap", tmp_path / "c", tmp_path)
    assert sorted(f.record["source"] for f in frames) == sorted(truth)
    for frame in frames:
        camera, R, t, X = truth[frame.record["source"]]
        before = np.linalg.norm(distorted_pixels(camera, R, t, X) - project_opencv(shifted(truth_K(camera), -0.5),
                                                                                    R, t, X), axis=1)
        after = dot_errors(frame, X)
        assert after.max() < 0.3 < before.max(), (camera.model, before.max(), after.max())


# --- COLMAP 3.12's rigs and frames ----------------------------------------------------------

def colmaps_cam2world(reconstruction) -> dict[str, np.ndarray]:
    """{image name: (4, 4) cam2world} as COLMAP poses each image."""
    return {im.name: np.linalg.inv(np.vstack([im.cam_from_world().matrix(), [0, 0, 0, 1]]))
            for im in reconstruction.images.values()}


@pytest.mark.parametrize("binary", [True, False])
def test_the_images_of_a_rig_are_posed_as_colmap_poses_them_and_the_rigs_said(tmp_path, binary):
    reconstruction = fixtures.colmap_rig_capture(tmp_path, binary)
    model = read_colmap(tmp_path)
    truth = colmaps_cam2world(reconstruction)
    assert sorted(v.name for v in model.views) == sorted(truth) and len(truth) == 12
    for view in model.views:
        np.testing.assert_allclose(view.cam2world, truth[view.name], atol=1e-9)
    assert model.notes == ["posed by their frames' rig poses and their cameras' in the rig: rig 1 of cameras 1, 2 "
                           "(3 frames); rig 2 of cameras 3, 4 (3 frames); one video, its images in name order"]


@pytest.mark.parametrize("binary", [True, False])
def test_an_image_entry_that_disagrees_with_its_frame_is_posed_by_the_frame_as_colmap_reads_it(tmp_path, binary):
    """A tool that rewrote the images' poses and left frames.* as they were: COLMAP (its
    reader, pycolmap's) takes the frames', and so does the import, saying so."""
    import pycolmap

    reconstruction = fixtures.colmap_rig_capture(tmp_path, binary)
    cameras = [ColmapCamera(c.camera_id, c.model.name, c.width, c.height, list(c.params))
               for c in reconstruction.cameras.values()]
    moved = [ColmapImage(im.image_id, np.eye(3), np.array([0.0, 0.0, 1.0]), im.camera_id, im.name)
             for im in reconstruction.images.values()]
    (fixtures.write_colmap_binary if binary else fixtures.write_colmap_text)(tmp_path / "sparse" / "0", cameras, moved)
    truth = colmaps_cam2world(pycolmap.Reconstruction(str(tmp_path / "sparse" / "0")))
    model = read_colmap(tmp_path)
    for view in model.views:
        np.testing.assert_allclose(view.cam2world, truth[view.name], atol=1e-9)
    assert any(note.startswith(f"12 image(s) of images.{'bin' if binary else 'txt'} hold other poses than their frames "
                               f"of frames.{'bin' if binary else 'txt'} (up to ") and
               note.endswith("the frames' are read, as COLMAP reads them") for note in model.notes), model.notes


def test_a_model_of_one_camera_rigs_says_nothing_of_rigs(tmp_path):
    """What COLMAP 3.12 writes for an ordinary capture: a rig per camera, a frame per image."""
    reconstruction = fixtures.colmap_rig_capture(tmp_path, binary=True, cameras_per_rig=1)
    model = read_colmap(tmp_path)
    assert model.notes == [] and len(model.views) == 6
    truth = colmaps_cam2world(reconstruction)
    for view in model.views:
        np.testing.assert_allclose(view.cam2world, truth[view.name], atol=1e-9)


def edit_text(path, line_starts: str, change) -> None:
    """``change(tokens)`` applied to the first data line of a text model file starting with ``line_starts``."""
    lines = path.read_text().splitlines()
    i = next(i for i, line in enumerate(lines) if line.startswith(line_starts))
    lines[i] = " ".join(change(lines[i].split()))
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("edit, fragments", [
    (lambda root: (root / "frames.txt").unlink(), ["rigs.txt: frames.txt is missing, which COLMAP writes with it"]),
    (lambda root: edit_text(root / "frames.txt", "1 1 ", lambda t: t[:1] + ["7"] + t[2:]),
     ["frames.txt frame 1: refers to rig 7, which rigs.txt does not hold"]),
    (lambda root: edit_text(root / "frames.txt", "1 1 ", lambda t: t[:9] + ["1"] + t[10:13]),
     ["images.txt image 2 (camera000002_frame000000.png): in no frame of frames.txt"]),
    (lambda root: edit_text(root / "rigs.txt", "1 2 ", lambda t: t[:6] + ["0"]),
     ["rigs.txt rig 1: camera 2 has no pose in the rig (HAS_POSE 0)", "so frame 1's image of it cannot be posed"]),
    (lambda root: edit_text(root / "rigs.txt", "1 2 ", lambda t: t[:4] + ["LIDAR"] + t[5:]),
     ["rigs.txt line 4: the rig's sensor 2's type must be CAMERA or IMU, got 'LIDAR'"]),
    (lambda root: edit_text(root / "rigs.txt", "1 2 ", lambda t: t[:-1]),
     ["rigs.txt line 4: the line ends before the rig's sensor 2's sensor_from_rig"]),
    (lambda root: edit_text(root / "frames.txt", "1 1 ", lambda t: t + ["5"]),
     ["frames.txt line 4: 1 value(s) after the last one expected"]),
    (lambda root: edit_text(root / "frames.txt", "2 1 ", lambda t: ["1"] + t[1:]), ["frames.txt line 5: frame id 1 "
                                                                                    "is listed twice"]),
])
def test_rigs_and_frames_that_do_not_hold_together_are_one_line_naming_the_file(tmp_path, edit, fragments):
    fixtures.colmap_rig_capture(tmp_path, binary=False)
    edit(tmp_path / "sparse" / "0")
    expect_error(lambda: read_colmap(tmp_path), *fragments)


@pytest.mark.parametrize("name, cut", [("rigs.bin", 20), ("frames.bin", -5)])
def test_truncated_rigs_and_frames_bin(tmp_path, name, cut):
    fixtures.colmap_rig_capture(tmp_path, binary=True)
    path = tmp_path / "sparse" / "0" / name
    path.write_bytes(path.read_bytes()[:cut])
    expect_error(lambda: read_colmap(tmp_path), name, "truncated")


# --- bad input ------------------------------------------------------------------------------

def write_scene(root, binary=True, text=True, **changes):
    cameras, images, _ = fixtures.colmap_scene()
    for key, value in changes.items():
        kind, index, attr = key.split("__")
        setattr((cameras if kind == "camera" else images)[int(index)], attr, value)
    fixtures.write_colmap_capture(root, cameras, images, binary=binary, text=text)
    return root / "sparse" / "0"


@pytest.mark.parametrize("cut", [4, 40, 200, -30, -1])
def test_truncated_images_bin(tmp_path, cut):
    model_dir = write_scene(tmp_path, text=False)
    data = (model_dir / "images.bin").read_bytes()
    (model_dir / "images.bin").write_bytes(data[:cut])
    expect_error(lambda: read_colmap(tmp_path), "images.bin", "truncated")


def test_truncated_cameras_bin_and_trailing_bytes(tmp_path):
    model_dir = write_scene(tmp_path, text=False)
    data = (model_dir / "cameras.bin").read_bytes()
    (model_dir / "cameras.bin").write_bytes(data[:-8])
    expect_error(lambda: read_colmap(tmp_path), "cameras.bin", "truncated")
    (model_dir / "cameras.bin").write_bytes(data + b"\0" * 5)
    expect_error(lambda: read_colmap(tmp_path), "cameras.bin", "5 byte(s) after")


@pytest.mark.parametrize("fmt", ["binary", "text"])
def test_a_camera_id_that_does_not_exist(tmp_path, fmt):
    write_scene(tmp_path, image__2__camera_id=99)
    suffix = "bin" if fmt == "binary" else "txt"
    expect_error(lambda: read_colmap(tmp_path, fmt=fmt), f"images.{suffix} image 9", "camera 99",
                 f"cameras.{suffix} does not hold")


def test_nan_in_cameras_txt(tmp_path):
    write_scene(tmp_path, binary=False, camera__1__params=[70.0, float("nan"), 41.3, 29.1])
    expect_error(lambda: read_colmap(tmp_path), "cameras.txt line 5", "finite", "nan")


def test_nan_in_cameras_bin(tmp_path):
    write_scene(tmp_path, text=False, camera__0__params=[55.0, 32.0, float("inf")])
    expect_error(lambda: read_colmap(tmp_path), "cameras.bin camera 3", "finite")


def test_a_width_that_is_not_an_integer(tmp_path):
    write_scene(tmp_path, binary=False, camera__0__width=128.5)
    expect_error(lambda: read_colmap(tmp_path), "cameras.txt line 4", "WIDTH", "128.5")


@pytest.mark.parametrize("size", [0, -3])
def test_a_size_that_is_not_positive(tmp_path, size):
    write_scene(tmp_path, binary=False, camera__1__height=size)
    expect_error(lambda: read_colmap(tmp_path), "cameras.txt line 5", "HEIGHT")


def test_zero_size_in_cameras_bin(tmp_path):
    write_scene(tmp_path, text=False, camera__1__width=0)
    expect_error(lambda: read_colmap(tmp_path), "cameras.bin camera 1", "width")


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("model, params", [("FOV", [50.0, 50.0, 32.0, 24.0, 0.9]),
                                           ("THIN_PRISM_FISHEYE", [50.0, 50.0, 32.0, 24.0, 0.1] + [0.0] * 7),
                                           ("DIVISION", [50.0, 50.0, 32.0, 24.0, -0.1])])
def test_a_model_opencv_cannot_undistort_is_refused_where_an_image_uses_it_and_left_alone_where_none_does(
        tmp_path, binary, model, params):
    odd = ColmapCamera(9, model, 64, 48, params)
    cameras, images, _ = fixtures.colmap_scene()
    fixtures.write_colmap_capture(tmp_path / "unused", [*cameras, odd], images, binary=binary, text=not binary)
    assert len(read_colmap(tmp_path / "unused").views) == len(images)  # a camera no image uses: read, left alone
    images[0].camera_id = 9
    fixtures.write_colmap_capture(tmp_path / "used", [*cameras, odd], images, binary=binary, text=not binary)
    expect_error(lambda: read_colmap(tmp_path / "used"), "images.bin" if binary else "images.txt",
                 f"image {images[0].image_id} ({images[0].name}): its camera 9 is a {model}, which is not supported "
                 "(OpenCV has no model to undistort it; imported: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, "
                 "OPENCV, OPENCV_FISHEYE, FULL_OPENCV, SIMPLE_RADIAL_FISHEYE, RADIAL_FISHEYE, SIMPLE_FISHEYE, FISHEYE)")


def test_a_model_colmap_does_not_have_is_refused_where_it_is_written(tmp_path):
    root = write_scene(tmp_path / "t", binary=False, camera__0__model="BROWN")
    expect_error(lambda: read_colmap(root.parent.parent), "cameras.txt line 4", "camera model BROWN is unknown")
    root = write_scene(tmp_path / "b", text=False)
    data = bytearray((root / "cameras.bin").read_bytes())
    data[12:16] = struct.pack("<i", 19)  # the first camera's model id
    (root / "cameras.bin").write_bytes(bytes(data))
    expect_error(lambda: read_colmap(root.parent.parent), "cameras.bin camera 3", "camera model id 19 is unknown "
                 "(COLMAP 4's are 0 to 17")


def test_a_negative_focal_length(tmp_path):
    write_scene(tmp_path, binary=False, camera__0__params=[-55.0, 32.0, 24.0])
    expect_error(lambda: read_colmap(tmp_path), "cameras.txt line 4", "focal")


def test_a_missing_image_is_a_missing_frame_and_a_missing_model_an_error(tmp_path):
    write_scene(tmp_path)
    (tmp_path / "images" / "frame_03.png").unlink()
    model = read_colmap(tmp_path)
    assert [v.name for v in model.views] == ["frame_00.png", "frame_01.png", "frame_04.png", "frame_05.png",
                                             "sub/frame_02.png"]
    assert model.missing == [f"{tmp_path}/sparse/0/images.bin image 9 (frame_03.png): "
                             f"{tmp_path}/images/frame_03.png missing"]
    expect_error(lambda: read_colmap(tmp_path, model=4), "sparse/4", "no COLMAP model")


def test_a_quaternion_that_is_not_a_rotation(tmp_path):
    model_dir = write_scene(tmp_path, binary=False)
    lines = (model_dir / "images.txt").read_text().splitlines()
    tokens = lines[4].split()
    tokens[1:5] = ["0", "0", "0", "0"]
    lines[4] = " ".join(tokens)
    (model_dir / "images.txt").write_text("\n".join(lines) + "\n")
    expect_error(lambda: read_colmap(tmp_path), "images.txt image 17", "quaternion")


def test_images_txt_without_the_points_lines(tmp_path):
    model_dir = write_scene(tmp_path, binary=False)
    lines = (model_dir / "images.txt").read_text().splitlines()
    kept = [line for i, line in enumerate(lines) if line.startswith("#") or (i - 4) % 2 == 0]
    (model_dir / "images.txt").write_text("\n".join(kept) + "\n")
    expect_error(lambda: read_colmap(tmp_path), "images.txt line 6", "POINTS2D")


def test_an_empty_points_line_and_comments_are_fine(tmp_path):
    cameras, images, _ = fixtures.colmap_scene()
    for image in images:
        image.points2d = []
    fixtures.write_colmap_capture(tmp_path, cameras, images, binary=False)
    assert len(read_colmap(tmp_path).views) == 6


def test_duplicate_ids_and_names(tmp_path):
    write_scene(tmp_path, text=False, camera__1__camera_id=3)
    expect_error(lambda: read_colmap(tmp_path), "cameras.bin camera 3", "defined twice")
    write_scene(tmp_path, text=False, image__1__name="sub/frame_02.png")  # both of camera 1
    expect_error(lambda: read_colmap(tmp_path), "images.bin", "sub/frame_02.png", "more than once")


def test_a_bad_count_in_images_bin(tmp_path):
    model_dir = write_scene(tmp_path, text=False)
    data = bytearray((model_dir / "images.bin").read_bytes())
    data[:8] = struct.pack("<Q", 2**40)
    (model_dir / "images.bin").write_bytes(bytes(data))
    expect_error(lambda: read_colmap(tmp_path), "images.bin", "truncated")


def test_a_model_without_images(tmp_path):
    cameras, _, _ = fixtures.colmap_scene()
    fixtures.write_colmap_capture(tmp_path, cameras, [])
    expect_error(lambda: read_colmap(tmp_path), "images.bin", "no images")


def test_images_of_another_size_than_their_camera(tmp_path):
    write_scene(tmp_path)
    for image in (tmp_path / "images").rglob("*.png"):  # cropped, not resized: another aspect
        fixtures.write_image(tmp_path / "images_2" / image.relative_to(tmp_path / "images"), 36, 30)
    listing = list_video(tmp_path, tmp_path, IngestOptions(image_dir="images_2"))
    view = next(v for v in listing.views if v.name == "frame_05.png")
    assert listing.notes == []
    expect_error(lambda: read_view(view, IngestOptions(), ImportReport()), "images_2/frame_05.png is 36x30",
                 "its camera is 64x48")


def test_a_downscaled_image_folder_gets_its_cameras_scaled_to_its_images(tmp_path):
    # mip-NeRF 360's layout: images_2 beside a model of the full-size images
    write_scene(tmp_path)
    full = {v.name: v for v in list_video(tmp_path, tmp_path, IngestOptions()).views}
    sizes = {name: (-(-v.width // 2), -(-v.height // 2)) for name, v in full.items()}  # rounded up, as resizers do
    for name, (w, h) in sizes.items():
        fixtures.write_image(tmp_path / "images_2" / name, w, h)
    listing = list_video(tmp_path, tmp_path, IngestOptions(image_dir="images_2"))
    assert listing.notes == [f"scaled {len(full)} camera(s) to their images' size (a downscaled image folder: fx, cx "
                             "by the width's ratio, fy, cy by the height's)"]
    for view in listing.views:
        (w, h), original = sizes[view.name], full[view.name]
        assert (view.width, view.height) == (w, h)
        np.testing.assert_allclose(view.K, np.diag([w / original.width, h / original.height, 1.0]) @ original.K)
        assert read_view(view, IngestOptions(), ImportReport()).rgb.shape == (h, w, 3)  # pixels takes it


# --- imported end to end --------------------------------------------------------------------

@pytest.mark.parametrize("fmt", ["binary", "text"])
def test_an_imported_capture_projects_like_its_known_cameras_shards_and_verifies(tmp_path, fmt):
    """Cameras of five models and four sizes, read back from the written dataset (resized to
    one size, distortion undone): each projects world points where OpenCV puts them with the
    known camera (the undistorted image is the same K's pinhole image)."""
    from capture_writers import assert_projects_like, import_shard_verify

    cameras, images, poses = fixtures.colmap_scene()
    fixtures.write_colmap_capture(tmp_path / "garden", cameras, images, binary=fmt == "binary", text=fmt == "text")
    manifest, frames = import_shard_verify("colmap", tmp_path / "garden", tmp_path, resize=(32, 24))
    assert manifest["sources"]["0"]["name"] == "garden" and manifest["sources"]["0"]["videos"] == ["garden"]
    by_name = {im.name: (im, pose) for im, pose in zip(images, poses)}
    by_id = {c.camera_id: c for c in cameras}
    assert [f.record["source"] for f in frames] == sorted(by_name)
    for frame in frames:
        image, pose = by_name[frame.record["source"]]
        camera = by_id[image.camera_id]
        K = np.diag([32 / camera.width, 24 / camera.height, 1.0]) @ truth_K(camera)  # resized: edges stay put
        assert_projects_like(frame, shifted(K, -0.5), image.R, image.t, points_in_front(pose))
        assert frame.rgb.shape == (24, 32, 3) and frame.depth is None
