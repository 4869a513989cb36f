"""NRC's parts, each against a closed form or an independent reference."""

import math

import cv2
import numpy as np
import pytest
import torch

from nrc_data.geometry.camera import intrinsics_from_fov, pose_from_heading
from nrc_model.codebook import CodebookAssigner
from nrc_model.configs import CodebookConfig, DecoderConfig, EncoderConfig, ModelConfig, VariationConfig, preset_model
from nrc_model.decoder import NeRFDecoder, positional_encoding
from nrc_model.encoder import SpatialEncoder
from nrc_model.model import NRC
from nrc_model.projection import project, sample_source_features, world_to_camera
from nrc_model.render import composite, importance_samples, stratified_samples
from nrc_model.variation import VariationModule


def test_encoder_gives_8_width_channels_at_half_resolution():
    enc = SpatialEncoder(EncoderConfig(width=8, blocks=(1, 1, 1)))
    assert enc(torch.rand(2, 3, 48, 64)).shape == (2, 64, 24, 32)
    paper = SpatialEncoder(EncoderConfig())
    assert paper(torch.rand(1, 3, 64, 64)).shape == (1, 512, 32, 32)  # ResNet34's conv1 + layer1..3
    assert sum(p.numel() for p in paper.parameters()) > 8e6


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


def codebook(**kw):
    torch.manual_seed(0)
    return CodebookAssigner(16, CodebookConfig(max_codes=32, **kw))


def test_assignment_is_exactly_one_hot_and_picks_the_nearest_active_code():
    cb = codebook(lam=10.0, init_score=10.0)
    f = torch.randn(50, 16)
    chosen, index, assign = cb(f)
    k = cb.active_codes()
    assert k == 9  # s = 10 > i^2 / 10 for i = 1..9
    assert assign.shape == (50, k) and torch.equal(assign.sum(-1), torch.ones(50))
    assert set(assign.unique().tolist()) <= {0.0, 1.0}
    nearest = torch.cdist(f, cb.codes[:k]).argmin(-1)
    assert torch.equal(index, nearest) and torch.equal(chosen, cb.codes[nearest])
    assert torch.equal(cb.nearest(f), nearest)


def test_gradients_reach_codes_features_and_the_score():
    cb = codebook()
    f = torch.randn(40, 16, requires_grad=True)
    chosen, _, _ = cb(f)
    (chosen.pow(2).sum() + cb.penalty()).backward()
    assert f.grad.abs().sum() > 0
    assert cb.codes.grad[: cb.active_codes()].abs().sum() > 0
    assert cb.score.grad is not None and cb.score.grad != 0


@pytest.mark.parametrize("score,expected", [(-3.0, 1), (0.2, 1), (2.5, 4), (10.0, 9), (1000.0, 32)])
def test_active_codes_follow_the_score(score, expected):
    cb = codebook(lam=10.0, init_score=score)
    assert cb.active_codes() == expected == max(1, sum(1 for i in range(1, 33) if score > i * i / 10.0))
    cb(torch.randn(5, 16))  # never fails for lack of codes: code 1 is always on


def test_new_codes_are_drawn_once_as_the_extra_code_and_alike_on_every_rank():
    a, b = codebook(init_score=2.5, seed_from="normal"), codebook(init_score=2.5, seed_from="normal")
    torch.manual_seed(123)  # another rank's seed: the drawn codes must not depend on it
    b.codes.data.normal_()
    a(torch.randn(3, 16)), b(torch.randn(3, 16))
    kept = a.active_codes() + 1
    assert torch.equal(a.codes[:kept], b.codes[:kept]) and int(a.drawn) == kept
    before = a.codes[:kept].clone()
    with torch.no_grad():
        a.score.fill_(10.0)
    a(torch.randn(3, 16))
    assert a.active_codes() > kept and torch.equal(a.codes[:kept], before)  # earlier codes keep their values


def test_active_codes_follow_every_change_of_s_without_rereading_it():
    cb = codebook(init_score=2.5)
    assert cb.active_codes() == cb.codes_on(2.5)
    opt = torch.optim.SGD([cb.score], lr=1.0)
    cb.score.grad = torch.tensor(-5.0)  # s: 2.5 -> 7.5
    opt.step()
    assert cb.active_codes() == cb.codes_on(7.5) > cb.codes_on(2.5)
    cb.know_score(7.5)  # what the training loop read: taken as is
    assert cb.active_codes() == cb.codes_on(7.5)
    cb.load_state_dict({**cb.state_dict(), "score": torch.tensor(2.5)})
    assert cb.active_codes() == cb.codes_on(2.5)


def test_codes_seeded_from_features_are_features_far_from_the_codes_there():
    cb = codebook(init_score=2.5)  # 4 on, 5 drawn
    far = torch.full((1, 16), 50.0)
    features = torch.cat([torch.randn(200, 16), far])
    cb(features)
    drawn = cb.codes[: int(cb.drawn)]
    assert all(any(torch.equal(code, f) for f in features) for code in drawn)  # each one of the features
    assert any(torch.equal(code, far[0]) for code in drawn)  # k-means++ finds the outlier


def test_an_idle_code_is_reseeded_among_the_features():
    cb = codebook(init_score=2.5, reseed_after=10)
    features = torch.randn(64, 16)
    cb(features)
    cb.codes.data[1] = 1000.0  # no feature will ever take it
    for _ in range(20):
        cb(features)
    assert any(torch.equal(cb.codes[1], f) for f in features) and int(cb.idle[1]) < 10


def test_the_penalty_lowers_the_score_and_a_fixed_codebook_has_no_score():
    cb = codebook(score_weight=1.0)
    opt = torch.optim.SGD([cb.score], lr=1.0)
    cb.penalty().backward()
    opt.step()
    assert float(cb.score.detach()) == pytest.approx(9.0)
    fixed = codebook(learned_size=False, fixed_codes=5)
    _, _, assign = fixed(torch.randn(10, 16))
    assert assign.shape[-1] == 5 and fixed.active_codes() == 5 and float(fixed.penalty()) == 0


def test_variation_perturbs_by_eps_and_can_be_switched_off():
    code, feat = torch.randn(2, 7, 16), torch.randn(2, 7, 16)
    on = VariationModule(16, VariationConfig(eps=0.5, hidden=8))
    delta = on(code, feat) - code
    np.testing.assert_allclose(delta.norm(dim=-1).detach().numpy(), 0.5, rtol=1e-5)
    off = VariationModule(16, VariationConfig(enabled=False))
    assert torch.equal(off(code, feat), code) and not list(off.parameters())


def test_positional_encoding_and_decoder_ranges():
    x = torch.tensor([[0.5, -1.0, 2.0]])
    pe = positional_encoding(x, 2)
    assert pe.shape == (1, 15)
    assert pe[0, 3:9].tolist() == pytest.approx(torch.sin(torch.tensor([0.5, -1.0, 2.0, 1.0, -2.0, 4.0])).tolist())
    dec = NeRFDecoder(16, DecoderConfig(hidden=32, blocks=2, frequencies=3))
    rgb, sigma = dec(torch.randn(5, 16), torch.randn(5, 3), torch.randn(5, 3))
    assert rgb.shape == (5, 3) and sigma.shape == (5,)
    assert (rgb >= 0).all() and (rgb <= 1).all() and (sigma >= 0).all()


def test_constant_density_gives_the_closed_form_transmittance_and_depth():
    near, far, sigma0, S = 0.4, 5.5, 0.7, 2000
    t = stratified_samples(near, far, S, (1,), "cpu", jitter=False)
    rgb = torch.full((1, S, 3), 0.25)
    out = composite(rgb, torch.full((1, S), sigma0), t, far)
    L = far - near
    opacity = 1 - math.exp(-sigma0 * L)
    assert float(out["opacity"]) == pytest.approx(opacity, rel=1e-5)
    assert out["rgb"][0].tolist() == pytest.approx([0.25 * opacity] * 3, rel=1e-5)
    # E[t | termination] for an exponential truncated to [near, far]
    expected = near + 1 / sigma0 - L * math.exp(-sigma0 * L) / opacity
    assert float(out["depth"]) == pytest.approx(expected, abs=2e-3)


def test_an_opaque_wall_puts_the_depth_on_the_wall():
    t = stratified_samples(0.4, 5.5, 512, (1,), "cpu", jitter=False)
    sigma = torch.where(t >= 2.0, torch.tensor(1e4), torch.tensor(0.0))
    out = composite(torch.zeros(1, 512, 3), sigma, t, 5.5)
    assert float(out["depth"]) == pytest.approx(2.0, abs=0.02) and float(out["opacity"]) == pytest.approx(1.0)


def test_importance_samples_follow_the_weights():
    t = stratified_samples(0.0, 4.0, 4, (1,), "cpu", jitter=False)  # bins [0,1) [1,2) [2,3) [3,4)
    weights = torch.tensor([[0.0, 0.0, 1.0, 0.0]])
    fine = importance_samples(t, weights, 4.0, 64, jitter=False)
    assert ((fine >= 2.0) & (fine < 3.0)).float().mean() > 0.99
    jittered = importance_samples(t, torch.tensor([[1.0, 1.0, 1.0, 1.0]]), 4.0, 4000, jitter=True)
    assert jittered.mean().item() == pytest.approx(2.0, abs=0.1)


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


def test_model_config_round_trips_and_refuses_unknown_fields():
    cfg = preset_model("tiny")
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown encoder fields"):
        ModelConfig.from_dict({"encoder": {"depth": 3}})
    with pytest.raises(ValueError, match="unknown preset"):
        preset_model("huge")
