"""ScanNet scenes as exported by SensReader (``SensReader/python/SensorData.py``):
``color/<i>.jpg``, ``depth/<i>.png`` (uint16 millimetres, 0 = none), ``pose/<i>.txt`` (4x4
camera-to-world, OpenCV camera axes), ``intrinsic/intrinsic_color.txt`` and
``intrinsic/intrinsic_depth.txt`` (4x4, the 3x3 K padded with an identity).

A view is a frame on the *depth* camera's grid: ``K`` is the depth intrinsics, ``width`` x
``height`` the depth images' size, ``depth`` the depth file (``depth_scale`` 0.001 m per unit)
and ``image`` the colour file, which is on the colour camera's grid (``image_K``,
``image_size``): ``pixels.resample_to_grid`` puts it on the depth grid (1296 x 968 onto
640 x 480). The capture is one video.

Transforms applied, and none other (the world stays ScanNet's):

- pixels: ScanNet's intrinsics put pixel centres at integers, as OpenCV does. Evidence: the
  default depth intrinsics (577.87, 577.87, 319.5, 239.5) centre the principal point at
  ((640 - 1)/2, (480 - 1)/2), and ScanNet tools project and back-project with pixel index =
  coordinate (e.g. 3DMV's projection rounds ``fx x/z + cx`` to the pixel index). So the
  contract's K is the file's with cx, cy + 0.5 (both colour and depth).
- pose: used as cam2world unchanged (rotation snapped to the nearest rotation, the files
  holding 6 decimals of float32). A pose holding -inf or NaN (lost tracking) skips the
  frame; skipped frames are counted. A frame lacking its depth or pose file is missing.
- colour and depth cameras are taken to share centre and rotation (the exported extrinsics
  are identity; a non-identity ``extrinsic_*.txt`` is refused).

Frames are ordered numerically by the file names' numbers (0, 1, 2, ..., 10), the names
being the frame indices SensorData.py writes (with frame_skip, gaps are fine).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nrc_data.sources.imports import IngestError, IngestOptions

from .checks import checked_pose, finite, image_size, load_text_matrix, pinhole, shift_centres
from .views import CameraView, VideoListing

CAPTURE = "a ScanNet export (color/, depth/, pose/, intrinsic/)"
OPTIONS = ()
DEPTH_SCALE = 0.001  # metres per unit: SensReader writes millimetres
COLOUR_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass
class ScanNetCapture:
    """Views (depth grid), the colour camera's K (contract pixels) and image size (w, h),
    the depth size (w, h); the frames lacking a file (one line each) and those skipped for a
    lost pose, by name."""

    views: list[CameraView]
    K_colour: np.ndarray
    colour_size: tuple[int, int]
    depth_size: tuple[int, int]
    missing: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)


def videos_of(path: Path) -> list[Path] | None:
    return [path] if (path / "color").is_dir() and (path / "pose").is_dir() else None


def list_video(path: Path, scene: Path, options: IngestOptions) -> VideoListing:
    capture = read_scannet(path, options.depth_scale or DEPTH_SCALE)
    lost = [f"{path / 'pose' / (n + '.txt')}: -inf or NaN (lost tracking)" for n in capture.skipped]
    return VideoListing(capture.views, capture.missing, lost)


def read_scannet(root: Path, depth_scale: float = DEPTH_SCALE) -> ScanNetCapture:
    """Read the SensReader export at ``root``."""
    root = Path(root)
    K_colour_raw = read_intrinsic(root / "intrinsic" / "intrinsic_color.txt")
    K_depth_raw = read_intrinsic(root / "intrinsic" / "intrinsic_depth.txt")
    _check_extrinsics(root / "intrinsic")
    views, missing, skipped = [], [], []
    colour_size = depth_size = None
    for number, colour in list_frames(root / "color"):
        where = f"{root} frame {number}"
        pose_file, depth = root / "pose" / f"{number}.txt", root / "depth" / f"{number}.png"
        absent = [p for p in (pose_file, depth) if not p.is_file()]
        if absent:
            missing.append(f"{where}: {absent[0]} missing")
            continue
        pose = load_text_matrix(pose_file, (4, 4), "the pose")
        if not np.isfinite(pose).all():
            skipped.append(str(number))  # lost tracking: SensReader writes -inf
            continue
        colour_size = _same_size(colour, colour_size, "colour")
        depth_size = _same_size(depth, depth_size, "depth")
        pose, deviation = checked_pose(pose, str(pose_file))
        views.append(CameraView(f"color/{colour.name}", where, colour, shift_centres(K_depth_raw, 0.5), pose, *depth_size,
                                deviation, depth=depth, depth_scale=depth_scale,
                                image_K=shift_centres(K_colour_raw, 0.5), image_size=colour_size))
    if not views and not missing:
        raise IngestError(f"{root / 'pose'}: no frame has a valid pose ({len(skipped)} lost)")
    if views:
        _check_principal_point(K_colour_raw, colour_size, root / "intrinsic" / "intrinsic_color.txt")
        _check_principal_point(K_depth_raw, depth_size, root / "intrinsic" / "intrinsic_depth.txt")
    return ScanNetCapture(views, shift_centres(K_colour_raw, 0.5), colour_size, depth_size, missing, skipped)


def read_intrinsic(path: Path) -> np.ndarray:
    """The 3x3 K (ScanNet's pixels) of a 4x4 intrinsic file."""
    M = finite(load_text_matrix(path, (4, 4), "the intrinsics"), str(path), "the intrinsics")
    expected_zero = [M[0, 1], M[1, 0], M[2, 0], M[2, 1], M[0, 3], M[1, 3], M[2, 3], M[3, 0], M[3, 1], M[3, 2]]
    if np.abs(expected_zero).max() > 1e-9 or M[2, 2] != 1 or M[3, 3] != 1:
        raise IngestError(f"{path}: must be [[fx 0 cx 0] [0 fy cy 0] [0 0 1 0] [0 0 0 1]] (no skew)")
    return pinhole(M[0, 0], M[1, 1], M[0, 2], M[1, 2], str(path))


def _check_extrinsics(folder: Path) -> None:
    for name in ("extrinsic_color.txt", "extrinsic_depth.txt"):
        if (folder / name).is_file():
            M = finite(load_text_matrix(folder / name, (4, 4), "the extrinsics"), str(folder / name), "the extrinsics")
            if np.abs(M - np.eye(4)).max() > 1e-6:
                raise IngestError(f"{folder / name}: not identity; colour and depth cameras that do not "
                                  "share centre and rotation are not supported")


def list_frames(folder: Path) -> list[tuple[int, Path]]:
    """(frame number, colour file) in numeric order."""
    if not folder.is_dir():
        raise IngestError(f"{folder}: colour folder missing")
    frames: dict[int, Path] = {}
    for path in folder.iterdir():
        if path.suffix.lower() not in COLOUR_SUFFIXES:
            continue
        if not (path.stem.isascii() and path.stem.isdigit()):
            raise IngestError(f"{path}: a colour frame's name must be its frame number (e.g. 0.jpg)")
        number = int(path.stem)
        if number in frames:
            raise IngestError(f"{path}: frame {number} also has {frames[number].name}")
        frames[number] = path
    if not frames:
        raise IngestError(f"{folder}: no colour frames (<number>.jpg)")
    return sorted(frames.items())


def _same_size(path: Path, size: tuple[int, int] | None, what: str) -> tuple[int, int]:
    this = image_size(path)
    if size is not None and this != size:
        raise IngestError(f"{path}: {what} image is {this[0]}x{this[1]}, other frames' {size[0]}x{size[1]}")
    return this


def _check_principal_point(K: np.ndarray, size: tuple[int, int], path: Path) -> None:
    # Colour exported resized (SensorData.py's image_size) keeps the full-size intrinsics.
    if not (0 < K[0, 2] < size[0] and 0 < K[1, 2] < size[1]):
        raise IngestError(f"{path}: the principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies outside the "
                          f"{size[0]}x{size[1]} images (were they exported resized?)")
