"""Evaluation protocols on a hand-made frame with known answers (nrc_model/eval/protocol.py)."""

import numpy as np
import pytest

from nrc_data.contract.records import Frame
from nrc_model.eval.protocol import protocol_masks

CLASSES = {"1": {"class_id": 1, "class_name": "Wall"}, "2": {"class_id": 2, "class_name": "Floor"},
           "3": {"class_id": 5, "class_name": "Sofa"}, "4": {"class_id": 4, "class_name": "Bed"}}


def hand_made():
    """A 4x8 frame: wall, floor, sofa and bed in vertical bands at depths 1, 2, 3, 4 m."""
    inst = np.repeat(np.array([[1, 1, 2, 2, 3, 3, 4, 4]], np.uint16), 4, 0)
    depth = inst.astype(np.float32)
    return Frame(np.zeros((4, 8, 3), np.uint8), depth, inst, {"instances": CLASSES}, "k")


def test_the_paper_protocol_keeps_its_categories_and_fg_drops_structure():
    frame = hand_made()
    evaluated, fg = protocol_masks(frame, "paper")
    assert set(np.unique(frame.inst[evaluated])) == {2, 4}  # Floor and Bed; not Wall or Sofa
    assert set(np.unique(frame.inst[fg])) == {4}
    evaluated, fg = protocol_masks(frame, "all")
    assert set(np.unique(frame.inst[evaluated])) == {1, 2, 3, 4} and set(np.unique(frame.inst[fg])) == {3, 4}
    with pytest.raises(ValueError, match="`protocol`"):
        protocol_masks(frame, "coco")
