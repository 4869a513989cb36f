"""The spatial encoder F: pixelNeRF's ResNet34 feature pyramid, written out (no torchvision):
conv1 and layer1..3 features, each upsampled to H/2 and concatenated. Its weights start at
random or from a ResNet34's (pretrained.py)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from nrc_model.configs import EncoderConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)  # of ImageNet's RGB in [0, 1]: what torchvision's ResNets were trained on
IMAGENET_STD = (0.229, 0.224, 0.225)


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        identity = x if self.down is None else self.down(x)
        out = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(out)) + identity)


def _layer(cin: int, cout: int, n: int, stride: int) -> nn.Sequential:
    return nn.Sequential(BasicBlock(cin, cout, stride), *[BasicBlock(cout, cout, 1) for _ in range(n - 1)])


class SpatialEncoder(nn.Module):
    """(B, 3, H, W) images in [0, 1] -> (B, d, H/2, W/2) features."""

    def __init__(self, cfg: EncoderConfig):
        super().__init__()
        w = cfg.width
        self.cfg = cfg
        self.conv1 = nn.Sequential(nn.Conv2d(3, w, 7, 2, 3, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True))
        self.pool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = _layer(w, w, cfg.blocks[0], 1)
        self.layer2 = _layer(w, 2 * w, cfg.blocks[1], 2)
        self.layer3 = _layer(2 * w, 4 * w, cfg.blocks[2], 2)
        # not in the state dict: the setting is in the model config, and older checkpoints lack them
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def normalise(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) images in [0, 1] as conv1 takes them (``cfg.input_norm``)."""
        if self.cfg.input_norm == "imagenet":
            return (images - self.mean) / self.std
        return images * 2.0 - 1.0  # pixelNeRF scales inputs to [-1, 1]

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        c1 = self.conv1(self.normalise(images))  # (B, w, H/2, W/2)
        l1 = self.layer1(self.pool(c1))  # (B, w, H/4, W/4)
        l2 = self.layer2(l1)  # (B, 2w, H/8, W/8)
        l3 = self.layer3(l2)  # (B, 4w, H/16, W/16)
        size = c1.shape[-2:]
        up = [F.interpolate(f, size=size, mode="bilinear", align_corners=False) for f in (l1, l2, l3)]
        return torch.cat([c1, *up], dim=1)  # (B, 8w, H/2, W/2)
