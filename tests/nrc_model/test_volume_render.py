"""nrc_model/render.py (named apart from the simulator's renderer's tests): compositing and
sampling against closed forms."""

import math

import pytest
import torch

from nrc_model.render import composite, importance_samples, stratified_samples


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
