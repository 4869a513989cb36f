"""nerfstudio / instant-ngp ``transforms.json``: OpenGL camera-to-world matrices, global or
per-frame intrinsics (``fl_x fl_y cx cy w h`` or ``camera_angle_x``), optional distortion
``k1 k2 (k3) p1 p2`` (undistorted to the same pinhole intrinsics) and depth.

A capture is a ``transforms.json`` (SRC may name the file), or a folder holding one, else
``transforms_{train,val,test}.json`` (NeRF-synthetic): one video each, in that order, in one
world. Transforms applied: ``cam2world_cv = cam2world_gl diag(1, -1, -1, 1)``; the world axes
stay the source's.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from nrc_data.geometry.camera import opengl_to_opencv
from nrc_data.run.fileio import read_json
from nrc_data.sources.imports import IngestError, IngestOptions

from .checks import MAX_FOCAL, checked_pose, distortion_coefficients, finite, image_size, number, pinhole, positive_int
from .views import CameraView, Distortion, VideoListing

CAPTURE = "a transforms.json (or transforms_train.json, _val, _test)"
OPTIONS = ()
SPLIT_FILES = ("transforms_train.json", "transforms_val.json", "transforms_test.json")
INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y",
                  "k1", "k2", "k3", "k4", "p1", "p2", "camera_model")
SUPPORTED_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "RADIAL", "SIMPLE_RADIAL")
DEPTH_UNIT = 1e-3  # metres per depth unit where the file says nothing: millimetres


def videos_of(path: Path) -> list[Path] | None:
    if path.is_file():
        return [path] if path.suffix == ".json" else None
    if (path / "transforms.json").is_file():
        return [path / "transforms.json"]
    return [path / name for name in SPLIT_FILES if (path / name).is_file()] or None


def list_video(path: Path, scene: Path, options: IngestOptions) -> VideoListing:
    doc = _load(path)
    frames = doc["frames"]
    listing = VideoListing([])
    with_depth = any(isinstance(e, dict) and "depth_file_path" in e for e in frames)  # then all need one
    depth_scale = _depth_scale(doc, path, options, listing) if with_depth else None
    for i, entry in enumerate(frames):
        if not isinstance(entry, dict):
            raise IngestError(f"{path} frame {i}: must be an object with file_path and transform_matrix")
        view = _view(doc, entry, path, f"{path} frame {i} ({entry.get('file_path', '?')})", depth_scale, listing)
        if view is not None:
            listing.views.append(view)
    return listing


def _load(path: Path) -> dict:
    try:
        doc = read_json(path, "transforms.json")
    except ValueError as e:  # naming the file already
        raise IngestError(str(e)) from None
    except OSError as e:
        raise IngestError(f"{path}: not a readable transforms.json ({e})") from None
    if not isinstance(doc, dict):
        raise IngestError(f"{path}: must hold a JSON object with a 'frames' list")
    if not isinstance(doc.get("frames"), list) or not doc["frames"]:
        raise IngestError(f"{path}: lists no frames")
    return doc


def _depth_scale(doc: dict, path: Path, options: IngestOptions, listing: VideoListing) -> float:
    """Metres per depth unit: `depth_scale` where given (saying what it overrides), else the file's."""
    own = doc.get("depth_unit_scale_factor", DEPTH_UNIT)
    if options.depth_scale is not None:
        if "depth_unit_scale_factor" in doc:
            listing.notes.append(f"depth_scale {options.depth_scale:g} m per unit overrides {path}'s "
                                 f"depth_unit_scale_factor {own!r}")
        return options.depth_scale
    if isinstance(own, bool) or not isinstance(own, (int, float)) or not math.isfinite(own) or own <= 0:
        raise IngestError(f"{path}: depth_unit_scale_factor must be a positive number of metres per depth unit, "
                          f"got {own!r}")
    return float(own)


def _view(doc: dict, entry: dict, path: Path, where: str, depth_scale: float | None,
          listing: VideoListing) -> CameraView | None:
    """One listed frame (with its depth when ``depth_scale`` is given); None, with a line in
    ``listing.missing``, if a file is."""
    if "file_path" not in entry or "transform_matrix" not in entry:
        raise IngestError(f"{where}: needs file_path and transform_matrix")
    for key in ("file_path", "depth_file_path"):
        if key in entry and not isinstance(entry[key], str):
            raise IngestError(f"{where}: {key} must be a path relative to the file, got {entry[key]!r}")
    try:
        matrix = np.array(entry["transform_matrix"], float)
    except (TypeError, ValueError, OverflowError):
        raise IngestError(f"{where}: transform_matrix is not a 4x4 matrix of numbers") from None
    if matrix.shape == (4, 4):  # its own entries named: the axis flip below spreads a NaN along its row
        finite(matrix, where, "the pose")
    pose, deviation = checked_pose(opengl_to_opencv(matrix) if matrix.shape == (4, 4) else matrix, where)
    image = _resolve(path.parent, entry["file_path"])
    if image is None:
        listing.missing.append(f"{where}: image missing ({path.parent / entry['file_path']})")
        return None
    depth = None
    if depth_scale is not None:
        if "depth_file_path" not in entry:
            listing.missing.append(f"{where}: no depth_file_path, where other frames have depth")
            return None
        depth = _resolve(path.parent, entry["depth_file_path"])
        if depth is None:
            listing.missing.append(f"{where}: depth file {entry['depth_file_path']} missing")
            return None
    cam = {**{k: doc[k] for k in INTRINSIC_KEYS if k in doc}, **{k: entry[k] for k in INTRINSIC_KEYS if k in entry}}
    K, distortion, (w, h) = _intrinsics(cam, image, where)
    return CameraView(entry["file_path"], where, image, K, pose, w, h, deviation, distortion, depth, depth_scale)


def _intrinsics(cam: dict, image: Path, where: str) -> tuple[np.ndarray, Distortion | None, tuple[int, int]]:
    """(K, distortion, (w, h)): every number finite and in its range (see checks)."""
    model = cam.get("camera_model", "OPENCV")
    if model not in SUPPORTED_MODELS:
        raise IngestError(f"{where}: camera_model {model} is not supported (only {', '.join(SUPPORTED_MODELS)})")
    if "k4" in cam and number(cam["k4"], where, "k4"):
        raise IngestError(f"{where}: k4 is a fisheye coefficient; fisheye cameras are not supported")
    stored = image_size(image)
    w, h = (positive_int(cam[k], where, k) if k in cam else v for k, v in (("w", stored[0]), ("h", stored[1])))
    if (w, h) != stored and (h, w) != stored:  # (h, w): an EXIF-rotated image, checked once decoded
        raise IngestError(f"{where}: the image is {stored[0]}x{stored[1]} but the file says w {w}, h {h} "
                          "(downscaled images need their own transforms.json)")
    if "fl_x" in cam:
        fx = number(cam["fl_x"], where, "fl_x", 0.0, MAX_FOCAL, open_low=True)
        fy = number(cam.get("fl_y", fx), where, "fl_y", 0.0, MAX_FOCAL, open_low=True)
    elif "camera_angle_x" in cam:
        fx = 0.5 * w / math.tan(0.5 * _angle(cam, "camera_angle_x", where))
        fy = 0.5 * h / math.tan(0.5 * _angle(cam, "camera_angle_y", where)) if "camera_angle_y" in cam else fx
    else:
        raise IngestError(f"{where}: no intrinsics (fl_x or camera_angle_x) in the file or the frame")
    K = pinhole(fx, fy, cam.get("cx", w / 2), cam.get("cy", h / 2), where, (w, h))
    coeffs = distortion_coefficients(cam, where)
    return K, (None if coeffs is None else Distortion(model, coeffs)), (w, h)


def _angle(cam: dict, key: str, where: str) -> float:
    angle = number(cam[key], where, key)
    if not 0 < angle < math.pi:
        raise IngestError(f"{where}: {key} must be in (0, pi) radians, got {angle:g}")
    return angle


def _resolve(base: Path, rel: str) -> Path | None:
    """A frame's file; NeRF-synthetic files omit the extension."""
    p = base / rel
    if p.is_file():
        return p
    for ext in (".png", ".jpg", ".jpeg"):
        if p.with_name(p.name + ext).is_file():
            return p.with_name(p.name + ext)
    return None
