"""nrc_model/encoder.py: the ResNet34 pyramid's shape and size."""

import torch

from nrc_model.configs import EncoderConfig
from nrc_model.encoder import SpatialEncoder


def test_encoder_gives_8_width_channels_at_half_resolution():
    enc = SpatialEncoder(EncoderConfig(width=8, blocks=(1, 1, 1)))
    assert enc(torch.rand(2, 3, 48, 64)).shape == (2, 64, 24, 32)
    paper = SpatialEncoder(EncoderConfig())
    assert paper(torch.rand(1, 3, 64, 64)).shape == (1, 512, 32, 32)  # ResNet34's conv1 + layer1..3
    assert sum(p.numel() for p in paper.parameters()) > 8e6
