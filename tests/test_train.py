"""nrc-model train: the loss falls, checkpoints round-trip, resume continues, DDP syncs."""

import json
import os
import socket

import pytest
import torch
import torch.multiprocessing as torch_mp
from click.testing import CliRunner

from cli.model import main
from nrc_model.model import NRC
from nrc_model.config import ModelConfig
from nrc_model.train import TrainConfig, load_checkpoint, resolve_config, train


def tiny(tiny_pairs, out, **kw):
    return resolve_config({"shards": str(tiny_pairs), "out": str(out), "workers": 0, "seed": 1, **kw}, None)


def rows(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_a_short_tiny_run_lowers_the_loss_and_writes_its_files(tiny_pairs, tmp_path):
    run = tmp_path / "run"
    train(tiny(tiny_pairs, run, steps=60, checkpoint_every=30))
    log = rows(run)
    assert [r["step"] for r in log] == list(range(1, 61))
    assert {"step", "loss", "psnr", "active_codes", "pairs_per_s"} <= set(log[0])
    first = sum(r["loss"] for r in log[:10]) / 10
    last = sum(r["loss"] for r in log[-10:]) / 10
    assert last < 0.8 * first
    assert (run / "checkpoints/last.pt").is_file() and (run / "checkpoints/step-0000030.pt").is_file()
    config = json.loads((run / "config.json").read_text())
    assert config["train"]["steps"] == 60 and config["model"]["encoder"]["width"] == 8


def test_checkpoint_round_trip_restores_the_same_model(tiny_pairs, tmp_path):
    run = tmp_path / "run"
    train(tiny(tiny_pairs, run, steps=3))
    state = load_checkpoint(run / "checkpoints/last.pt")
    model = NRC(ModelConfig.from_dict(state["model_config"]))
    model.load_state_dict(state["model"])
    again = NRC(ModelConfig.from_dict(state["model_config"]))
    again.load_state_dict(torch.load(run / "checkpoints/last.pt", weights_only=False)["model"])
    model.eval(), again.eval()
    x = torch.rand(1, 3, 48, 48)
    assert torch.equal(model.encode(x), again.encode(x))
    assert state["step"] == 3 and state["optimizer"]["state"]


def test_resume_continues_without_repeating_a_step(tiny_pairs, tmp_path):
    run = tmp_path / "run"
    train(tiny(tiny_pairs, run, steps=8, checkpoint_every=4))
    # A crash after step 8's row but before... simulate rows logged past the last checkpoint.
    with open(run / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"step": 9, "loss": 1.0, "psnr": 0.0, "active_codes": 9, "pairs_per_s": 1}) + "\n")
        f.write('{"step": 10, "lo')  # a row cut short by a kill
    train(tiny(tiny_pairs, run, steps=12), resume=True)
    log = rows(run)
    assert [r["step"] for r in log] == list(range(1, 13))
    assert log[8]["loss"] != 1.0
    assert load_checkpoint(run / "checkpoints/last.pt")["step"] == 12


def test_stop_ends_training_at_its_step_with_a_checkpoint_there(tiny_pairs, tmp_path):
    run = tmp_path / "run"
    last = train(tiny(tiny_pairs, run, steps=50), stop=lambda row: row["step"] == 3)
    assert last["step"] == 3 and [r["step"] for r in rows(run)] == [1, 2, 3]
    assert load_checkpoint(run / "checkpoints/last.pt")["step"] == 3  # not a multiple of checkpoint_every
    train(tiny(tiny_pairs, run, steps=5), resume=True)
    assert [r["step"] for r in rows(run)] == [1, 2, 3, 4, 5]


def test_a_config_file_and_flags_merge_section_by_section(tiny_pairs, tmp_path):
    (tmp_path / "c.json").write_text(json.dumps({"steps": 7, "model": {"codebook": {"lam": 20.0}}}))
    cfg = resolve_config({"shards": str(tiny_pairs), "out": str(tmp_path), "model": {"render": {"coarse": 8}}},
                         str(tmp_path / "c.json"))
    assert cfg.steps == 7 and cfg.model == {"codebook": {"lam": 20.0}, "render": {"coarse": 8}}


def test_init_from_copies_the_encoder(tiny_pairs, tmp_path):
    train(tiny(tiny_pairs, tmp_path / "a", steps=2))
    train(tiny(tiny_pairs, tmp_path / "b", steps=1, lr=0.0, init_from=str(tmp_path / "a/checkpoints/last.pt")))
    a = load_checkpoint(tmp_path / "a/checkpoints/last.pt")["model"]
    b = load_checkpoint(tmp_path / "b/checkpoints/last.pt")["model"]
    assert torch.equal(a["encoder.conv1.0.weight"], b["encoder.conv1.0.weight"])
    with pytest.raises(ValueError, match="does not fit"):
        train(tiny(tiny_pairs, tmp_path / "c", steps=1, model={"encoder": {"width": 16}},
                   init_from=str(tmp_path / "a/checkpoints/last.pt")))


def run_cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_cli_trains_and_refuses_bad_input(tiny_pairs, tmp_path):
    result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "r", "--steps", 3, "--workers", 0,
                     "--no-variation", "--fixed-codes", 6, "--no-progress")
    assert result.exit_code == 0, result.output
    assert json.loads(result.output.strip().splitlines()[-1])["active_codes"] == 6
    cases = [
        (["--steps", 0], "--steps must be at least 1"),
        (["--shards", tmp_path / "nope"], "no such shard"),
        (["--resume"], "no such checkpoint"),
    ]
    for extra, message in cases:
        args = ["train", "--shards", tiny_pairs, "--out", tmp_path / "x", "--workers", 0, "--no-progress", *extra]
        result = run_cli(*args)
        assert result.exit_code == 2 and message in result.output, (extra, result.output)
    for extra, message in [(["--samples", 0], "coarse samples >= 1"), (["--fine-samples", -1], "fine samples >= 0"),
                           (["--workers", -1], "--workers")]:
        result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "z", "--no-progress", *extra)
        assert result.exit_code == 2 and message in result.output, (extra, result.output)
    for text, message in [("[1]", "JSON object"), ('{"steps": "x"}', "steps must be int"), ("{", "not a readable JSON")]:
        (tmp_path / "bad.json").write_text(text)
        result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "z", "--config", tmp_path / "bad.json")
        assert result.exit_code == 2 and message in result.output, (text, result.output)
    (tmp_path / "cfg.json").write_text('{"stepz": 3}')
    result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "y", "--config", tmp_path / "cfg.json")
    assert result.exit_code == 2 and "unknown keys ['stepz']" in result.output
    result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "r", "--steps", 3, "--no-progress")
    assert result.exit_code == 2 and "--resume" in result.output


def _rank(rank, world, port, cfg, out):
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "MASTER_ADDR": "127.0.0.1",
                       "MASTER_PORT": str(port), "LOCAL_RANK": str(rank)})
    import nrc_model.train as t

    captured = {}
    original = t.NRC

    class Spy(original):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            captured["model"] = self

    t.NRC = Spy
    t.train(cfg)
    total = sum(float(p.detach().double().sum()) for p in captured["model"].parameters())
    with open(os.path.join(out, f"rank{rank}.json"), "w") as f:
        json.dump({"checksum": total}, f)


def test_two_ranks_on_gloo_train_in_sync_and_only_rank_0_writes(tiny_pairs, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = TrainConfig(**{**vars(tiny(tiny_pairs, tmp_path / "run", steps=4)), "workers": 0})
    torch_mp.spawn(_rank, args=(2, port, cfg, str(tmp_path)), nprocs=2, join=True)
    sums = [json.loads((tmp_path / f"rank{r}.json").read_text())["checksum"] for r in range(2)]
    assert sums[0] == pytest.approx(sums[1], rel=1e-9, abs=1e-9)
    assert [r["step"] for r in rows(tmp_path / "run")] == [1, 2, 3, 4]
    assert json.loads((tmp_path / "run/config.json").read_text())["world_size"] == 2
