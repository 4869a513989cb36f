"""nrc_model/variation.py: the perturbation's norm, and the module switched off."""

import numpy as np
import torch

from nrc_model.configs import VariationConfig
from nrc_model.variation import VariationModule


def test_variation_perturbs_by_eps_and_can_be_switched_off():
    code, feat = torch.randn(2, 7, 16), torch.randn(2, 7, 16)
    on = VariationModule(16, VariationConfig(eps=0.5, hidden=8))
    delta = on(code, feat) - code
    np.testing.assert_allclose(delta.norm(dim=-1).detach().numpy(), 0.5, rtol=1e-5)
    off = VariationModule(16, VariationConfig(enabled=False))
    assert torch.equal(off(code, feat), code) and not list(off.parameters())
