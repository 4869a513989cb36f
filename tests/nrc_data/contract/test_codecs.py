"""Image decoding against OpenCV (libpng / libjpeg) as the reference: the fast 16-bit PNG path,
its fall-back for PNGs written elsewhere, decoding into a given buffer, and damage."""

import tracemalloc
import zlib

import cv2
import numpy as np
import pytest

from nrc_data.contract.codecs import ImageShapeError, _decode_unfiltered_png16, decode_image, decode_png16, encode_png16
from nrc_data.contract.tar import TarShardWriter
from nrc_data.loading import make_loader


def depth_like(h=40, w=56, seed=0):
    """Piecewise-constant millimetres with a gradient, values above 255 (16 bits matter)."""
    rng = np.random.default_rng(seed)
    img = np.add.outer(np.arange(h) * 37, np.arange(w) * 11).astype(np.uint16) + 1000
    img[rng.random((h, w)) < 0.1] = 0
    img[5:15, 7:30] = rng.integers(0, 65535, dtype=np.uint16)
    return img


def reference(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def split_idat(data: bytes, parts: int) -> bytes:
    """The same PNG with its image data spread over ``parts`` IDAT chunks."""
    pos = 33
    size = int.from_bytes(data[pos:pos + 4], "big")
    assert data[pos + 4:pos + 8] == b"IDAT"
    body = data[pos + 8:pos + 8 + size]
    cuts = np.linspace(0, len(body), parts + 1).astype(int)
    chunks = b"".join(len(c).to_bytes(4, "big") + b"IDAT" + c + zlib.crc32(b"IDAT" + c).to_bytes(4, "big")
                      for c in (body[a:b] for a, b in zip(cuts[:-1], cuts[1:])))
    return data[:pos] + chunks + data[pos + 12 + size:]


OURS_UNFILTERED = hasattr(cv2, "IMWRITE_PNG_FILTER")  # else our PNGs take the fall-back too


@pytest.mark.parametrize("make, fast", [
    (lambda img: encode_png16(img), OURS_UNFILTERED),  # ours: rows unfiltered
    (lambda img: split_idat(encode_png16(img), 3), OURS_UNFILTERED),  # several IDAT chunks
    (lambda img: cv2.imencode(".png", img)[1].tobytes(), False),  # OpenCV's default filters
    (lambda img: cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 9])[1].tobytes(), False),
])
def test_png16_decodes_as_opencv_does(make, fast):
    img = depth_like()
    data = make(img)
    np.testing.assert_array_equal(reference(data), img)
    assert (_decode_unfiltered_png16(data, None) is not None) == fast
    np.testing.assert_array_equal(decode_png16(data), img)
    out = np.full((40, 56), 7, np.uint16)
    assert decode_png16(data, out) is out
    np.testing.assert_array_equal(out, img)
    with pytest.raises(ImageShapeError, match=r"\(40, 56\), expected \(56, 40\)"):
        decode_png16(data, np.empty((56, 40), np.uint16))


@pytest.mark.parametrize("make, fast", [
    (lambda img: encode_png16(img), OURS_UNFILTERED),  # ours: rows unfiltered
    (lambda img: split_idat(encode_png16(img), 3), OURS_UNFILTERED),
    (lambda img: cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))[1].tobytes(), False),  # OpenCV's filters
])
def test_a_three_channel_png16_decodes_as_opencv_does_red_first(make, fast):
    from nrc_data.contract.codecs import decode_png16x3

    rng = np.random.default_rng(4)
    img = np.stack([depth_like(), rng.integers(0, 65536, (40, 56)), 65535 - depth_like()], -1).astype(np.uint16)
    data = make(img)
    np.testing.assert_array_equal(reference(data)[..., ::-1], img)  # OpenCV reads BGR: channel 0 is red
    assert (_decode_unfiltered_png16(data, None, 3) is not None) == fast
    np.testing.assert_array_equal(decode_png16x3(data), img)
    out = np.zeros((40, 56, 3), np.uint16)
    assert decode_png16x3(data, out) is out
    np.testing.assert_array_equal(out, img)
    with pytest.raises(ImageShapeError):
        decode_png16x3(data, np.empty((40, 56), np.uint16))
    with pytest.raises(ValueError, match="not a single-channel 16-bit PNG"):
        decode_png16(data)
    with pytest.raises(ValueError, match="not a 3-channel 16-bit PNG"):
        decode_png16x3(encode_png16(depth_like()))
    damaged = bytearray(data)
    damaged[len(data) // 2] ^= 0x5A
    with pytest.raises(ValueError):
        decode_png16x3(bytes(damaged))


def test_a_damaged_png16_is_an_error_not_an_image():
    data = encode_png16(depth_like())
    for where in (20, 40, len(data) // 2, len(data) - 20):  # IHDR size, IDAT header, data, data
        damaged = bytearray(data)
        damaged[where] ^= 0x5A
        with pytest.raises(ValueError):
            decode_png16(bytes(damaged))
    with pytest.raises(ValueError):
        decode_png16(data[: len(data) // 2])
    with pytest.raises(ValueError, match="16-bit"):
        decode_png16(cv2.imencode(".png", depth_like().astype(np.uint8))[1].tobytes())


def test_rgb_decodes_as_opencv_does_into_a_buffer_or_not():
    rng = np.random.default_rng(1)
    rgb = cv2.GaussianBlur(rng.integers(0, 255, (32, 48, 3), dtype=np.uint8), (5, 5), 0)
    for data in (cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes(),
                 cv2.imencode(".png", rgb[..., ::-1])[1].tobytes()):
        expected = reference(data)[..., ::-1]  # OpenCV decodes to BGR
        fresh = decode_image(data)
        out = np.zeros((32, 48, 3), np.uint8)
        assert decode_image(data, out) is not None
        for got in (fresh, out):
            assert np.abs(got.astype(int) - expected).max() <= 2  # libjpeg builds may round apart
        np.testing.assert_array_equal(out, fresh)
        for shape in ((16, 48, 3), (64, 48, 3)):  # the buffer too small, and too large
            with pytest.raises(ImageShapeError, match=r"\(32, 48, 3\)"):
                decode_image(data, np.zeros(shape, np.uint8))


def grey16_png(width: int, height: int, raw: bytes) -> bytes:
    """A 16-bit grey PNG, CRCs valid, of header ``width`` x ``height`` and image data ``raw``."""
    def chunk(kind, body):
        return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")
    header = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([16, 0, 0, 0, 0])
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


def test_a_png_header_that_lies_is_a_value_error_not_a_crash():
    assert decode_png16(grey16_png(2, 1, bytes(5))).shape == (1, 2)  # the builder makes valid PNGs
    for width, height, raw in [(0, 5, bytes(5)), (5, 0, b""), (2**31 - 1, 2**31 - 1, bytes(10)),
                               (2**32 - 1, 3, bytes(10))]:
        with pytest.raises(ValueError):  # not MemoryError, OverflowError or an empty image
            decode_png16(grey16_png(width, height, raw))
    for empty in (decode_png16, decode_image):
        with pytest.raises(ValueError):
            empty(b"")


def test_a_png_that_inflates_past_its_header_stops_there():
    # 48 x 48 pixels declared, 64 MB of image data in a ~64 kB file: refused without inflating it
    bomb = grey16_png(48, 48, bytes(64 << 20))
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match="wrong size"):
            decode_png16(bomb)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 << 20


def stored_png16(img: np.ndarray, interlaced: bool) -> bytes:
    """A 16-bit grey PNG of ``img`` (H, W) uint16, rows unfiltered and deflate blocks stored
    (uncompressed), so that a flipped bit in its image data leaves a well-formed stream whose
    pixels are wrong: only the checksums (chunk CRC, zlib's Adler-32) can tell. Interlaced
    (Adam7), our fast path hands it to OpenCV (libpng) whole."""
    def chunk(kind, body):
        return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")
    h, w = img.shape
    passes = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))
    subimages = [img[y0::dy, x0::dx] for x0, y0, dx, dy in passes] if interlaced else [img]
    raw = b"".join(b"\0" + row.astype(">u2").tobytes() for sub in subimages if sub.size for row in sub)
    header = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([16, 0, 0, 0, int(interlaced)])
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, 0)) + chunk(b"IEND", b"")


def flip_in_image_data(data: bytes) -> bytes:
    """One bit flipped in the middle of a PNG's IDAT data."""
    start = data.index(b"IDAT") + 4
    size = int.from_bytes(data[start - 8:start - 4], "big")
    damaged = bytearray(data)
    damaged[start + size // 2] ^= 0x10
    return bytes(damaged)


@pytest.mark.parametrize("interlaced", [False, True], ids=["fast path", "OpenCV fall-back"])
def test_a_depth_png_damaged_inside_a_pair_shard_is_skipped_and_counted_by_the_loader(tiny_pairs, tmp_path, interlaced):
    import webdataset as wds

    samples = list(wds.WebDataset(str(sorted((tiny_pairs / "train").glob("*.tar"))[0]), shardshuffle=False))
    bad = samples[1]["__key__"]
    with open(tmp_path / "bad.tar", "wb") as f:
        writer = TarShardWriter(f)
        for s in samples:
            for name in sorted(k for k in s if not k.startswith("__")):
                data = s[name]
                if name == "src_depth.png":  # every depth re-encoded, so that the path is the one tested
                    data = stored_png16(reference(data), interlaced)
                    np.testing.assert_array_equal(reference(data), reference(s[name]))
                    assert (_decode_unfiltered_png16(data, None) is None) == interlaced
                    if s["__key__"] == bad:
                        data = flip_in_image_data(data)
                        body = data[data.index(b"IDAT") + 4:-16]
                        zlib.decompress(body[2:-4], -15)  # the stream still inflates: only checksums tell
                writer.add(f"{s['__key__']}.{name}", data)
        writer.close()
    loader = make_loader(str(tmp_path / "bad.tar"), batch_size=1, num_workers=0, shuffle=False)
    with pytest.warns(UserWarning, match=bad):
        keys = [k for batch in loader for k in batch["__key__"]]
    assert sorted(keys) == sorted(s["__key__"] for s in samples if s["__key__"] != bad)
    assert loader.skipped == 1
