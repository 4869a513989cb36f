"""Volume rendering: stratified and importance samplers along rays, alpha compositing, and the
expected termination depth."""

from __future__ import annotations

import torch


def stratified_samples(near: float, far: float, n: int, shape: tuple[int, ...], device, jitter: bool) -> torch.Tensor:
    """(*shape, n) sample distances: one per equal bin of [near, far], uniform in its bin when
    ``jitter``, else at the bin's start."""
    edges = torch.linspace(near, far, n + 1, device=device)[:-1]
    t = edges.expand(*shape, n)
    if jitter:
        t = t + torch.rand(*shape, n, device=device) * ((far - near) / n)
    return t


def importance_samples(t: torch.Tensor, weights: torch.Tensor, far: float, n: int, jitter: bool) -> torch.Tensor:
    """(..., n) distances drawn from the piecewise-constant density of ``weights`` (..., S) over
    the bins [t_i, t_i+1) (the last bin ends at ``far``): inverse transform sampling."""
    edges = torch.cat([t, torch.full_like(t[..., :1], far)], -1)  # (..., S + 1)
    pdf = (weights + 1e-5) / (weights + 1e-5).sum(-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[..., :1]), torch.cumsum(pdf, -1)], -1)
    if jitter:
        u = torch.rand(*cdf.shape[:-1], n, device=t.device)
    else:
        u = torch.linspace(0.5 / n, 1 - 0.5 / n, n, device=t.device).expand(*cdf.shape[:-1], n)
    idx = torch.searchsorted(cdf.contiguous(), u.contiguous(), right=True).clamp(1, cdf.shape[-1] - 1)
    c0, c1 = cdf.gather(-1, idx - 1), cdf.gather(-1, idx)
    e0, e1 = edges.gather(-1, idx - 1), edges.gather(-1, idx)
    frac = (u - c0) / (c1 - c0).clamp_min(1e-8)
    return e0 + frac * (e1 - e0)


def composite(rgb: torch.Tensor, sigma: torch.Tensor, t: torch.Tensor, far: float) -> dict[str, torch.Tensor]:
    """Alpha-composite samples along rays.

    rgb (..., S, 3), sigma (..., S), t (..., S) sorted -> rgb (..., 3), depth (...,) the expected
    termination distance given termination, opacity (...,), weights (..., S). Sample i covers
    [t_i, t_i+1) (the last up to ``far``), so a density constant along the ray gives exactly
    opacity 1 - exp(-sigma (far - t_0))."""
    deltas = torch.cat([t[..., 1:] - t[..., :-1], far - t[..., -1:]], -1).clamp_min(0)
    alpha = 1.0 - torch.exp(-sigma * deltas)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[..., :1]), 1.0 - alpha + 1e-10], -1), -1)[..., :-1]
    weights = alpha * trans
    opacity = weights.sum(-1)
    return {
        "rgb": (weights[..., None] * rgb).sum(-2),
        "depth": (weights * t).sum(-1) / opacity.clamp_min(1e-8),
        "opacity": opacity,
        "weights": weights,
    }
