"""Image codecs of the contract: RGB as JPEG (or PNG), depth and instance maps as 16-bit grey
PNG, three-channel maps (normals) as 16-bit RGB PNG.

Each is a ``Codec`` (``JPEG``, ``PNG16``, ``PNG16X3``), which the field table (fields.py) names per field:
what writes a field's member, and what decodes it, straight into a batch's buffer in the loader.
Also the encoding of figures (preview sheets, codebook images) by their file name's extension.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import simplejpeg

from nrc_data.run.errors import ConfigError

# rgb.jpg's JPEG quality: rendered frames (collect) at JPEG_QUALITY; frames from outside (real
# captures, THOR) at SOURCE_JPEG_QUALITY, higher: their images are re-encoded once on the way
# in, and never again.
JPEG_QUALITY = 90
SOURCE_JPEG_QUALITY = 95


def encode_rgb_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")  # what a figure (preview, codebook) is written as, by its name


def check_image_name(path: Path) -> Path:
    """``path`` as a Path; ValueError naming ``--out`` unless its extension is an image's."""
    path = Path(path)
    if path.suffix.lower() not in IMAGE_EXTENSIONS:
        raise ConfigError("out", f"{path}: must end in {', '.join(IMAGE_EXTENSIONS)} "
                         "(the image is encoded by its extension)")
    return path


def encode_image_as(path: Path, rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB encoded as ``path``'s extension says (PNG or JPEG)."""
    suffix = check_image_name(path).suffix.lower()
    ok, buf = cv2.imencode(suffix, np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise RuntimeError(f"{suffix} encoding failed")
    return buf.tobytes()


# Rows left unfiltered: on depth and instance maps libpng's adaptive filters (Paeth mostly)
# made files no smaller (depth 1787 vs 1494 bytes at 128 px, ids 834 vs 862) and decoding
# 1.5-1.8x slower (the loader's largest cost), encoding 2.7x slower. OpenCV < 4.11 lacks the flag.
_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1] + (
    [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE] if hasattr(cv2, "IMWRITE_PNG_FILTER") else [])


def encode_png16(image: np.ndarray) -> bytes:
    """(H, W) uint16 as a grey 16-bit PNG, or (H, W, 3) as an RGB one (channel 0 its red)."""
    if image.ndim == 3:
        image = np.ascontiguousarray(image[..., ::-1])  # OpenCV writes BGR
    ok, buf = cv2.imencode(".png", image.astype(np.uint16, copy=False), _PNG_PARAMS)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def decode_rgb(data: bytes) -> np.ndarray:
    """Encoded JPEG or PNG bytes to (H, W, 3) uint8 RGB."""
    img = _cv2_decode(data, cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a decodable image")
    return img[..., ::-1]


def _cv2_decode(data: bytes, flags: int) -> np.ndarray | None:
    """cv2.imdecode, its errors (an empty buffer, a size it cannot allocate) as ValueError."""
    try:
        return cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as e:
        raise ValueError(f"image does not decode ({str(e).strip().splitlines()[-1]})") from None


def decode_png16(data: bytes, out: np.ndarray | None = None) -> np.ndarray:
    """16-bit PNG bytes to (H, W) uint16, without the 8-bit conversion of generic decoders;
    into ``out`` (H, W) uint16 when given (ValueError if its shape differs).

    The PNGs this project writes (grey, 16 bits, rows unfiltered) are inflated with zlib and
    byte-swapped by numpy straight into the output: 1.3x faster than OpenCV, whose libpng swaps
    in a pass of its own (the loader's largest cost after JPEG). Others go to OpenCV."""
    return _decode_png16(data, out, 1)


def decode_png16x3(data: bytes, out: np.ndarray | None = None) -> np.ndarray:
    """16-bit RGB PNG bytes to (H, W, 3) uint16 (channel 0 its red), as ``decode_png16`` decodes
    grey ones (the fast path for ours, OpenCV for others); into ``out`` (H, W, 3) uint16 when given."""
    return _decode_png16(data, out, 3)


def _decode_png16(data: bytes, out: np.ndarray | None, channels: int) -> np.ndarray:
    img = _decode_unfiltered_png16(data, out, channels)
    if img is None:
        img = _cv2_decode(data, cv2.IMREAD_UNCHANGED)
        if img is None or img.dtype != np.uint16 or img.shape[2:] != ((channels,) if channels > 1 else ()):
            raise ValueError("not a single-channel 16-bit PNG" if channels == 1 else f"not a {channels}-channel 16-bit PNG")
        return into_buffer(img if channels == 1 else img[..., ::-1], out)  # OpenCV reads BGR
    return img


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


# IHDR after the size: bit depth 16, the colour type (grey 0, RGB 2), deflate, adaptive filters, no interlace
_HEADER16 = {1: bytes([16, 0, 0, 0, 0]), 3: bytes([16, 2, 0, 0, 0])}


def _decode_unfiltered_png16(data: bytes, out: np.ndarray | None, channels: int = 1) -> np.ndarray | None:
    """The fast path of ``decode_png16`` (``channels`` 1) and ``decode_png16x3`` (3); None for a
    PNG it does not cover (OpenCV's then). Checks every chunk's CRC and zlib's Adler-32, as
    libpng does: a damaged file is a ValueError, never an image."""
    if data[:8] != _PNG_SIGNATURE or data[8:16] != b"\0\0\0\x0dIHDR" or data[24:29] != _HEADER16[channels]:
        return None
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if not (0 < width < 2**31 and 0 < height < 2**31):
        raise ValueError(f"PNG of {width} x {height} pixels")
    pos, idat, after_idat = 8, [], False
    while True:
        if pos + 12 > len(data):
            raise ValueError("truncated PNG")
        size = int.from_bytes(data[pos:pos + 4], "big")
        end = pos + 8 + size
        kind = data[pos + 4:end]
        if zlib.crc32(kind) != int.from_bytes(data[end:end + 4], "big"):
            raise ValueError(f"PNG chunk {data[pos + 4:pos + 8]!r}: CRC mismatch")
        if kind[:4] == b"IDAT":
            if after_idat:  # IDAT chunks must be consecutive
                return None
            idat.append(kind[4:])
        elif kind[:4] == b"IEND":
            break
        elif pos > 8 and kind[0] < 97:  # a critical chunk other than IHDR, IDAT, IEND (PLTE)
            return None
        else:
            after_idat = bool(idat)
        pos = end + 4
    row = 1 + 2 * width * channels  # a filter-type byte, then big-endian samples
    stream = idat[0] if len(idat) == 1 else b"".join(idat)
    inflate = zlib.decompressobj()
    try:  # never more than the header's size (+1, to tell more): a small file can inflate to GBs
        raw = inflate.decompress(stream, height * row + 1)
    except zlib.error as e:
        raise ValueError(f"PNG image data: {e}") from None
    if len(raw) != height * row or not inflate.eof:  # eof: complete, its Adler-32 checked
        raise ValueError("PNG image data of the wrong size")
    if raw[::row].count(0) != height:  # filtered rows (written elsewhere): OpenCV undoes the filters
        return None
    rows = np.frombuffer(raw, np.uint8).reshape(height, row)
    shape = (height, width) if channels == 1 else (height, width, channels)
    if out is None:
        out = np.empty(shape, np.uint16)
    else:
        check_shape(shape, out)
    out[...] = rows[:, 1:].view(">u2").reshape(shape)
    return out


def check_shape(shape: tuple, out: np.ndarray) -> None:
    """ImageShapeError unless an image of ``shape`` fits the buffer ``out``."""
    if tuple(shape) != out.shape:
        raise ImageShapeError(shape, out.shape)


def into_buffer(img: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    """A decoded image copied into ``out`` when given (ImageShapeError if it does not fit)."""
    if out is None:
        return img
    check_shape(img.shape, out)
    out[...] = img
    return out


class ImageShapeError(ValueError):
    """An image of another shape than the buffer it is decoded into."""

    def __init__(self, shape: tuple, expected: tuple):
        super().__init__(f"image of shape {tuple(shape)}, expected {tuple(expected)}")
        self.shape = tuple(shape)


def decode_image(data: bytes, out: np.ndarray | None = None) -> np.ndarray:
    """Encoded RGB to (H, W, 3) uint8: JPEG with simplejpeg (the fastest decoder measured here),
    anything else with OpenCV; into ``out`` (H, W, 3) uint8 when given (ImageShapeError if
    the image has another shape)."""
    if data[:2] != b"\xff\xd8":
        return into_buffer(decode_rgb(data), out)
    try:
        img = simplejpeg.decode_jpeg(data, colorspace="RGB", buffer=out)
    except ValueError:
        if out is not None:  # too large for ``out``, or corrupt (then this raises ValueError)
            img = simplejpeg.decode_jpeg(data, colorspace="RGB")
            raise ImageShapeError(img.shape, out.shape) from None
        raise
    if out is not None:  # a smaller image is decoded into the start of ``out``
        check_shape(img.shape, out)
    return img


@dataclass(frozen=True)
class Codec:
    """How a field's member is written and read."""

    name: str
    encode: Callable[[np.ndarray, int], bytes]
    """its stored array to the member's bytes, ``encode(image, jpeg_quality)`` (the quality: a
    lossy codec's; the others take none)"""
    decode: Callable[..., np.ndarray]
    """the member's bytes to its stored array, ``decode(data, out=None)``: into ``out`` when given
    (ImageShapeError if the image does not fit it); ValueError for bytes that do not decode"""


def _encode_png16(image: np.ndarray, jpeg_quality: int) -> bytes:
    return encode_png16(image)  # lossless: no quality


JPEG = Codec("jpeg", encode_rgb_jpeg, decode_image)  # (H, W, 3) uint8 RGB; a PNG member decodes too
PNG16 = Codec("png16", _encode_png16, decode_png16)  # (H, W) uint16
PNG16X3 = Codec("png16x3", _encode_png16, decode_png16x3)  # (H, W, 3) uint16, lossless
