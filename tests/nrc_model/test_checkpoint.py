"""nrc_model/checkpoint.py: the format (version 1, its keys), the round trip, checkpoints of
older code, and files that are not checkpoints."""

import os

import pytest
import torch

from nrc_model.checkpoint import (
    CHECKPOINT_KEYS,
    CHECKPOINT_VERSION,
    load_checkpoint,
    load_encoder,
    model_from_checkpoint,
    save_checkpoint,
)
from nrc_model.configs import ModelConfig, TrainConfig, preset_model
from nrc_model.distributed import rng_state
from nrc_model.model import NRC


def test_the_format_is_version_1_with_exactly_its_keys(tiny_checkpoint):
    state = torch.load(tiny_checkpoint, weights_only=False)
    assert CHECKPOINT_VERSION == 1 and state["version"] == 1
    assert set(state) == {"version", "model", "optimizer", "model_config", "train_config", "step", "rng", "stream"}
    assert set(CHECKPOINT_KEYS) == set(state) - {"version", "rng", "stream"}
    assert set(state["train_config"]) == {f for f in TrainConfig.__dataclass_fields__}


def test_checkpoint_round_trip_restores_the_same_model(tiny_checkpoint):
    state = load_checkpoint(tiny_checkpoint)
    model = NRC(ModelConfig.from_dict(state["model_config"]))
    model.load_state_dict(state["model"])
    again = model_from_checkpoint(torch.load(tiny_checkpoint, weights_only=False), tiny_checkpoint)
    model.eval(), again.eval()
    x = torch.rand(1, 3, 48, 48)
    assert torch.equal(model.encode(x), again.encode(x))
    assert state["step"] == 3 and state["optimizer"]["state"]


def test_save_then_load_gives_back_what_was_saved(tmp_path):
    torch.manual_seed(0)
    model = NRC(preset_model("tiny"))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    cfg = TrainConfig(shards="s", out="o")
    save_checkpoint(tmp_path / "c.pt", model, optimizer, 7, cfg, [rng_state(torch.device("cpu"))])
    state = load_checkpoint(tmp_path / "c.pt")
    assert state["step"] == 7 and state["train_config"]["shards"] == "s" and len(state["rng"]) == 1
    assert state["model_config"] == model.cfg.to_dict()
    assert all(torch.equal(v, state["model"][k]) for k, v in model.state_dict().items())
    assert not list(tmp_path.glob("*.tmp*"))  # written atomically, nothing left beside it


def test_a_full_disk_is_one_line_naming_the_checkpoint_and_leaves_the_one_there_intact(tmp_path, monkeypatch):
    model = NRC(preset_model("tiny"))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    path, cfg = tmp_path / "checkpoints/last.pt", TrainConfig(shards="s", out="o")
    save_checkpoint(path, model, optimizer, 7, cfg, [])
    before = path.read_bytes()
    save = torch.save

    def onto_a_full_disk(obj, f):  # what torch writes goes to /dev/full, as a full disk takes it
        if isinstance(f, (str, os.PathLike)):  # torch's own writer: "[enforce fail at inline_container.cc...]"
            return save(obj, "/dev/full")
        with open("/dev/full", "wb") as full:
            return save(obj, full)

    monkeypatch.setattr(torch, "save", onto_a_full_disk)
    with pytest.raises(OSError) as e:  # issue 27, 8: a 50-line RuntimeError from torch's C++ writer
        save_checkpoint(path, model, optimizer, 8, cfg, [])
    assert str(e.value) == f"{path}: cannot write the checkpoint (No space left on device); nothing there was replaced"
    assert path.read_bytes() == before and os.listdir(path.parent) == ["last.pt"]


def test_a_checkpoint_of_the_first_code_loads_with_its_buffer_renamed(tiny_checkpoint, tmp_path):
    state = torch.load(tiny_checkpoint, weights_only=False)
    state["model"]["codebook.active_seen"] = state["model"].pop("codebook.drawn")
    for key in ("codebook.draws", "codebook.idle"):  # written before re-seeding existed
        del state["model"][key]
    del state["rng"]
    torch.save(state, tmp_path / "old.pt")
    model = model_from_checkpoint(load_checkpoint(tmp_path / "old.pt"), tmp_path / "old.pt")
    assert int(model.codebook.drawn) == int(model.codebook.draws) > 0


@pytest.mark.parametrize("content, says", [
    (None, "no such checkpoint"),
    (b"junk", "not a readable checkpoint"),
    ({"version": 2}, "not an nrc checkpoint (version 1)"),
    ({"version": 1, "model": {}}, "not a complete nrc checkpoint (no optimizer, model_config, train_config, step)"),
    ({"version": 1, "model": {}, "optimizer": {}, "model_config": {}, "train_config": {}, "step": True},
     "not a valid nrc checkpoint (step True)"),
])
def test_what_is_not_a_checkpoint_is_refused_naming_the_file(tmp_path, content, says):
    path = tmp_path / "c.pt"
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        torch.save(content, path)
    with pytest.raises(ValueError) as e:
        load_checkpoint(path)
    assert str(e.value).startswith(f"{path}: {says}")


def test_a_checkpoint_whose_weights_are_not_finite_is_refused_for_every_use(tiny_checkpoint, tmp_path):
    state = torch.load(tiny_checkpoint, weights_only=False)
    state["model"]["encoder.layer1.0.conv1.weight"][0, 0, 0, 0] = float("nan")
    torch.save(state, tmp_path / "spoiled.pt")
    message = (f"{tmp_path / 'spoiled.pt'}: not a usable checkpoint: its 'encoder.layer1.0.conv1.weight' holds NaN "
               "or infinite values")
    for use in (load_checkpoint, lambda path: load_encoder(NRC(preset_model("tiny")), path)):  # evaluation, init_from
        with pytest.raises(ValueError) as e:
            use(tmp_path / "spoiled.pt")
        assert str(e.value) == message


def test_an_encoder_that_does_not_fit_is_refused_naming_the_file(tiny_checkpoint):
    model = NRC(ModelConfig.from_dict({**preset_model("tiny").to_dict(), "encoder": {"width": 16}}))
    with pytest.raises(ValueError, match=f"{tiny_checkpoint}: its encoder does not fit this config"):
        load_encoder(model, tiny_checkpoint)


def test_load_encoder_takes_an_nrc_checkpoints_encoder_or_a_resnet34s_weights(tiny_checkpoint, tmp_path):
    model = NRC(preset_model("tiny"))
    line = load_encoder(model, tiny_checkpoint)
    saved = load_checkpoint(tiny_checkpoint)["model"]
    assert torch.equal(model.encoder.layer3[0].conv2.weight, saved["encoder.layer3.0.conv2.weight"])
    assert line == f"{tiny_checkpoint}: loaded the encoder of an nrc checkpoint at step 3 (54 tensors)"
    tiny = preset_model("tiny").to_dict()
    imagenet = NRC(ModelConfig.from_dict({**tiny, "encoder": {**tiny["encoder"], "input_norm": "imagenet"}}))
    assert load_encoder(imagenet, tiny_checkpoint).endswith(
        "(54 tensors); it was trained on symmetric inputs, this model takes imagenet")
    paper = NRC(ModelConfig.from_dict({"decoder": {"hidden": 8, "blocks": 1}, "variation": {"hidden": 8}}))
    weights = {f"module.encoder_q.{k}": v for k, v in paper.encoder.state_dict().items()}
    weights = {k.replace("conv1.0.", "conv1.").replace("conv1.1.", "bn1.").replace(".down.", ".downsample."): v + 1
               for k, v in weights.items()}  # as torchvision names them, under MoCo's prefix
    torch.save({"state_dict": weights}, tmp_path / "moco.pth")
    assert "loaded 174 tensors of a ResNet34" in load_encoder(paper, tmp_path / "moco.pth")
    assert torch.equal(paper.encoder.layer2[0].down[1].running_mean, weights["module.encoder_q.layer2.0.downsample.1.running_mean"])
    with pytest.raises(ValueError, match=f"^{tmp_path / 'none.pth'}: no such file$"):
        load_encoder(paper, tmp_path / "none.pth")
