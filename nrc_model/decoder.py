"""The conditional NeRF decoder H(l_instance, PE(p), d) -> (rgb, sigma): a residual MLP in the
style of pixelNeRF, with point and direction given in the source camera's frame."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from nrc_model.configs import DecoderConfig


def positional_encoding(x: torch.Tensor, frequencies: int) -> torch.Tensor:
    """(..., 3) -> (..., 3 + 6 F): x, sin(2^k x), cos(2^k x) for k < F."""
    scales = 2.0 ** torch.arange(frequencies, device=x.device, dtype=x.dtype)
    xs = (x[..., None, :] * scales[:, None]).flatten(-2)
    return torch.cat([x, torch.sin(xs), torch.cos(xs)], -1)


class ResBlock(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.fc0, self.fc1 = nn.Linear(width, width), nn.Linear(width, width)

    def forward(self, x):
        return x + self.fc1(F.relu(self.fc0(F.relu(x))))


class NeRFDecoder(nn.Module):
    def __init__(self, code_dim: int, cfg: DecoderConfig):
        super().__init__()
        self.cfg = cfg
        d_in = 3 + 6 * cfg.frequencies + (3 if cfg.view_dirs else 0)
        self.inp = nn.Linear(d_in, cfg.hidden)
        self.code = nn.ModuleList([nn.Linear(code_dim, cfg.hidden) for _ in range(cfg.blocks)])
        self.blocks = nn.ModuleList([ResBlock(cfg.hidden) for _ in range(cfg.blocks)])
        self.out = nn.Linear(cfg.hidden, 4)

    def forward(self, code: torch.Tensor, points: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """code (..., D), points (..., 3), dirs (..., 3) -> rgb (..., 3) in [0, 1], sigma (...,) >= 0."""
        x = positional_encoding(points, self.cfg.frequencies)
        if self.cfg.view_dirs:
            x = torch.cat([x, dirs], -1)
        h = self.inp(x)
        for inject, block in zip(self.code, self.blocks):
            h = block(h + inject(code))  # the code conditions every block, as pixelNeRF's latent
        out = self.out(F.relu(h))
        return torch.sigmoid(out[..., :3]), F.softplus(out[..., 3])
