"""Source image files decoded whole or refused: no silent bad images.

libjpeg only warns about a truncated or corrupt JPEG and hands back the rows it did not find
as flat grey; ``cv2.imread`` passes such an image on. Here every JPEG is first decoded by
simplejpeg in strict mode, which raises on those warnings, then by OpenCV (the pixels every
import has stored); PNGs decode with OpenCV, which returns nothing for a damaged one. Either
failure is a ``BadImage`` naming the file and the frame.

EXIF orientation (a JPEG's APP1 Exif segment, a PNG's eXIf chunk: tag 0x0112) is read here and
applied as the viewer would (the values 1-8 of the TIFF spec); the caller checks the upright
image against its camera. Depth and label maps are taken as stored.
"""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import simplejpeg

from nrc_data.sources.imports import BadImage, IngestError, MissingFile

JPEG_START = b"\xff\xd8"
PNG_START = b"\x89PNG\r\n\x1a\n"


def read_file(path: Path, where: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise MissingFile(f"{where}: {path} missing") from None
    except OSError as e:
        raise IngestError(f"{where}: cannot read {path} ({e.strerror or e})") from None


def decode(data: bytes, path: Path, where: str) -> np.ndarray:
    """The image as stored (OpenCV's IMREAD_UNCHANGED: BGR(A), gray, 8 or 16 bit), decoded
    whole; BadImage otherwise."""
    if data[:2] == JPEG_START:
        try:
            simplejpeg.decode_jpeg(data)  # strict: raises where libjpeg would only warn
        except ValueError as e:
            raise BadImage(f"{where}: {path} is a damaged JPEG ({e})") from None
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim not in (2, 3) or image.size == 0:
        kind = "PNG" if data[:8] == PNG_START else "JPEG" if data[:2] == JPEG_START else "image"
        raise BadImage(f"{where}: {path} is not a readable {kind} (damaged or truncated)")
    return image


def read_colour(path: Path, where: str) -> tuple[np.ndarray, int]:
    """(rgb (H, W, 3) uint8, EXIF orientation 1-8): upright as its orientation says; an RGBA
    image (NeRF-synthetic) composited onto white, as NeRF tools do; 16-bit scaled to 8."""
    data = read_file(path, where)
    img = decode(data, path, where)
    if img.dtype != np.uint8:
        img = (img / 257).astype(np.uint8) if img.dtype == np.uint16 else img.astype(np.uint8)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        alpha = img[..., 3:4].astype(np.float32) / 255.0
        img = (img[..., :3] * alpha + 255.0 * (1 - alpha) + 0.5).astype(np.uint8)
    elif img.shape[2] != 3:
        raise BadImage(f"{where}: {path} has {img.shape[2]} channels (colour images have 1, 3 or 4)")
    orientation = exif_orientation(data)
    return apply_orientation(img[..., 2::-1], orientation).copy(), orientation


def read_map(path: Path, where: str, what: str) -> np.ndarray:
    """A single-channel map (depth, instance ids, a mask) as stored, decoded whole; a mask
    saved with 3 channels (DTU's) gives its largest channel."""
    img = decode(read_file(path, where), path, where)
    if img.ndim == 3:
        if what != "mask":
            raise BadImage(f"{where}: {path} has {img.shape[2]} channels; a {what} map has one")
        img = img[..., :3].max(axis=2)
    return img


# orientation -> (transpose first?, then flip: None, 0 (rows), 1 (columns), -1 (both)), the
# TIFF 6.0 meaning of each value: where the stored row 0 and column 0 lie when displayed.
_ORIENT = {1: (False, None), 2: (False, 1), 3: (False, -1), 4: (False, 0),
           5: (True, None), 6: (True, 1), 7: (True, -1), 8: (True, 0)}


def apply_orientation(image: np.ndarray, orientation: int) -> np.ndarray:
    """``image`` (H, W[, C]) as displayed under EXIF ``orientation`` (1: as stored)."""
    transpose, flip = _ORIENT.get(orientation, (False, None))
    if transpose:
        image = np.swapaxes(image, 0, 1)
    return image if flip is None else cv2.flip(np.ascontiguousarray(image), flip)


def exif_orientation(data: bytes) -> int:
    """The EXIF orientation tag of a JPEG or PNG file's bytes: 1-8, 1 where there is none (or
    it cannot be read: a viewer shows such an image as stored)."""
    tiff = _exif_of_jpeg(data) if data[:2] == JPEG_START else _exif_of_png(data) if data[:8] == PNG_START else None
    if not tiff or tiff[:4] not in (b"II*\0", b"MM\0*"):
        return 1
    order = "<" if tiff[:2] == b"II" else ">"
    try:
        (ifd,) = struct.unpack_from(order + "I", tiff, 4)
        (count,) = struct.unpack_from(order + "H", tiff, ifd)
        for i in range(count):
            tag, kind, n, value = struct.unpack_from(order + "HHI4s", tiff, ifd + 2 + 12 * i)
            if tag == 0x0112 and kind == 3 and n == 1:  # orientation: one SHORT, held in the entry
                (orientation,) = struct.unpack_from(order + "H", value)
                return orientation if orientation in _ORIENT else 1
    except struct.error:
        return 1
    return 1


def _exif_of_jpeg(data: bytes) -> bytes | None:
    """The TIFF block of the first APP1 "Exif" segment before the image data."""
    at = 2
    while at + 4 <= len(data) and data[at] == 0xFF:
        marker = data[at + 1]
        if marker in (0xD9, 0xDA):  # end of image, start of scan: no more headers
            return None
        (length,) = struct.unpack_from(">H", data, at + 2)
        if marker == 0xE1 and data[at + 4:at + 10] == b"Exif\0\0":
            return data[at + 10:at + 2 + length]
        at += 2 + length
    return None


def _exif_of_png(data: bytes) -> bytes | None:
    """The eXIf chunk's TIFF block, if one comes before the image data."""
    at = 8
    while at + 8 <= len(data):
        length, kind = struct.unpack_from(">I4s", data, at)
        if kind == b"eXIf":
            return data[at + 8:at + 8 + length]
        if kind == b"IDAT":
            return None
        at += 12 + length
    return None
