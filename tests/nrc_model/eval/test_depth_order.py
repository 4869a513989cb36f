"""nrc_model/eval/depth_order.py: object depths on a hand-made frame with known answers."""

import numpy as np
from conftest import hand_made

from nrc_model.eval.depth_order import object_depths


def test_object_depths_follow_the_best_overlapping_segment():
    frame = hand_made()
    segments = np.repeat(np.array([[0, 0, 0, 0, 1, 1, 2, 2]]), 4, 0)  # wall+floor merged
    pred = np.repeat(np.array([[5, 5, 5, 5, 9, 9, 7, 7]], np.float32), 4, 0)
    got = object_depths(frame, segments, pred, "all", min_pixels=1)
    assert got == [(3.0, 9.0), (4.0, 7.0)]  # the sofa and the bed; walls and floors are not objects
