"""Evaluation protocols on a hand-made frame with known answers (nrc_model/eval/protocol.py)."""

import numpy as np
import pytest
from conftest import hand_made

from nrc_model.eval.protocol import protocol_masks


def test_the_paper_protocol_keeps_its_categories_and_fg_drops_structure():
    frame = hand_made()
    evaluated, fg = protocol_masks(frame, "paper")
    assert set(np.unique(frame.inst[evaluated])) == {2, 4}  # Floor and Bed; not Wall or Sofa
    assert set(np.unique(frame.inst[fg])) == {4}
    evaluated, fg = protocol_masks(frame, "all")
    assert set(np.unique(frame.inst[evaluated])) == {1, 2, 3, 4} and set(np.unique(frame.inst[fg])) == {3, 4}
    with pytest.raises(ValueError, match="`protocol`"):
        protocol_masks(frame, "coco")


def test_nyus_lower_case_wall_floor_and_ceiling_are_background_too():
    frame = hand_made()
    frame.record = {"instances": {"1": {"class_id": 1, "class_name": "wall"}, "2": {"class_id": 2, "class_name": "floor"},
                                  "3": {"class_id": 3, "class_name": "chair"}, "4": {"class_id": 4, "class_name": "CEILING"}}}
    evaluated, fg = protocol_masks(frame, "all")
    assert set(np.unique(frame.inst[evaluated])) == {1, 2, 3, 4} and set(np.unique(frame.inst[fg])) == {3}
