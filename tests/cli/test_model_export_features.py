"""nrc-model export-features end to end on the tiny checkpoint; bad input in one line."""

import json

import pyarrow.parquet as pq
from click.testing import CliRunner

from cli.model import main


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_export_features_writes_codes_and_pooled_instance_codes(tiny_checkpoint, tiny_dataset, tmp_path):
    result = run("export-features", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, "--max-frames", 5,
                 "--grid", 4, "--out", tmp_path / "feats", "--no-progress")
    assert result.exit_code == 0, result.output
    table = pq.read_table(tmp_path / "feats/features.parquet")
    meta = json.loads((tmp_path / "feats/meta.json").read_text())
    assert table.num_rows == 5 and meta["shapes"] == {"codes": [24, 24], "instance": [4, 4, 64]}
    assert len(table.column("codes")[0]) == 24 * 24 and len(table.column("instance")[0]) == 4 * 4 * 64


def test_export_features_refuses_bad_input(tiny_checkpoint, tiny_dataset, tmp_path):
    cases = [
        (["--grid", 0], "--grid must be at least 1"),
        (["--max-frames", 0], "--max-frames must be at least 1"),
        (["--grid", 100000], "--grid 100000 is larger than the feature map (24 x 24 cells"),
    ]
    for args, message in cases:
        result = run("export-features", "--checkpoint", tiny_checkpoint, "--frames", tiny_dataset, *args,
                     "--out", tmp_path / "f", "--no-progress")
        assert result.exit_code == 2 and message in result.output, (args, result.output)
        assert len(result.output.strip().splitlines()) == 1



def test_export_features_feeds_the_encoder_as_the_checkpoint_says(tiny_pairs, tiny_dataset, tmp_path):
    import torch

    from nrc_model.checkpoint import load_checkpoint, model_from_checkpoint
    from nrc_model.configs import resolve_config
    from nrc_model.eval.codes import images_tensor
    from nrc_model.eval.frames import read_frames, select_frames
    from nrc_model.train import train

    train(resolve_config({"shards": str(tiny_pairs), "out": str(tmp_path / "r"), "steps": 2, "workers": 0,
                          "model": {"encoder": {"input_norm": "imagenet"}}}, None))
    checkpoint = tmp_path / "r/checkpoints/last.pt"
    result = run("export-features", "--checkpoint", checkpoint, "--frames", tiny_dataset, "--max-frames", 4,
                 "--grid", 2, "--out", tmp_path / "feats", "--no-progress")
    assert result.exit_code == 0, result.output
    exported = torch.tensor(pq.read_table(tmp_path / "feats/features.parquet").column("codes").to_pylist())
    # the reference: the same weights behind the old x * 2 - 1, fed images that it turns into (x - mean) / std
    state = load_checkpoint(checkpoint)
    state["model_config"]["encoder"]["input_norm"] = "symmetric"
    model = model_from_checkpoint(state, checkpoint).eval()
    images = images_tensor(read_frames(tiny_dataset, select_frames(tiny_dataset, None, "test", 4)), "cpu")
    mean, std = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        def codes(x):
            return model.codebook.nearest(model.encode(x).permute(0, 2, 3, 1)).reshape(len(x), -1)
        expected, symmetric = codes(((images - mean) / std + 1) / 2), codes(images)
    same = (exported == expected).float().mean().item()
    assert same > 0.99  # not all: a cell whose two nearest codes tie within a rounding may flip
    assert (exported == symmetric).float().mean() < 0.9  # what ignoring the setting would export (0.81 here)
