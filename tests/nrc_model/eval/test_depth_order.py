"""nrc_model/eval/depth_order.py: object depths on a hand-made frame with known answers."""

import numpy as np

from nrc_data.contract.records import Frame
from nrc_model.eval.depth_order import object_depths

HAND_MADE_CLASSES = {"1": {"class_id": 1, "class_name": "Wall"}, "2": {"class_id": 2, "class_name": "Floor"},
                     "3": {"class_id": 5, "class_name": "Sofa"}, "4": {"class_id": 4, "class_name": "Bed"}}


def hand_made():
    """A 4x8 frame: wall, floor, sofa and bed in vertical bands at depths 1, 2, 3, 4 m."""
    inst = np.repeat(np.array([[1, 1, 2, 2, 3, 3, 4, 4]], np.uint16), 4, 0)
    depth = inst.astype(np.float32)
    return Frame(np.zeros((4, 8, 3), np.uint8), depth, inst, {"instances": HAND_MADE_CLASSES}, "k")


def test_object_depths_follow_the_best_overlapping_segment():
    frame = hand_made()
    segments = np.repeat(np.array([[0, 0, 0, 0, 1, 1, 2, 2]]), 4, 0)  # wall+floor merged
    pred = np.repeat(np.array([[5, 5, 5, 5, 9, 9, 7, 7]], np.float32), 4, 0)
    got = object_depths(frame, segments, pred, "all", min_pixels=1)
    assert got == [(3.0, 9.0), (4.0, 7.0)]  # the sofa and the bed; walls and floors are not objects
