"""nrc_model/decoder.py: positional encoding and the decoder's output ranges."""

import pytest
import torch

from nrc_model.configs import DecoderConfig
from nrc_model.decoder import NeRFDecoder, positional_encoding


def test_positional_encoding_and_decoder_ranges():
    x = torch.tensor([[0.5, -1.0, 2.0]])
    pe = positional_encoding(x, 2)
    assert pe.shape == (1, 15)
    assert pe[0, 3:9].tolist() == pytest.approx(torch.sin(torch.tensor([0.5, -1.0, 2.0, 1.0, -2.0, 4.0])).tolist())
    dec = NeRFDecoder(16, DecoderConfig(hidden=32, blocks=2, frequencies=3))
    rgb, sigma = dec(torch.randn(5, 16), torch.randn(5, 3), torch.randn(5, 3))
    assert rgb.shape == (5, 3) and sigma.shape == (5,)
    assert (rgb >= 0).all() and (rgb <= 1).all() and (sigma >= 0).all()
