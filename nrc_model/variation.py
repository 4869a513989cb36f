"""The variation module G: from a categorical code to an instance code,
l_instance = l + eps * G([l, f]) / ||G([l, f])||."""

from __future__ import annotations

import torch
from torch import nn

from nrc_model.configs import VariationConfig


class VariationModule(nn.Module):
    """G as three 1x1 convolutions (pointwise layers) over [code, feature] per sample point."""

    def __init__(self, dim: int, cfg: VariationConfig):
        super().__init__()
        self.cfg = cfg
        self.net = None if not cfg.enabled else nn.Sequential(
            nn.Conv1d(2 * dim, cfg.hidden, 1), nn.ReLU(inplace=True),
            nn.Conv1d(cfg.hidden, cfg.hidden, 1), nn.ReLU(inplace=True),
            nn.Conv1d(cfg.hidden, dim, 1),
        )

    def forward(self, code: torch.Tensor, feature: torch.Tensor) -> torch.Tensor:
        """code, feature (B, N, D) -> instance code (B, N, D)."""
        if self.net is None:
            return code
        g = self.net(torch.cat([code, feature], -1).transpose(1, 2)).transpose(1, 2)
        return code + self.cfg.eps * g / g.norm(dim=-1, keepdim=True).clamp_min(1e-8)
