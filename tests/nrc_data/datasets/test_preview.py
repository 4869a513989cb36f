"""The preview (datasets/preview.py): the source warped by the target's depth looks like the target;
without depth, a marked point's epipolar line runs through its ray's projections."""

import json

import cv2
import numpy as np
from conftest import pair_samples

from nrc_data.contract.codecs import decode_png16, decode_rgb
from nrc_data.datasets.preview import warp_source_to_target


def test_the_source_warped_by_target_depth_looks_like_the_target(tiny_pairs):
    errors = []
    for s in pair_samples(tiny_pairs, "train")[:20]:
        record = json.loads(s["json"])
        src, tgt = decode_rgb(s["src.jpg"]).astype(np.float32), decode_rgb(s["tgt.jpg"]).astype(np.float32)
        depth = decode_png16(s["tgt_depth.png"]) * 0.001
        warped, mask = warp_source_to_target(src, depth, record["K_src"], record["src_cam2world"],
                                             record["K_tgt"], record["tgt_cam2world"])
        inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)  # away from edges
        if inner.sum() > 100:
            errors.append(np.abs(warped - tgt)[inner].mean())
    assert errors and np.median(errors) < 12  # of 255: the same surfaces, lit the same way


def test_without_depth_a_marks_epipolar_line_is_drawn_through_its_rays_projections(monkeypatch):
    from nrc_data.datasets import preview
    from nrc_data.geometry.camera import intrinsics_from_fov, pose_from_heading, project_points

    K = intrinsics_from_fov(128, 96, 60.0)
    tgt, src = pose_from_heading([0.2, 1.5, 0.0], 10.0), pose_from_heading([0.8, 1.4, -0.2], -15.0, 5.0)
    monkeypatch.setattr(preview, "MARKS", ((0.3, 0.6),))  # one mark: every pixel drawn in the source is its line
    white = np.full((96, 128, 3), 255, np.uint8)
    scale = 0.5
    drawn_src, drawn_tgt = preview.mark_epipolar(white, white, K, src, K, tgt, scale=scale)
    assert drawn_src.shape == drawn_tgt.shape == (48, 64, 3)
    # The mark's ray at two depths, projected into the source: the line through them, in the
    # scaled image's pixel indices (a pixel's centre at its index + 0.5).
    mark = np.array([0.3 * 128, 0.6 * 96])
    ray = np.array([(mark[0] - K[0, 2]) / K[0, 0], (mark[1] - K[1, 2]) / K[1, 1], 1.0])
    uv, _ = project_points(np.stack([tgt[:3, :3] @ ray * z + tgt[:3, 3] for z in (1.0, 8.0)]), K, src)
    (x0, y0), (x1, y1) = uv * scale - 0.5
    ys, xs = np.nonzero((drawn_src != 255).any(-1))
    distance = np.abs((y1 - y0) * xs - (x1 - x0) * ys + x1 * y0 - y1 * x0) / np.hypot(x1 - x0, y1 - y0)
    assert len(xs) > 40 and distance.max() < 2  # an anti-aliased line of width 1: its fringe within 2 px
    ys, xs = np.nonzero((drawn_tgt != 255).any(-1))  # the mark's cross, about its place
    assert abs(xs.mean() - (mark[0] * scale - 0.5)) < 1 and abs(ys.mean() - (mark[1] * scale - 0.5)) < 1


def test_without_depth_a_turn_in_place_draws_only_the_matches_the_source_sees():
    from nrc_data.datasets import preview
    from nrc_data.geometry.camera import intrinsics_from_fov, pose_from_heading

    K = intrinsics_from_fov(64, 48, 60.0)
    white = np.full((48, 64, 3), 255, np.uint8)
    tgt = pose_from_heading([0.2, 1.5, 0.0], 10.0)
    for turn in (90.0, 120.0, 180.0):  # the centre mark's ray along the source's focal plane, then behind it
        drawn_src, _ = preview.mark_epipolar(white, white, K, pose_from_heading([0.2, 1.5, 0.0], 10.0 + turn), K, tgt)
        assert (drawn_src == 255).all(), turn  # no match of any mark lies in the source's view
    drawn_src, _ = preview.mark_epipolar(white, white, K, pose_from_heading([0.2, 1.5, 0.0], 25.0), K, tgt)
    assert (drawn_src != 255).any()  # a small turn: the matches are drawn


def test_a_pairs_label_wraps_onto_lines_where_its_tile_is_narrow():
    from nrc_data.datasets import preview

    text = "p000000000  107deg  4.81m  cov 0.53"
    wide, narrow = (preview._label(np.zeros((10, w, 3), np.uint8), text) for w in (400, 100))
    assert wide.shape[0] == 10 + preview.LABEL_H  # one line, as before
    assert narrow.shape[0] == 10 + 3 * preview.LABEL_H  # the key; angle and baseline; co-visibility
    for band in np.split(narrow[:-10], 3):
        assert (band[:, -3:] == 255).all()  # no line runs past the tile's edge


def test_a_heading_wraps_at_the_words_that_fit_its_width_as_opencv_measures_them():
    from nrc_data.datasets import preview

    text = preview.HEADING_EPIPOLAR
    lines = preview.wrapped(text, 300, 0.9)
    assert " ".join(lines) == text and len(lines) > 1
    widths = [cv2.getTextSize(line, cv2.FONT_HERSHEY_PLAIN, 0.9, 1)[0][0] for line in lines]
    assert max(widths) <= 296  # each fits: the band leaves 2 px either side
    for line, after in zip(lines, lines[1:]):  # and none could have taken the next line's first word
        longer = f"{line} {after.split(' ')[0]}"
        assert cv2.getTextSize(longer, cv2.FONT_HERSHEY_PLAIN, 0.9, 1)[0][0] > 296
    assert preview.text_band(text, 300).shape == (preview.LABEL_H * len(lines) + 2, 300, 3)


def test_normals_are_drawn_as_colours_after_the_warp_black_where_no_surface():
    from nrc_data.datasets import preview

    normal = np.array([[[1, 0, 0], [0, -1, 0]], [[0, 0, -1], [0, 0, 0]]], np.float64)
    np.testing.assert_array_equal(preview.normal_colours(normal),
                                  [[[255, 128, 128], [128, 0, 128]], [[128, 128, 0], [0, 0, 0]]])


def test_a_pair_with_normals_shows_the_targets_normals_last_and_says_so(normal_pairs, tmp_path):
    import pyarrow.parquet as pq

    from nrc_data.contract.reader import FrameReader
    from nrc_data.datasets import preview

    row = pq.read_table(normal_pairs / "pairs.parquet").to_pylist()[0]
    with FrameReader(normal_pairs) as reader:
        src, tgt, _ = reader.pair(row)
    strip = preview.pair_strip(src, tgt, row["key"], width=1000)  # wide enough: not scaled
    assert strip.shape[1] == 4 * 64 + 3 * 2  # source | target | warped | normals
    np.testing.assert_array_equal(strip[-64:, -64:], preview.normal_colours(tgt.normal))
    without = preview.pair_strip(src, preview.Frame(tgt.record, {"rgb": tgt.rgb, "depth": tgt.depth}), "", width=1000)
    assert without.shape[1] == 3 * 64 + 2 * 2
    sheet = cv2.imread(str(preview.preview(normal_pairs, tmp_path / "sheet.png", n=2)))[..., ::-1]
    heading = preview.text_band(preview.HEADING_WARP + preview.HEADING_NORMALS, sheet.shape[1])
    np.testing.assert_array_equal(sheet[:len(heading)], heading)
