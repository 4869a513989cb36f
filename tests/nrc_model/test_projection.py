"""nrc_model/projection.py: projection against OpenCV, feature lookup by cell."""

import cv2
import numpy as np
import torch

from nrc_data.geometry.camera import intrinsics_from_fov, pose_from_heading
from nrc_model.projection import project, sample_source_features, world_to_camera


def test_projection_agrees_with_opencv():
    rng = np.random.default_rng(0)
    K = intrinsics_from_fov(64, 48, 70.0)
    pose = pose_from_heading([0.3, 1.2, -0.4], 40.0, 15.0)
    pts = (pose[:3, :3] @ np.stack([rng.uniform(-1, 1, 200), rng.uniform(-1, 1, 200), rng.uniform(0.5, 4, 200)]) ).T + pose[:3, 3]
    uv, z = project(world_to_camera(torch.tensor(pts)[None], torch.tensor(pose)[None]), torch.tensor(K)[None])
    w2c = np.linalg.inv(pose)
    ref, _ = cv2.projectPoints(pts, cv2.Rodrigues(w2c[:3, :3])[0], w2c[:3, 3], K, None)
    np.testing.assert_allclose(uv[0].numpy(), ref[:, 0], atol=1e-6)
    assert (z > 0).all()


def test_feature_lookup_hits_the_right_cell_and_flags_points_it_cannot_see():
    K = torch.tensor(intrinsics_from_fov(8, 8, 90.0), dtype=torch.float32)[None]
    pose = torch.eye(4)[None]
    feats = torch.arange(16.0).reshape(1, 1, 4, 4)  # a 4x4 map over an 8x8 image: cell = 2x2 pixels
    # Points at the centres of feature cells (pixel coordinates 1, 3, 5, 7), 2 m ahead.
    u = torch.tensor([1.0, 5.0, 7.0])
    v = torch.tensor([1.0, 3.0, 7.0])
    z = 2.0
    pts = torch.stack([(u - 4) / 4 * z, (v - 4) / 4 * z, torch.full_like(u, z)], -1)
    behind = torch.tensor([[0.0, 0.0, -1.0]])
    outside = torch.tensor([[10.0, 0.0, 1.0]])
    f, pc, valid = sample_source_features(feats, torch.cat([pts, behind, outside])[None], K, pose, (8, 8))
    assert f[0, :3, 0].tolist() == [0.0, 6.0, 15.0]  # cells (0,0), (row 1, col 2), (3,3)
    assert valid[0].tolist() == [True, True, True, False, False]
