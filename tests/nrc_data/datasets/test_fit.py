"""Hints for an import that does not fit the model (datasets/fit.py): its depths outside the
renderer's near and far, frames too large; the suggested scale checked by its closed form."""

import numpy as np
import pytest

from nrc_data.datasets.fit import MAX_SIDE, Fit, fit_hints, measure_fit

NEAR, FAR = 0.4, 5.5


@pytest.mark.parametrize("depth, scale, suggested", [
    ((1.0, 9.0), 1.0, 0.49),  # fits at any scale in [0.4, 0.61]: their geometric middle, 0.495, to 2 digits
    ((2.0, 18.0), 2.0, 0.49),  # the same world already scaled by 2: the scale is the import's whole
    ((0.1, 1.0), 1.0, 4.7),  # a small object: scaled up, into [4, 5.5]
])
def test_a_depth_range_outside_the_renderers_is_told_the_scale_that_brings_it_inside(depth, scale, suggested):
    (line,) = fit_hints(Fit((320, 240), depth, "depth", scale), NEAR, FAR)
    assert f"`scale` {suggested:g} brings them to" in line
    k = suggested / scale
    assert NEAR <= depth[0] * k and depth[1] * k <= FAR  # inside, by the closed form


def test_a_span_wider_than_the_renderers_brings_the_far_end_in_and_says_what_is_lost():
    """The statue's LLFF bounds: 0.7 to 15.7 m, a span of 22 against the renderer's 13.75."""
    (line,) = fit_hints(Fit((320, 240), (0.7, 15.7), "near_far", 1.0), NEAR, FAR)
    assert "(the sampled frames' near_far)" in line and "a wider span than any scale fits in: `scale` 0.35" in line
    assert "brings the far end to 5.49 and the near end to 0.245" in line and "--config" in line


def test_fitting_data_get_no_hint_and_large_frames_the_resize_that_keeps_their_aspect():
    assert fit_hints(Fit((128, 128), (0.5, 5.0), "depth", 1.0), NEAR, FAR) == []
    assert fit_hints(Fit((MAX_SIDE, MAX_SIDE), None, None, 1.0), NEAR, FAR) == []
    (line,) = fit_hints(Fit((1600, 1200), None, None, 1.0), NEAR, FAR)
    assert line.startswith("frames of 1600x1200: the model encodes each source frame whole")
    assert line.endswith("`resize` 512x384 keeps the aspect at 512 px")


def test_measured_from_the_sampled_depth_maps_else_the_records_near_far(tmp_path):
    from conftest import look_at_origin, write_frames

    from nrc_data.contract.records import Frame, frame_record
    from nrc_data.contract.writer import FrameStore

    poses = [look_at_origin([2.0, 0.5, 0.1 * t + 1.0]) for t in range(4)]
    fit = measure_fit(write_frames(tmp_path / "d", poses, size=(32, 24)))  # every depth 2 m
    assert fit == Fit((32, 24), (2.0, 2.0), "depth", 1.0)
    store = FrameStore(tmp_path / "n")
    store.claim({"backend": "test", "seed": 0})
    K = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    store.write_shard(0, [Frame(frame_record(0, 0, t, "Imported", K, np.eye(4), 16, 12, near_far=b),
                                {"rgb": np.zeros((12, 16, 3), np.uint8)})
                          for t, b in enumerate([(0.7, 4.0), (1.5, 15.7)])], 90)
    store.finalize({})
    assert measure_fit(tmp_path / "n") == Fit((16, 12), (0.7, 15.7), "near_far", 1.0)
