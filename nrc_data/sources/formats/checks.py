"""Checks and small conversions the readers share; each raises a one-line IngestError naming
where the value came from. The ranges every number must lie in:

- image sizes: integers in [1, MAX_SIZE] (JPEG's and PNG's practical limit);
- focal lengths: (0, MAX_FOCAL] pixels; the principal point within the image widened by its
  own size on each side (cx in [-W, 2W], cy in [-H, 2H]);
- distortion coefficients: |k1|, |k2|, |k3|, |p1|, |p2| at most MAX_DISTORTION;
- poses: finite, rotation within 1e-2 of orthonormal (repaired to the nearest rotation, see
  geometry.camera.orthonormalise_pose), camera centres within MAX_COORDINATE of the origin
  (the index stores poses as float32).
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import cv2
import numpy as np

from nrc_data.geometry.camera import orthonormalise_pose
from nrc_data.sources.imports import IngestError

MAX_SIZE = 65535
MAX_FOCAL = 1e6
MAX_DISTORTION = 10.0
MAX_COORDINATE = 1e6


def finite(values, where: str, what: str) -> np.ndarray:
    """``values`` as a float64 array; IngestError naming ``where`` if any is NaN or infinite."""
    try:
        with np.errstate(over="ignore"):
            array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise IngestError(f"{where}: {what} must be numbers") from None
    if not np.isfinite(array).all():
        if array.size <= 8:
            raise IngestError(f"{where}: {what} must be finite, got {_show(array)}")
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(array))[0])
        raise IngestError(f"{where}: {what} must be finite, got {array[index]:g} at index {list(index)}")
    return array


def _show(array: np.ndarray) -> str:
    return " ".join(f"{v:g}" for v in np.ravel(array))


def number(value, where: str, what: str, low: float = -math.inf, high: float = math.inf,
           open_low: bool = False) -> float:
    """A JSON or text number as a float in [low, high] (``open_low``: (low, high]); IngestError
    for a bool, a string, NaN, an infinity or one out of range."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise IngestError(f"{where}: {what} must be a number, got {value!r}")
    try:
        x = float(value)
    except OverflowError:  # an int past float's range (JSON's 1e400 written as digits)
        raise IngestError(f"{where}: {what} must be a finite number, got one of {len(str(value))} digits") from None
    if not math.isfinite(x):
        raise IngestError(f"{where}: {what} must be finite, got {x!r}")
    if x < low or x > high or (open_low and x == low):
        bounds = f"{'(' if open_low else '['}{low:g}, {high:g}]"
        raise IngestError(f"{where}: {what} must be in {bounds}, got {x:g}")
    return x


def positive_int(value, where: str, what: str) -> int:
    """A size in [1, MAX_SIZE] given as an int, a whole float (from a float array) or a string of digits."""
    shown = repr(value) if isinstance(value, str) else (str(value) if len(str(value)) < 20 else f"{str(value)[:12]}...")
    if isinstance(value, str) and value.isascii() and value.isdigit():
        n = int(value)
    elif isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        n = int(value)
    elif isinstance(value, (float, np.floating)) and np.isfinite(value) and float(value).is_integer():
        n = int(value)
    else:
        raise IngestError(f"{where}: {what} must be a positive integer, got {shown}")
    if not 1 <= n <= MAX_SIZE:
        raise IngestError(f"{where}: {what} must be an integer in [1, {MAX_SIZE}], got {shown}")
    return n


def checked_pose(matrix, where: str) -> tuple[np.ndarray, float]:
    """(pose, deviation): a (4, 4) cam2world with its rotation repaired to the nearest rotation,
    and how far it was off (see the module's ranges); IngestError otherwise."""
    M = finite(matrix, where, "the pose")
    if M.shape != (4, 4):
        raise IngestError(f"{where}: the pose must be a 4x4 matrix, got shape {M.shape}")
    try:
        pose, deviation = orthonormalise_pose(M)
    except ValueError as e:
        raise IngestError(f"{where}: pose is not a rigid transform ({e})") from None
    if np.abs(pose[:3, 3]).max() > MAX_COORDINATE:
        raise IngestError(f"{where}: the camera centre {_show(pose[:3, 3])} lies farther than {MAX_COORDINATE:g} "
                          "from the origin")
    return pose, deviation


def pose_from_rt(rotation, translation, where: str) -> tuple[np.ndarray, float]:
    """``checked_pose`` of the cam2world with this (3, 3) rotation and (3,) camera centre."""
    M = np.eye(4)
    M[:3, :3] = finite(rotation, where, "the rotation").reshape(3, 3)
    M[:3, 3] = finite(translation, where, "the translation").reshape(3)
    return checked_pose(M, where)


def pinhole(fx, fy, cx, cy, where: str, size: tuple[int, int] | None = None) -> np.ndarray:
    """(3, 3) K; IngestError unless finite with focal lengths in (0, MAX_FOCAL] and, for an
    image of ``size`` (W, H), the principal point in [-W, 2W] x [-H, 2H]."""
    fx, fy = (number(v, where, name, 0.0, MAX_FOCAL, open_low=True) for v, name in ((fx, "fx"), (fy, "fy")))
    if size is None:
        cx, cy = (number(v, where, name) for v, name in ((cx, "cx"), (cy, "cy")))
    else:
        cx = number(cx, where, "cx", -size[0], 2.0 * size[0])
        cy = number(cy, where, "cy", -size[1], 2.0 * size[1])
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def distortion_coefficients(values: dict, where: str) -> np.ndarray | None:
    """OpenCV's (k1, k2, p1, p2, k3) from {name: value} (missing ones 0), each within
    MAX_DISTORTION; None when all are 0."""
    coeffs = np.array([number(values.get(k, 0.0), where, k, -MAX_DISTORTION, MAX_DISTORTION)
                       for k in ("k1", "k2", "p1", "p2", "k3")])
    return coeffs if coeffs.any() else None


def shift_centres(K: np.ndarray, delta: float) -> np.ndarray:
    """K with the principal point moved by ``delta`` pixels in x and y: +0.5 takes a K whose
    pixel centres sit at integers (OpenCV, IDR, ScanNet) to the contract's, -0.5 back."""
    out = np.array(K, dtype=np.float64)
    out[0, 2] += delta
    out[1, 2] += delta
    return out


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of the stored pixel grid, from the PNG or JPEG header (other formats:
    decoded with OpenCV). An EXIF orientation is ignored here; ``pixels`` applies it and then
    refuses an image whose upright size is not the one its camera was given."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
            if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
                w, h = struct.unpack(">II", head[16:24])
            elif head[:2] == b"\xff\xd8":
                f.seek(2)
                w, h = _jpeg_size(f, path)
            else:
                w, h = _decoded_size(path)
    except FileNotFoundError:
        raise IngestError(f"{path}: image missing") from None
    except OSError as e:
        raise IngestError(f"{path}: cannot read the image ({e.strerror or e})") from None
    if w <= 0 or h <= 0:
        raise IngestError(f"{path}: the image header gives a size of {w}x{h}")
    return int(w), int(h)


_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(f, path: Path) -> tuple[int, int]:
    """Walk the JPEG segments (each 0xFF, a marker, a length) to the first start-of-frame."""
    while True:
        if f.read(1) != b"\xff":
            raise IngestError(f"{path}: not a readable JPEG (no frame header)")
        marker = f.read(1)
        while marker == b"\xff":  # fill bytes
            marker = f.read(1)
        if not marker or marker[0] in (0xD9, 0xDA):  # end of file or image data before a frame
            raise IngestError(f"{path}: not a readable JPEG (no frame header)")
        code = marker[0]
        if code == 0x01 or 0xD0 <= code <= 0xD8:
            continue  # markers without a length
        length = f.read(2)
        if len(length) < 2:
            raise IngestError(f"{path}: not a readable JPEG (truncated header)")
        if code in _SOF:
            frame = f.read(5)  # precision, height, width
            if len(frame) < 5:
                raise IngestError(f"{path}: not a readable JPEG (truncated frame header)")
            h, w = struct.unpack(">HH", frame[1:5])
            return w, h
        f.seek(struct.unpack(">H", length)[0] - 2, 1)


def _decoded_size(path: Path) -> tuple[int, int]:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)  # as stored: EXIF orientation ignored
    if image is None:
        raise IngestError(f"{path}: not an image OpenCV can read")
    return image.shape[1], image.shape[0]


def load_text_matrix(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    """A whitespace-separated matrix file (poses, intrinsics) as float64; values may be inf or
    nan (the caller decides); IngestError if unreadable or of another shape."""
    try:
        rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    except FileNotFoundError:
        raise IngestError(f"{path}: {what} file missing") from None
    except (OSError, UnicodeDecodeError) as e:
        raise IngestError(f"{path}: cannot read {what} ({e})") from None
    try:
        values = [[float(v) for v in row] for row in rows]
    except ValueError:
        raise IngestError(f"{path}: {what} holds something that is not a number") from None
    if len(values) != shape[0] or any(len(row) != shape[1] for row in values):
        raise IngestError(f"{path}: {what} must be {shape[0]} rows of {shape[1]} numbers, "
                          f"got {len(values)} row(s) of {sorted({len(r) for r in values})}")
    return np.array(values, dtype=np.float64)
