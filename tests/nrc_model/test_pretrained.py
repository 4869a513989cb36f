"""nrc_model/pretrained.py: a ResNet34 state dict in torchvision's layout (random tensors under
its real names and shapes, made here: no download), as .pth, safetensors or inside a MoCo
checkpoint, gives the encoder the outputs of a forward pass written here with
torch.nn.functional from those tensors; what does not fit is refused in one line."""

import argparse

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import save_file  # the format's own writer: an independent check of our reader

from conftest import RESNET34_LAYERS, resnet34_state_dict

from nrc_model.configs import EncoderConfig
from nrc_model.encoder import SpatialEncoder
from nrc_model.pretrained import load_resnet34, read_weights

def test_the_made_state_dict_has_torchvisions_resnet34_keys_and_size():
    sd = resnet34_state_dict()
    assert len(sd) == 218  # stem 6, 16 blocks x 12, 3 downsamples x 6, fc 2
    assert sd["conv1.weight"].shape == (64, 3, 7, 7) and sd["fc.weight"].shape == (1000, 512)
    assert sd["layer2.0.downsample.0.weight"].shape == (128, 64, 1, 1) and "layer1.0.downsample.0.weight" not in sd
    assert sd["layer3.5.conv2.weight"].shape == (256, 256, 3, 3) and sd["layer4.2.bn2.running_var"].shape == (512,)
    buffers = ("running_mean", "running_var", "num_batches_tracked")
    assert sum(v.numel() for k, v in sd.items() if not k.endswith(buffers)) == 21797672  # torchvision's num_params


def reference_features(sd: dict, images: torch.Tensor, input_norm: str) -> torch.Tensor:
    """(B, 512, H/2, W/2): pixelNeRF's pyramid from torchvision-named tensors, in functional form."""
    if input_norm == "imagenet":
        x = (images - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)) / torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    else:
        x = images * 2 - 1

    def bn(x, p):
        return F.batch_norm(x, sd[f"{p}.running_mean"], sd[f"{p}.running_var"], sd[f"{p}.weight"], sd[f"{p}.bias"],
                            training=False, eps=1e-5)

    c1 = F.relu(bn(F.conv2d(x, sd["conv1.weight"], stride=2, padding=3), "bn1"))
    x, pyramid = F.max_pool2d(c1, 3, 2, 1), []
    for i, (_, blocks, stride) in enumerate(RESNET34_LAYERS[:3], start=1):
        for b in range(blocks):
            p, s = f"layer{i}.{b}", stride if b == 0 else 1
            out = F.relu(bn(F.conv2d(x, sd[f"{p}.conv1.weight"], stride=s, padding=1), f"{p}.bn1"))
            out = bn(F.conv2d(out, sd[f"{p}.conv2.weight"], padding=1), f"{p}.bn2")
            short = bn(F.conv2d(x, sd[f"{p}.downsample.0.weight"], stride=s), f"{p}.downsample.1") \
                if f"{p}.downsample.0.weight" in sd else x
            x = F.relu(out + short)
        pyramid.append(x)
    up = [F.interpolate(f, size=c1.shape[-2:], mode="bilinear", align_corners=False) for f in pyramid]
    return torch.cat([c1, *up], dim=1)


def loaded_encoder(path, input_norm="symmetric") -> tuple[SpatialEncoder, str]:
    encoder = SpatialEncoder(EncoderConfig(input_norm=input_norm))
    line = load_resnet34(encoder, read_weights(path), path)
    return encoder, line


def features(encoder: SpatialEncoder, images: torch.Tensor) -> torch.Tensor:
    """The encoder's output in float64 and eval mode (BatchNorm from its running statistics)."""
    return encoder.double().eval()(images)


@pytest.mark.parametrize("input_norm", ["symmetric", "imagenet"])
def test_a_torchvision_state_dict_gives_the_reference_forward(tmp_path, input_norm):
    sd = resnet34_state_dict()
    torch.save(sd, tmp_path / "resnet34.pth")
    encoder, line = loaded_encoder(tmp_path / "resnet34.pth", input_norm)
    images = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    expected = reference_features({k: v.double() for k, v in sd.items()}, images, input_norm)
    assert expected.shape == (2, 512, 32, 48)
    torch.testing.assert_close(features(encoder, images), expected, rtol=1e-9, atol=1e-9)
    assert line == (f"{tmp_path / 'resnet34.pth'}: loaded 174 tensors of a ResNet34 (torchvision's layout) into "
                    "the encoder's conv1 and layer1-3; ignored layer4, fc")
    assert int(encoder.conv1[1].num_batches_tracked) == 12345  # the buffers come too


def moco_checkpoint(sd: dict, prefix: str, other: str) -> dict:
    """A MoCo run's checkpoint: its backbone under ``prefix`` (with MoCo's MLP head as fc), a key
    (momentum) encoder under ``other`` holding other values, a queue, and what else it saves."""
    backbone = {k: v for k, v in sd.items() if not k.startswith("fc.")}
    backbone.update({"fc.0.weight": torch.randn(512, 512), "fc.0.bias": torch.zeros(512),
                     "fc.2.weight": torch.randn(128, 512), "fc.2.bias": torch.zeros(128)})
    state = {prefix + k: v for k, v in backbone.items()}
    state.update({other + k: v + 1 for k, v in backbone.items()})
    state.update({"module.queue": torch.randn(128, 16), "module.queue_ptr": torch.zeros(1, dtype=torch.long)})
    return {"epoch": 200, "arch": "resnet34", "state_dict": state, "optimizer": {"state": {}, "param_groups": []}}


@pytest.mark.parametrize("prefix, other", [("module.encoder_q.", "module.encoder_k."), ("encoder_q.", "encoder_k."),
                                           ("module.base_encoder.", "module.momentum_encoder."),
                                           ("base_encoder.", "momentum_encoder."), ("backbone.", "target.")])
def test_a_moco_checkpoint_gives_what_its_backbone_alone_gives(tmp_path, prefix, other):
    sd = resnet34_state_dict()
    torch.save(sd, tmp_path / "plain.pth")
    torch.save(moco_checkpoint(sd, prefix, other), tmp_path / "moco.pth.tar")
    plain, _ = loaded_encoder(tmp_path / "plain.pth")
    moco, line = loaded_encoder(tmp_path / "moco.pth.tar")
    assert all(torch.equal(a, b) for a, b in zip(plain.state_dict().values(), moco.state_dict().values()))
    other_group = other.removesuffix(".")
    assert line.endswith(f"loaded 174 tensors of a ResNet34 (keys under {prefix!r}) into the encoder's conv1 and "
                         f"layer1-3; ignored {prefix}layer4, {prefix}fc, {other_group}, module.queue, module.queue_ptr")


def test_safetensors_read_as_the_pth_of_the_same_tensors(tmp_path):
    sd = resnet34_state_dict()
    torch.save(sd, tmp_path / "resnet34.pth")
    save_file({**sd, "fc.weight": sd["fc.weight"].half()}, str(tmp_path / "resnet34.safetensors"),
              metadata={"format": "pt"})
    read = read_weights(tmp_path / "resnet34.safetensors")
    assert read.keys() == sd.keys() and read["fc.weight"].dtype == torch.float16
    assert all(torch.equal(read[k], sd[k]) for k in sd if k != "fc.weight")
    pth, _ = loaded_encoder(tmp_path / "resnet34.pth")
    st, line = loaded_encoder(tmp_path / "resnet34.safetensors")
    assert all(torch.equal(a, b) for a, b in zip(pth.state_dict().values(), st.state_dict().values()))
    assert "loaded 174 tensors" in line


def test_a_file_without_num_batches_tracked_loads_the_rest(tmp_path):
    sd = {k: v for k, v in resnet34_state_dict().items() if not k.endswith("num_batches_tracked")}
    torch.save(sd, tmp_path / "old.pth")  # as files saved before BatchNorm counted its batches
    encoder, line = loaded_encoder(tmp_path / "old.pth")
    assert "loaded 145 tensors" in line and torch.equal(encoder.layer3[5].bn2.running_var, sd["layer3.5.bn2.running_var"])


def refusal(tmp_path, obj, encoder=None, name="w.pth") -> str:
    path = tmp_path / name
    if isinstance(obj, bytes):
        path.write_bytes(obj)
    else:
        torch.save(obj, path)
    with pytest.raises(ValueError) as e:
        load_resnet34(encoder or SpatialEncoder(EncoderConfig()), read_weights(path), path)
    message = str(e.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    return message.removeprefix(f"{path}: ")


def test_what_does_not_fit_is_refused_in_one_line_naming_the_file_and_the_key(tmp_path):
    sd = resnet34_state_dict()
    assert refusal(tmp_path, resnet34_state_dict(width=32)) == \
        "'conv1.weight' is (32, 3, 7, 7) in the file; the encoder's 'conv1.0.weight' is (64, 3, 7, 7)"
    missing = {k: v for k, v in sd.items() if k != "layer3.5.bn2.running_var"}
    assert refusal(tmp_path, missing) == \
        "no 'layer3.5.bn2.running_var', which a ResNet34 has (for the encoder's 'layer3.5.bn2.running_var')"
    resnet18 = {k: v for k, v in sd.items() if not k.startswith(("layer1.2.", "layer2.2.", "layer2.3."))}
    assert refusal(tmp_path, resnet18).startswith("no 'layer1.2.conv1.weight'")
    extra = {**sd, "layer1.3.conv1.weight": torch.zeros(64, 64, 3, 3)}
    assert refusal(tmp_path, extra) == "'layer1.3.conv1.weight' is not a ResNet34's (the encoder has no place for it)"
    assert refusal(tmp_path, {**sd, "layer1.0.bn1.bias": torch.full((64,), float("nan"))}) == \
        "'layer1.0.bn1.bias' holds NaN or infinite values"
    tiny = SpatialEncoder(EncoderConfig(width=8, blocks=(1, 1, 1)))
    assert refusal(tmp_path, sd, tiny) == ("a ResNet34's weights fit only an encoder of width 64 and blocks (3, 4, 6), "
                                           "as the paper preset's; this model's has width 8 and blocks (1, 1, 1)")


def test_weights_or_statistics_past_their_bounds_are_refused_naming_the_file_and_the_key(tmp_path):
    sd = resnet34_state_dict()  # issue 27, 4: such a file loaded, and the run failed at step 1 blaming the lr
    assert refusal(tmp_path, {**sd, "layer1.0.conv1.weight": torch.full((64, 64, 3, 3), 1e30)}) == \
        "'layer1.0.conv1.weight' reaches 1e+30 (past 1000, a weight's bound)"
    assert refusal(tmp_path, {**sd, "layer2.0.bn1.running_var": torch.full((128,), -2e10)}) == \
        "'layer2.0.bn1.running_var' reaches 2e+10 (past 1e+06, a BatchNorm statistic's bound)"
    large_statistic = {**sd, "layer2.0.bn1.running_var": torch.full((128,), 5e5)}  # a weight's bound would refuse it
    torch.save(large_statistic, tmp_path / "ok.pth")
    assert "loaded 174 tensors" in loaded_encoder(tmp_path / "ok.pth")[1]


def test_a_file_that_is_not_a_state_dict_is_refused_naming_the_file(tmp_path):
    assert refusal(tmp_path, [1, 2, 3]) == \
        "not a state dict (a dict of named tensors, or a checkpoint holding one under 'state_dict'): it holds list"
    tiny = SpatialEncoder(EncoderConfig(width=8, blocks=(1, 1, 1)))  # what the file is is said first, for any preset
    assert refusal(tmp_path, [1, 2, 3], tiny).startswith("not a state dict (")
    assert refusal(tmp_path, {"decoder.weight": torch.zeros(2)}, tiny).startswith("not a ResNet34 in torchvision's")
    assert refusal(tmp_path, {"epoch": 3}).endswith("it holds a dict without tensors")
    assert refusal(tmp_path, {"decoder.weight": torch.zeros(2)}).startswith(
        "not a ResNet34 in torchvision's layout: no 'conv1.weight' at the top or under 'module.', ")
    assert refusal(tmp_path, b'{"conv1.weight": 1}').startswith("not a readable weights file (")
    assert refusal(tmp_path, b"").startswith("not a readable weights file (")
    assert refusal(tmp_path, {"state_dict": {}, "args": argparse.Namespace(lr=0.1)}).startswith(
        "holds argparse.Namespace objects, and foreign weights are loaded with torch.load(weights_only=True)")
    assert refusal(tmp_path, b"\x10\x00\x00\x00\x00\x00\x00\x00{", name="w.safetensors").startswith(
        "not a readable safetensors file (a header of 16 bytes in a file of 9)")
    header = b'{"conv1.weight":{"dtype":"F32","shape":[64,3,7,7],"data_offsets":[0,16]}}'
    assert refusal(tmp_path, len(header).to_bytes(8, "little") + header + bytes(16), name="w.safetensors") == \
        "not a readable safetensors file (tensor 'conv1.weight' of shape (64, 3, 7, 7) lies at bytes 0..16 of 16)"
