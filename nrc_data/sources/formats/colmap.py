"""COLMAP sparse models, text (``cameras.txt``, ``images.txt``) or binary (``cameras.bin``,
``images.bin``), per COLMAP's "Output Format" documentation (doc/format.rst) and its reader
(src/colmap/scene/reconstruction_io_binary.cc). ``points3D`` is not read.

Layout: ``ROOT/images/<image name>`` (``image_dir`` names another folder) and ``ROOT/sparse/0/``
(or ``ROOT/sparse/`` directly; ``colmap_model`` N picks ``ROOT/sparse/N``). When a folder holds
both, the binary model is read, as COLMAP itself prefers it.

Transforms applied, and none other (the world stays COLMAP's):

- pose: an image stores world-to-camera ``X_c = R(q) X_w + t``, q = (qw, qx, qy, qz) a Hamilton
  quaternion; ``cam2world = [R^T | -R^T t]``. q is normalised (a |q| off 1 by more than 1e-3
  is refused). COLMAP's camera frame is OpenCV's (x right, y down, z forward): kept.
- pixels: COLMAP puts the upper-left image corner at (0, 0) and the centre of the upper-left
  pixel at (0.5, 0.5) (doc/database.rst, "Keypoints and Descriptors"), the contract's
  convention: fx, fy, cx, cy are copied unchanged.
- distortion: SIMPLE_RADIAL (k), RADIAL (k1, k2) and OPENCV (k1, k2, p1, p2) use OpenCV's
  formulas on normalised coordinates (src/colmap/sensor/models.h), so they become OpenCV's
  (k1, k2, p1, p2, k3) with the missing ones 0; all-zero distortion becomes None.
  ``pixels.undistort_to_pinhole`` removes it. Fisheye and other models are refused where an
  image uses one (a camera no image uses is read and left alone).

Views are sorted by image name (image ids are unordered identifiers): the capture is one
video. Cameras of different sizes are fine (K per view; the import then needs ``resize``).
An image stored at its camera's size resized (``image_dir`` images_2, beside a model of the
full-size images, as mip-NeRF 360 ships them) gets its intrinsics scaled to it (said in the
report); any other image, upright by its EXIF orientation, must have its camera's size
(``pixels`` checks).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nrc_data.sources.imports import IngestError, IngestOptions

from .checks import finite, image_size, pose_from_rt
from .colmap_cameras import Camera, camera_intrinsics
from .colmap_model import Image, read_cameras_binary, read_cameras_text, read_images_binary, read_images_text
from .views import CameraView, VideoListing

CAPTURE = "a COLMAP project (images/ and sparse/)"
OPTIONS = ("colmap_model", "image_dir")


@dataclass
class ColmapModel:
    """A read model: its views (sorted by name), those whose image is missing (one line each),
    the folder and which format was read."""

    views: list[CameraView]
    missing: list[str]
    model_dir: Path
    binary: bool


def videos_of(path: Path) -> list[Path] | None:
    return [path] if (path / "sparse").is_dir() else None


def list_video(path: Path, scene: Path, options: IngestOptions) -> VideoListing:
    model = read_colmap(path, options.colmap_model, options.image_dir or "images")
    views, scaled = zip(*(scaled_to_image(v) for v in model.views)) if model.views else ((), ())
    notes = [f"scaled {sum(scaled)} camera(s) to their images' size (a downscaled image folder: fx, cx by "
             "the width's ratio, fy, cy by the height's)"] if any(scaled) else []
    return VideoListing(list(views), model.missing, notes=notes)


def scaled_to_image(view: CameraView) -> tuple[CameraView, bool]:
    """The view with its intrinsics scaled to its image's stored size where that is its
    camera's resized (the aspect kept to within a pixel: mip-NeRF 360's ``images_2``, beside a
    model of the full-size images), and whether it was; any other size is left for ``pixels``
    to refuse. Continuous pixel coordinates with (0, 0) at the corner scale exactly."""
    W, H = image_size(view.image)
    if (W, H) == (view.width, view.height) or abs(H - view.height * W / view.width) > 1.0:
        return view, False
    K = view.K.copy()
    K[0] *= W / view.width
    K[1] *= H / view.height
    return dataclasses.replace(view, K=K, width=W, height=H), True


def read_colmap(root: Path, model: int | None = None, images: str = "images",
                fmt: str = "auto") -> ColmapModel:
    """Read the COLMAP capture at ``root``; ``fmt`` is "auto", "binary" or "text"."""
    root = Path(root)
    model_dir, binary = locate_model(root, model, fmt)
    if binary:
        cameras = read_cameras_binary(model_dir / "cameras.bin")
        entries = read_images_binary(model_dir / "images.bin")
    else:
        cameras = read_cameras_text(model_dir / "cameras.txt")
        entries = read_images_text(model_dir / "images.txt")
    images_file = model_dir / ("images.bin" if binary else "images.txt")
    if not entries:
        raise IngestError(f"{images_file}: lists no images")
    views = [_view(entry, cameras, root / images, images_file) for entry in entries]
    names = [v.name for v in views]
    if len(set(names)) != len(names):
        duplicate = next(n for n in names if names.count(n) > 1)
        raise IngestError(f"{images_file}: image name {duplicate!r} is listed more than once")
    views.sort(key=lambda v: v.name)
    missing = [f"{v.where}: {v.image} missing" for v in views if not v.image.is_file()]
    return ColmapModel([v for v in views if v.image.is_file()], missing, model_dir, binary)


def locate_model(root: Path, model: int | None, fmt: str = "auto") -> tuple[Path, bool]:
    """The model folder and whether to read it as binary."""
    if fmt not in ("auto", "binary", "text"):
        raise IngestError(f"{root}: fmt must be auto, binary or text, got {fmt!r}")
    if model is not None:
        folder = root / "sparse" / str(model)
    else:
        folder = root / "sparse" / "0" if (root / "sparse" / "0").is_dir() else root / "sparse"
    has_bin = (folder / "cameras.bin").is_file() and (folder / "images.bin").is_file()
    has_txt = (folder / "cameras.txt").is_file() and (folder / "images.txt").is_file()
    if fmt != "text" and has_bin:
        return folder, True
    if fmt != "binary" and has_txt:
        return folder, False
    wanted = {"auto": "cameras.bin + images.bin or cameras.txt + images.txt",
              "binary": "cameras.bin + images.bin", "text": "cameras.txt + images.txt"}[fmt]
    raise IngestError(f"{folder}: no COLMAP model there ({wanted} missing)")


def _view(entry: Image, cameras: dict[int, Camera], image_dir: Path, images_file: Path) -> CameraView:
    where = f"{images_file} image {entry.image_id} ({entry.name})"
    camera = cameras.get(entry.camera_id)
    if camera is None:
        cameras_file = images_file.with_name("cameras" + images_file.suffix)
        raise IngestError(f"{where}: refers to camera {entry.camera_id}, which {cameras_file.name} does not hold")
    K, distortion = camera_intrinsics(camera, where)
    pose, deviation = cam2world_from_qt(entry.qvec, entry.tvec, where)
    return CameraView(entry.name, where, image_dir / entry.name, K, pose, camera.width, camera.height, deviation,
                      distortion)


def cam2world_from_qt(qvec, tvec, where: str) -> tuple[np.ndarray, float]:
    """((4, 4) cam2world, deviation) from COLMAP's world-to-camera quaternion (qw, qx, qy, qz) and t."""
    q = finite(qvec, where, "the quaternion")
    t = finite(tvec, where, "the translation")
    norm = np.linalg.norm(q)
    if abs(norm - 1.0) > 1e-3:
        raise IngestError(f"{where}: the quaternion must have unit length, got |q| = {norm:g}")
    w, x, y, z = q / norm
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return pose_from_rt(R.T, -R.T @ t, where)
