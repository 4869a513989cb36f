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


def test_a_frame_without_a_pose_is_rendered_from_its_own_view_not_its_records_cam2world(tiny_checkpoint):
    from nrc_data.contract.records import Frame, frame_record
    from nrc_model.eval.codes import load_model
    from nrc_model.eval.depth_order import depth_map

    model = load_model(tiny_checkpoint)
    K = np.array([[40.0, 0, 24], [0, 40.0, 24], [0, 0, 1]])
    rgb = np.random.default_rng(0).integers(0, 255, (48, 48, 3), dtype=np.uint8)
    unposed = frame_record(0, 0, 0, "Imported", K, None, 48, 48)
    elsewhere = np.array([[0.0, 0, 1, 3.0], [0, 1, 0, 1.5], [-1, 0, 0, -2.0], [0, 0, 0, 1]])  # a record's slip
    got = depth_map(model, Frame({**unposed, "cam2world": elsewhere.tolist()}, {"rgb": rgb}), stride=8)
    own = depth_map(model, Frame({**unposed, "posed": True}, {"rgb": rgb}), stride=8)  # the identity, as a pose
    np.testing.assert_array_equal(got, own)
