"""nrc_model/model.py: NRC's forward pass renders rays and its loss reaches every part."""

import torch

from nrc_data.geometry.camera import intrinsics_from_fov, pose_from_heading
from nrc_model.configs import preset_model
from nrc_model.model import NRC


def test_nrc_forward_renders_rays_and_its_loss_reaches_every_part():
    cfg = preset_model("tiny")
    cfg.render.fine = 4
    model = NRC(cfg)
    K = torch.tensor(intrinsics_from_fov(32, 32, 90.0), dtype=torch.float32)[None].repeat(2, 1, 1)
    pose = torch.tensor(pose_from_heading([0, 1.5, 0], 0.0), dtype=torch.float32)[None].repeat(2, 1, 1)
    dirs = torch.nn.functional.normalize(torch.randn(2, 10, 3) * 0.2 + torch.tensor([0, 0, 1.0]), dim=-1)
    batch = {"src": torch.rand(2, 3, 32, 32), "K_src": K, "src_cam2world": pose,
             "rays_o": pose[:, None, :3, 3].expand(2, 10, 3), "rays_d": dirs, "rays_rgb": torch.rand(2, 10, 3)}
    out = model(batch)
    assert out["coarse_rgb"].shape == (2, 10, 3) and out["fine_depth"].shape == (2, 10)
    out["loss"].backward()
    for part in (model.encoder, model.decoder, model.variation):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in part.parameters())
    assert model.codebook.codes.grad.abs().sum() > 0 and model.codebook.score.grad is not None
