"""The model side of an evaluation: a checkpoint loaded for inference, and its segmentation:
the nearest active code of every feature cell, at image size."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np
import torch

from nrc_data.contract.records import Frame
from nrc_data.run.errors import ConfigError
from nrc_model.checkpoint import load_checkpoint, model_from_checkpoint
from nrc_model.eval.configs import EVAL_DEVICES
from nrc_model.eval.frames import read_frames
from nrc_model.model import NRC


def load_model(checkpoint: Path, device: str = "cpu") -> NRC:
    """The model of a checkpoint, in eval mode; ValueError naming the file if it does not fit."""
    model = model_from_checkpoint(load_checkpoint(Path(checkpoint)), checkpoint)
    if device not in EVAL_DEVICES:
        raise ConfigError("device", f"must be cpu or cuda, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device", "cuda: no CUDA device here")
    return model.to(device).eval()


def images_tensor(frames: list[Frame], device) -> torch.Tensor:
    """(B, 3, H, W) float in [0, 1] from the frames' colour images."""
    return torch.from_numpy(np.stack([f.rgb for f in frames])).permute(0, 3, 1, 2).float().div(255).to(device)


@torch.no_grad()
def code_maps(model: NRC, frames: list[Frame], batch: int = 16) -> list[np.ndarray]:
    """(H, W) uint16 nearest-active-code index per pixel for each frame (feature cells
    upsampled to the image, nearest)."""
    device = next(model.parameters()).device
    out = []
    for i in range(0, len(frames), batch):
        chunk = frames[i:i + batch]
        features = model.encode(images_tensor(chunk, device))  # (B, D, h, w)
        codes = model.codebook.nearest(features.permute(0, 2, 3, 1)).cpu().numpy().astype(np.uint16)
        for frame, c in zip(chunk, codes):
            h, w = frame.rgb.shape[:2]
            out.append(cv2.resize(c, (w, h), interpolation=cv2.INTER_NEAREST))
    return out


def frames_with_codes(model: NRC, root: Path, rows: list[dict], need: tuple[str, ...] = (),
                      progress: Callable[[int, int], None] | None = None,
                      chunk: int = 16) -> Iterator[tuple[Frame, np.ndarray]]:
    """(frame, code map (H, W) uint16) for each row, reading and encoding ``chunk`` frames at a time."""
    for start in range(0, len(rows), chunk):
        frames = read_frames(root, rows[start:start + chunk], need=need)
        yield from zip(frames, code_maps(model, frames))
        if progress:
            progress(min(start + chunk, len(rows)), len(rows))
