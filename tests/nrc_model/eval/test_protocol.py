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
