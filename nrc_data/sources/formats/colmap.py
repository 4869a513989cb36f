"""COLMAP sparse models, text (``cameras.txt``, ``images.txt``) or binary (``cameras.bin``,
``images.bin``), per COLMAP's "Output Format" documentation (doc/format.rst) and its reader
(src/colmap/scene/reconstruction_io_binary.cc). ``points3D`` is not read.

Layout: ``ROOT/images/<image name>`` (``image_dir`` names another folder) and the model in
``ROOT/sparse/N/`` (or ``ROOT/sparse/`` directly). Where COLMAP split a scene into several
models (``sparse/0``, ``sparse/1``, ...; 0 is not always the largest), the one with the most
(registered) images is read, said with the others' sizes; ``colmap_model`` N picks
``ROOT/sparse/N``. When a folder holds both, the binary model is read, as COLMAP itself
prefers it.

Transforms applied, and none other (the world stays COLMAP's):

- pose: an image stores world-to-camera ``X_c = R(q) X_w + t``, q = (qw, qx, qy, qz) a Hamilton
  quaternion; ``cam2world = [R^T | -R^T t]``. q is normalised (a |q| off 1 by more than 1e-3
  is refused). COLMAP's camera frame is OpenCV's (x right, y down, z forward): kept. From
  COLMAP 3.12 on, where the model has rigs and frames, (R, t) is its frame's rig pose composed
  with its camera's pose in the rig, as COLMAP reads it (``colmap_poses``).
- pixels: COLMAP puts the upper-left image corner at (0, 0) and the centre of the upper-left
  pixel at (0.5, 0.5) (doc/database.rst, "Keypoints and Descriptors"), the contract's
  convention: fx, fy, cx, cy are copied unchanged.
- distortion: COLMAP's models use OpenCV's formulas (``colmap_cameras``), so each becomes
  OpenCV's coefficients, of its standard model or of cv2.fisheye's; ``pixels.undistort_to_pinhole``
  removes it, to the same K. Models OpenCV has no formula for (FOV, the thin-prism and
  division models, ...) are refused where an image uses one (a camera no image uses is read
  and left alone).

Views are sorted by image name (image ids are unordered identifiers): the capture is one
video, a rig's cameras' images too. Cameras of different sizes are fine (K per view; the import then needs ``resize``).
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

from .checks import image_size, pose_from_rt
from .colmap_cameras import camera_intrinsics
from .colmap_model import Image, Model, count_images, read_model
from .colmap_poses import image_where, world_to_camera
from .views import CameraView, VideoListing

CAPTURE = "a COLMAP project (images/ and sparse/)"
OPTIONS = ("colmap_model", "image_dir")


@dataclass
class ColmapModel:
    """A read model: its views (sorted by name), those whose image is missing (one line each),
    the folder, which format was read, and what to say of it (which of several models)."""

    views: list[CameraView]
    missing: list[str]
    model_dir: Path
    binary: bool
    notes: list[str]


def videos_of(path: Path) -> list[Path] | None:
    return [path] if (path / "sparse").is_dir() else None


def list_video(path: Path, scene: Path, options: IngestOptions) -> VideoListing:
    model = read_colmap(path, options.colmap_model, options.image_dir or "images")
    views, scaled = zip(*(scaled_to_image(v) for v in model.views)) if model.views else ((), ())
    notes = [f"scaled {sum(scaled)} camera(s) to their images' size (a downscaled image folder: fx, cx by "
             "the width's ratio, fy, cy by the height's)"] if any(scaled) else []
    return VideoListing(list(views), model.missing, notes=model.notes + notes)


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
    model_dir, binary, notes = locate_model(root, model, fmt)
    files = read_model(model_dir, binary)
    if not files.images:
        raise IngestError(f"{files.path('images')}: lists no images")
    poses, pose_notes = world_to_camera(files)
    views = [_view(files, entry, root / images, poses[entry.image_id]) for entry in files.images]
    names = [v.name for v in views]
    if len(set(names)) != len(names):
        duplicate = next(n for n in names if names.count(n) > 1)
        raise IngestError(f"{files.path('images')}: image name {duplicate!r} is listed more than once")
    views.sort(key=lambda v: v.name)
    missing = [f"{v.where}: {v.image} missing" for v in views if not v.image.is_file()]
    return ColmapModel([v for v in views if v.image.is_file()], missing, model_dir, binary, notes + pose_notes)


def locate_model(root: Path, model: int | None, fmt: str = "auto") -> tuple[Path, bool, list[str]]:
    """The model folder, whether to read it as binary, and a note saying which was read where
    ``sparse/`` holds several models (the one with the most images, the lowest N of those
    tied; ``model`` N: ``sparse/N``)."""
    if fmt not in ("auto", "binary", "text"):
        raise IngestError(f"{root}: fmt must be auto, binary or text, got {fmt!r}")
    sparse = root / "sparse"
    if model is not None:
        return *_model_format(sparse / str(model), fmt), []
    numbered = sorted((p for p in sparse.iterdir() if p.name.isdigit()), key=lambda p: int(p.name)) \
        if sparse.is_dir() else []
    found = [(folder, binary) for folder in numbered if (binary := _has_model(folder, fmt)) is not None]
    if not found:
        return *_model_format(sparse, fmt), []
    if len(found) == 1:
        return *found[0], []
    sizes = [count_images(folder, binary) for folder, binary in found]
    best = max(range(len(found)), key=lambda i: (sizes[i], -i))
    others = ", ".join(f"sparse/{found[i][0].name}: {sizes[i]}" for i in range(len(found)) if i != best)
    note = (f"read sparse/{found[best][0].name} ({sizes[best]} images), the largest of {len(found)} models "
            f"({others}); `colmap_model` N reads sparse/N")
    return *found[best], [note]


def _has_model(folder: Path, fmt: str) -> bool | None:
    """Whether ``folder``'s model (of ``fmt``) is to be read as binary; None where it has none."""
    if fmt != "text" and (folder / "cameras.bin").is_file() and (folder / "images.bin").is_file():
        return True
    if fmt != "binary" and (folder / "cameras.txt").is_file() and (folder / "images.txt").is_file():
        return False
    return None


def _model_format(folder: Path, fmt: str) -> tuple[Path, bool]:
    """``folder`` and whether to read its model as binary; IngestError where it holds none."""
    binary = _has_model(folder, fmt)
    if binary is None:
        wanted = {"auto": "cameras.bin + images.bin or cameras.txt + images.txt",
                  "binary": "cameras.bin + images.bin", "text": "cameras.txt + images.txt"}[fmt]
        raise IngestError(f"{folder}: no COLMAP model there ({wanted} missing)")
    return folder, binary


def _view(model: Model, entry: Image, image_dir: Path, world_to_camera: tuple[np.ndarray, np.ndarray]) -> CameraView:
    where = image_where(model, entry)
    camera = model.cameras.get(entry.camera_id)
    if camera is None:
        raise IngestError(f"{where}: refers to camera {entry.camera_id}, which {model.path('cameras').name} does not hold")
    K, distortion = camera_intrinsics(camera, where)
    R, t = world_to_camera
    pose, deviation = pose_from_rt(R.T, -R.T @ t, where)
    return CameraView(entry.name, where, image_dir / entry.name, K, pose, camera.width, camera.height, deviation,
                      distortion)
