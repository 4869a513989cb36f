"""nerfstudio / instant-ngp ``transforms.json``: OpenGL camera-to-world matrices, global or
per-frame intrinsics (``fl_x fl_y cx cy w h`` or ``camera_angle_x``), optional distortion
``k1 k2 (k3 k4) p1 p2`` (undistorted to the same pinhole intrinsics) and depth."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from nrc_data.geometry.camera import opengl_to_opencv
from nrc_data.run.fileio import sha256_file
from nrc_data.sources.imports import (
    ImportReport,
    IngestError,
    IngestOptions,
    MissingFile,
    SourceFrame,
    read_depth_png,
    read_image,
    write_dataset,
)

INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y",
                  "k1", "k2", "k3", "k4", "p1", "p2", "camera_model")


def locate(src: Path) -> Path:
    src = Path(src)
    path = src / "transforms.json" if src.is_dir() else src
    if not path.is_file():
        raise IngestError(f"{path}: no transforms.json there")
    return path


SUPPORTED_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "RADIAL", "SIMPLE_RADIAL")


def _intrinsics(cam: dict, image_wh: tuple[int, int], name: str) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        return _parse_intrinsics(cam, image_wh, name)
    except (TypeError, ValueError) as e:
        if isinstance(e, IngestError):
            raise
        raise IngestError(f"{name}: unreadable intrinsics ({e})") from None


def _parse_intrinsics(cam: dict, image_wh: tuple[int, int], name: str) -> tuple[np.ndarray, np.ndarray | None]:
    model = cam.get("camera_model", "OPENCV")
    if model not in SUPPORTED_MODELS:
        raise IngestError(f"{name}: camera_model {model} is not supported (only {', '.join(SUPPORTED_MODELS)})")
    for key in INTRINSIC_KEYS[:-1]:  # all but camera_model are numbers: NaN distortion made black images
        if key in cam and not _finite_number(cam[key]):
            raise IngestError(f"{name}: intrinsics must be finite numbers, got {key} {cam[key]!r}")
    if cam.get("k4", 0.0):
        raise IngestError(f"{name}: k4 is a fisheye coefficient; fisheye cameras are not supported")
    w, h = cam.get("w", image_wh[0]), cam.get("h", image_wh[1])
    if (int(w), int(h)) != tuple(image_wh):
        raise IngestError(f"{name}: the image is {image_wh[0]}x{image_wh[1]} but the file says w {w}, h {h} "
                          "(downscaled images need their own transforms.json)")
    if "fl_x" in cam:
        fx = float(cam["fl_x"])
        fy = float(cam.get("fl_y", fx))
    elif "camera_angle_x" in cam:
        for key in ("camera_angle_x", "camera_angle_y"):
            if key in cam and not 0 < cam[key] < math.pi:
                raise IngestError(f"{name}: {key} must be in (0, pi) radians, got {cam[key]!r}")
        fx = 0.5 * w / math.tan(0.5 * float(cam["camera_angle_x"]))
        fy = 0.5 * h / math.tan(0.5 * float(cam["camera_angle_y"])) if "camera_angle_y" in cam else fx
    else:
        raise IngestError(f"{name}: no intrinsics (fl_x or camera_angle_x) in the file or the frame")
    K = np.array([[fx, 0.0, float(cam.get("cx", w / 2))], [0.0, fy, float(cam.get("cy", h / 2))], [0.0, 0.0, 1.0]])
    dist = np.array([cam.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")], np.float64)
    return K, (dist if dist.any() else None)


def _finite_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def undistort(image: np.ndarray, K: np.ndarray, dist: np.ndarray, interpolation: int) -> np.ndarray:
    """The image a distortion-free camera with the same K would have taken."""
    h, w = image.shape[:2]
    K_cv = K.copy()
    K_cv[0, 2] -= 0.5  # OpenCV puts pixel centres at integers; the contract at +0.5
    K_cv[1, 2] -= 0.5
    map_x, map_y = cv2.initUndistortRectifyMap(K_cv, dist, None, K_cv, (w, h), cv2.CV_32FC1)
    return cv2.remap(image, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT)


def read_frames(path: Path, skip_missing: bool, report: ImportReport) -> Iterator[SourceFrame]:
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise IngestError(f"{path}: not a readable transforms.json ({e})") from None
    if not isinstance(doc, dict):
        raise IngestError(f"{path}: must hold a JSON object with a 'frames' list")
    frames = doc.get("frames")
    if not isinstance(frames, list) or not frames:
        raise IngestError(f"{path}: lists no frames")
    depth_scale = doc.get("depth_unit_scale_factor", 1e-3)
    if not _finite_number(depth_scale) or depth_scale <= 0:  # 0 or less zeroed every depth
        raise IngestError(f"{path}: depth_unit_scale_factor must be a positive number of metres per depth unit, "
                          f"got {depth_scale!r}")
    with_depth = any(isinstance(e, dict) and "depth_file_path" in e for e in frames)  # then all need one
    for i, entry in enumerate(frames):
        if not isinstance(entry, dict):
            raise IngestError(f"{path} frame {i}: must be an object with file_path and transform_matrix")
        name = f"{path} frame {i} ({entry.get('file_path', '?')})"
        try:
            yield _read_frame(doc, entry, path.parent, name, depth_scale if with_depth else None, report)
        except MissingFile as e:
            if not skip_missing:
                raise IngestError(f"{e} (pass `skip_missing` to skip such frames)") from None
            report.skipped.append(str(e))


def _read_frame(doc: dict, entry: dict, base: Path, name: str, depth_scale: float | None,
                report: ImportReport) -> SourceFrame:
    """One listed frame (with its depth when ``depth_scale`` is given); MissingFile if a file is."""
    if "file_path" not in entry or "transform_matrix" not in entry:
        raise IngestError(f"{name}: needs file_path and transform_matrix")
    for key in ("file_path", "depth_file_path"):
        if key in entry and not isinstance(entry[key], str):
            raise IngestError(f"{name}: {key} must be a path relative to the file, got {entry[key]!r}")
    try:
        matrix = np.array(entry["transform_matrix"], float)
    except (TypeError, ValueError):
        raise IngestError(f"{name}: transform_matrix is not a 4x4 matrix of numbers") from None
    image_path = _resolve(base, entry["file_path"])
    if image_path is None:
        raise MissingFile(f"{name}: image missing")
    depth_path = None
    if depth_scale is not None:
        if "depth_file_path" not in entry:
            raise MissingFile(f"{name}: no depth_file_path, where other frames have depth")
        depth_path = _resolve(base, entry["depth_file_path"])
        if depth_path is None:
            raise MissingFile(f"{name}: depth file {entry['depth_file_path']} missing")
    rgb = read_image(image_path, name)
    cam = {**{k: doc[k] for k in INTRINSIC_KEYS if k in doc}, **{k: entry[k] for k in INTRINSIC_KEYS if k in entry}}
    K, dist = _intrinsics(cam, (rgb.shape[1], rgb.shape[0]), name)
    if dist is not None:
        rgb = undistort(rgb, K, dist, cv2.INTER_LINEAR)
    depth = None
    if depth_path is not None:
        depth = read_depth_png(depth_path, name, depth_scale)
        if dist is not None:
            depth = undistort(depth, K, dist, cv2.INTER_NEAREST)  # never blend depths
    pose = report.checked_pose(opengl_to_opencv(matrix) if matrix.shape == (4, 4) else matrix, name)
    return SourceFrame(name, rgb, depth, K, pose)


def _resolve(base: Path, rel: str) -> Path | None:
    """A frame's file; NeRF-synthetic files omit the extension."""
    p = base / rel
    if p.is_file():
        return p
    for ext in (".png", ".jpg", ".jpeg"):
        if p.with_name(p.name + ext).is_file():
            return p.with_name(p.name + ext)
    return None


def ingest(src: Path, out: Path, options: IngestOptions = IngestOptions()) -> tuple[dict, ImportReport]:
    """Import a transforms.json; return the manifest and what was skipped (frames missing a
    file, with ``skip_missing``), dropped or repaired."""
    size, skip_missing = options.size, options.skip_missing
    path = locate(src)
    generator = {"backend": "transforms-json", "seed": 0, "source": str(path), "source_sha256": sha256_file(path),
                 "resize": list(size) if size else None, "skip_missing": skip_missing}
    report = ImportReport()
    return write_dataset(out, generator, read_frames(path, skip_missing, report), size, report), report
