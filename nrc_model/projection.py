"""Projection of target-ray sample points into the source camera, and feature lookup there."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def world_to_camera(points: torch.Tensor, cam2world: torch.Tensor) -> torch.Tensor:
    """(B, N, 3) world points to the frame of cameras (B, 4, 4) cam2world."""
    R, t = cam2world[:, :3, :3], cam2world[:, :3, 3]
    return torch.einsum("bij,bnj->bni", R.transpose(1, 2), points - t[:, None, :])


def project(points_cam: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N, 3) camera-frame points to pixel coordinates (B, N, 2) (u, v; pixel centres at
    +0.5) and z-depth (B, N). Coordinates of points with z <= 0 are meaningless."""
    z = points_cam[..., 2]
    safe = torch.where(z.abs() < 1e-8, torch.full_like(z, 1e-8), z)
    u = K[:, None, 0, 0] * points_cam[..., 0] / safe + K[:, None, 0, 2]
    v = K[:, None, 1, 1] * points_cam[..., 1] / safe + K[:, None, 1, 2]
    return torch.stack([u, v], -1), z


def sample_source_features(features: torch.Tensor, points_world: torch.Tensor, K_src: torch.Tensor,
                           src_cam2world: torch.Tensor, image_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Features (B, N, C) of the source feature map (B, C, h, w) at the projections of world
    points (B, N, 3); also the points in the source camera frame (B, N, 3) and a mask (B, N)
    of points in front of the source camera and inside its image (W, H) = ``image_size``.

    Bilinear, border padding (pixelNeRF); the caller decides what invalid points mean."""
    pc = world_to_camera(points_world, src_cam2world)
    uv, z = project(pc, K_src)
    W, H = image_size
    valid = (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] <= W) & (uv[..., 1] >= 0) & (uv[..., 1] <= H)
    # grid_sample with align_corners=False puts -1 and 1 at the image's outer edges, which is
    # exactly the contract's pixel-edge convention: x = 2u/W - 1 on any feature resolution.
    grid = torch.stack([2 * uv[..., 0] / W - 1, 2 * uv[..., 1] / H - 1], -1)
    grid = torch.where(valid[..., None], grid, torch.zeros_like(grid))[:, :, None, :]  # (B, N, 1, 2)
    sampled = F.grid_sample(features, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return sampled[..., 0].transpose(1, 2), pc, valid  # (B, N, C)
