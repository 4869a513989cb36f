"""Source images decoded whole or refused (sources/formats/images.py): a truncated or corrupt
JPEG that OpenCV would pass on as grey rows is an error naming the file and frame; EXIF
orientation applied as OpenCV's IMREAD_COLOR applies it."""

import cv2
import numpy as np
import pytest
from capture_writers import truncated, with_exif_orientation

from nrc_data.sources.formats.images import exif_orientation, read_colour, read_map
from nrc_data.sources.imports import BadImage, MissingFile


def picture(h=24, w=32) -> np.ndarray:
    """BGR with structure in both axes, so each orientation gives another array."""
    v, u = np.mgrid[0:h, 0:w]
    return np.dstack([u * 7 % 256, v * 11 % 256, (u * v) % 256]).astype(np.uint8)


def test_a_truncated_jpeg_that_opencv_reads_is_refused_naming_the_file_and_frame(tmp_path):
    path = tmp_path / "frame-000003.color.jpg"
    cv2.imwrite(str(path), picture(48, 64))
    truncated(path)
    assert cv2.imread(str(path)) is not None  # libjpeg only warns: grey rows where the data ends
    with pytest.raises(BadImage, match=rf"^seq frame-000003: {path} is a damaged JPEG \(Premature end of JPEG file\)$"):
        read_colour(path, "seq frame-000003")


def test_a_jpeg_corrupt_inside_and_a_truncated_png_are_refused(tmp_path):
    ok, data = cv2.imencode(".jpg", picture(48, 64))
    data = bytearray(data.tobytes())
    data[len(data) // 2:len(data) // 2 + 40] = bytes(40)
    (tmp_path / "a.jpg").write_bytes(bytes(data))
    with pytest.raises(BadImage, match="a.jpg is a damaged JPEG .*Corrupt JPEG data"):
        read_colour(tmp_path / "a.jpg", "f")
    cv2.imwrite(str(tmp_path / "d.png"), np.full((24, 32), 1500, np.uint16))
    truncated(tmp_path / "d.png")
    with pytest.raises(BadImage, match="d.png is not a readable PNG"):
        read_map(tmp_path / "d.png", "f", "depth")
    with pytest.raises(MissingFile, match="none.png missing"):
        read_map(tmp_path / "none.png", "f", "depth")


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
@pytest.mark.parametrize("order", ["MM", "II"])
def test_every_exif_orientation_is_applied_as_opencv_applies_it(tmp_path, suffix, order):
    ok, data = cv2.imencode(suffix, picture())
    for orientation in range(1, 9):
        tagged = with_exif_orientation(data.tobytes(), orientation, order)
        assert exif_orientation(tagged) == orientation
        (tmp_path / f"o{suffix}").write_bytes(tagged)
        rgb, seen = read_colour(tmp_path / f"o{suffix}", "f")
        upright = cv2.imdecode(np.frombuffer(tagged, np.uint8), cv2.IMREAD_COLOR)  # OpenCV applies it
        assert seen == orientation and rgb.shape[:2] == upright.shape[:2]
        np.testing.assert_array_equal(rgb, upright[..., ::-1])
    assert exif_orientation(data.tobytes()) == 1


def test_colour_images_of_other_kinds_and_maps_of_one_channel(tmp_path):
    cv2.imwrite(str(tmp_path / "g.png"), picture()[..., 0])
    cv2.imwrite(str(tmp_path / "w.png"), np.zeros((4, 5, 4), np.uint8))  # transparent: white
    cv2.imwrite(str(tmp_path / "d.png"), np.full((4, 5), 514, np.uint16))
    cv2.imwrite(str(tmp_path / "rgb.png"), picture())
    assert (read_colour(tmp_path / "g.png", "f")[0] == picture()[..., :1]).all()
    assert (read_colour(tmp_path / "w.png", "f")[0] == 255).all()
    assert (read_colour(tmp_path / "d.png", "f")[0] == 2).all()
    assert read_map(tmp_path / "d.png", "f", "depth").dtype == np.uint16
    np.testing.assert_array_equal(read_map(tmp_path / "rgb.png", "f", "mask"), picture().max(axis=2))
    with pytest.raises(BadImage, match="rgb.png has 3 channels; a depth map has one"):
        read_map(tmp_path / "rgb.png", "f", "depth")
