"""The preview's warp (datasets/preview.py): the source warped by the target's depth looks like the target."""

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
