"""The codebook: features assigned to their nearest categorical code, codes added as a
learnable score grows (the paper's "Assigning + Learning Codes" and "Adding Categorical Codes").

Forward: code i (1-based) is on when T(sigmoid(s - i^2 / lambda), 1/2) = 1, i.e. s > i^2 /
lambda; among the k codes on plus one more (whose gate is 0 in the forward pass, and which lets
the straight-through estimator move s), each feature takes the argmax of softmax(-||l_i - f||),
exactly one-hot. Backward: the softmax (times the gates' sigmoid) stands in for the argmax,
so gradients reach the codes, the features and s.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class CodebookConfig:
    max_codes: int = 128
    """capacity: the most codes that can ever be on"""
    learned_size: bool = True
    """learn the number of codes with the score s; False: a fixed codebook of fixed_codes"""
    fixed_codes: int = 25
    """codes of a fixed codebook (the paper's ablation default)"""
    lam: float = 10.0
    """lambda: code i is on when s > i^2 / lambda (not given in the paper)"""
    init_score: float = 10.0
    """initial s: 10 codes on with lambda 10 (not given in the paper)"""
    score_weight: float = 1e-3
    """weight of s in the loss (the paper adds s; its scale relative to the L2 loss is not given)"""

    def __post_init__(self):
        if self.max_codes < 2 or self.lam <= 0 or self.score_weight < 0:
            raise ValueError("codebook: need max_codes >= 2, lam > 0, score_weight >= 0")
        if not self.learned_size and not 1 <= self.fixed_codes <= self.max_codes:
            raise ValueError(f"codebook: fixed_codes must be in 1..max_codes ({self.max_codes}), got {self.fixed_codes}")


def straight_through_step(x: torch.Tensor, threshold: float) -> torch.Tensor:
    """T(x, t): 1 where x > t, else 0, in the forward pass; the identity's gradient backward."""
    hard = (x > threshold).to(x.dtype)
    return hard + (x - x.detach())  # parenthesised: exactly hard in the forward pass


class CodebookAssigner(nn.Module):
    def __init__(self, dim: int, cfg: CodebookConfig):
        super().__init__()
        self.cfg = cfg
        self.codes = nn.Parameter(torch.randn(cfg.max_codes, dim))  # new codes: N(0, 1)
        self.score = nn.Parameter(torch.tensor(float(cfg.init_score)), requires_grad=cfg.learned_size)
        self.register_buffer("drawn", torch.tensor(0, dtype=torch.long))  # codes drawn fresh so far

    def gates(self) -> torch.Tensor:
        """(K_max,) gate per code: 1 / 0 forward, sigmoid gradient backward. Code 1 is always on
        (a codebook needs a code), whatever s."""
        if not self.cfg.learned_size:
            g = torch.zeros(self.cfg.max_codes, device=self.codes.device)
            g[: self.cfg.fixed_codes] = 1.0
            return g
        i = torch.arange(1, self.cfg.max_codes + 1, device=self.codes.device, dtype=self.score.dtype)
        g = straight_through_step(torch.sigmoid(self.score - i * i / self.cfg.lam), 0.5)
        first = 1.0 + (g[:1] - g[:1].detach())
        return torch.cat([first, g[1:]])

    def active_codes(self) -> int:
        """k: the codes on now."""
        return int((self.gates().detach() > 0.5).sum())

    def _draw_new_codes(self, kept: int) -> None:
        """A code is drawn from N(0, 1) when it first joins the kept codes (as the extra one
        that lets s grow), so it is a fresh code when it switches on. The generator is seeded
        by the code's index, so every DDP rank draws the same values."""
        if self.training and kept > int(self.drawn):
            with torch.no_grad():
                for i in range(int(self.drawn), kept):
                    g = torch.Generator().manual_seed(0x5EED + i)
                    self.codes[i].copy_(torch.randn(self.codes.shape[1], generator=g))
                self.drawn.fill_(kept)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """features (..., D) -> assigned codes (..., D), code index (...,), one-hot assignment
        (..., K) over the kept codes (k on plus one)."""
        gates = self.gates()
        k = int((gates.detach() > 0.5).sum())
        kept = min(k + 1, self.cfg.max_codes) if self.cfg.learned_size else k
        self._draw_new_codes(kept)
        codes, g = self.codes[:kept], gates[:kept]
        flat = features.reshape(-1, features.shape[-1])
        dist = torch.cdist(flat, codes)  # (N, kept) L2 distances
        soft = torch.softmax(-dist, dim=-1) * g  # the extra code's gate is 0 forward
        soft = soft / soft.sum(-1, keepdim=True).clamp_min(1e-12)
        index = soft.detach().argmax(-1)
        hard = torch.nn.functional.one_hot(index, kept).to(soft.dtype)
        assign = hard + (soft - soft.detach())  # exactly one-hot forward, softmax backward
        chosen = assign @ codes
        shape = features.shape[:-1]
        return chosen.reshape(*shape, -1), index.reshape(shape), assign.reshape(*shape, kept)

    def nearest(self, features: torch.Tensor) -> torch.Tensor:
        """(..., D) -> (...,) index of the nearest code that is on (segmentation, inference)."""
        k = self.active_codes()
        flat = features.reshape(-1, features.shape[-1])
        return torch.cdist(flat, self.codes[:k]).argmin(-1).reshape(features.shape[:-1])

    def penalty(self) -> torch.Tensor:
        """The loss term on s (encourages few codes)."""
        return self.cfg.score_weight * self.score if self.cfg.learned_size else self.score.new_zeros(())
