"""nrc_model/encoder.py: the ResNet34 pyramid's shape and size, and its input normalisation
(the forward pass itself is checked against a functional one in test_pretrained.py)."""

import pytest
import torch

from nrc_model.configs import EncoderConfig, ModelConfig
from nrc_model.encoder import SpatialEncoder


def test_encoder_gives_8_width_channels_at_half_resolution():
    enc = SpatialEncoder(EncoderConfig(width=8, blocks=(1, 1, 1)))
    assert enc(torch.rand(2, 3, 48, 64)).shape == (2, 64, 24, 32)
    paper = SpatialEncoder(EncoderConfig())
    assert paper(torch.rand(1, 3, 64, 64)).shape == (1, 512, 32, 32)  # ResNet34's conv1 + layer1..3
    assert sum(p.numel() for p in paper.parameters()) > 8e6


def test_imagenet_input_norm_feeds_conv1_imagenets_standard_scores():
    torch.manual_seed(0)
    images = torch.rand(2, 3, 32, 32)
    imagenet = SpatialEncoder(EncoderConfig(width=8, blocks=(1, 1, 1), input_norm="imagenet")).eval()
    symmetric = SpatialEncoder(EncoderConfig(width=8, blocks=(1, 1, 1))).eval()
    symmetric.load_state_dict(imagenet.state_dict())
    mean, std = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    # x * 2 - 1 of these images is (images - mean) / std: the same input to conv1
    torch.testing.assert_close(imagenet(images), symmetric(((images - mean) / std + 1) / 2), rtol=1e-5, atol=1e-5)
    assert not torch.allclose(imagenet(images), symmetric(images), atol=1e-3)


def test_input_norm_is_a_model_setting_symmetric_by_default_and_checked():
    assert EncoderConfig().input_norm == "symmetric"
    assert ModelConfig.from_dict({"encoder": {"width": 8}}).encoder.input_norm == "symmetric"  # an older checkpoint's
    assert "mean" not in SpatialEncoder(EncoderConfig(width=8, blocks=(1, 1, 1))).state_dict()  # the config holds it
    with pytest.raises(ValueError, match="^`input_norm` must be 'symmetric' or 'imagenet', got 'zscore'$"):
        EncoderConfig(input_norm="zscore")
    with pytest.raises(ValueError, match="^model config: encoder.input_norm must be 'symmetric' or 'imagenet'"):
        ModelConfig.from_dict({"encoder": {"input_norm": "zscore"}})  # a section's setting, named with its path
