"""nrc_model/train.py: the loss falls, resume continues, stop ends, init_from copies, DDP syncs,
the generators go on."""

import json
import os
import socket
import time

import pytest
import torch
import torch.multiprocessing as torch_mp

from nrc_data.run.errors import ConfigError
from nrc_model.checkpoint import load_checkpoint
from nrc_model.configs import TrainConfig, resolve_config
from nrc_model.model import NRC
from nrc_model.train import RunExists, train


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


def test_init_from_copies_the_encoder(tiny_pairs, tmp_path):
    train(tiny(tiny_pairs, tmp_path / "a", steps=2))
    train(tiny(tiny_pairs, tmp_path / "b", steps=1, lr=1e-30, init_from=str(tmp_path / "a/checkpoints/last.pt")))
    a = load_checkpoint(tmp_path / "a/checkpoints/last.pt")["model"]
    b = load_checkpoint(tmp_path / "b/checkpoints/last.pt")["model"]
    assert torch.equal(a["encoder.conv1.0.weight"], b["encoder.conv1.0.weight"])
    with pytest.raises(ValueError, match="does not fit"):
        train(tiny(tiny_pairs, tmp_path / "c", steps=1, model={"encoder": {"width": 16}},
                   init_from=str(tmp_path / "a/checkpoints/last.pt")))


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


def test_a_resumed_run_draws_on_from_the_saved_generator_state(tiny_pairs, tmp_path, monkeypatch):
    drawn = []  # torch's generator state as each step's forward pass begins
    forward = NRC.forward

    def spy(self, batch):
        drawn.append(torch.get_rng_state())
        return forward(self, batch)

    monkeypatch.setattr(NRC, "forward", spy)  # the class's: a resumed model is built by the checkpoint module
    train(tiny(tiny_pairs, tmp_path / "whole", steps=3))
    whole = drawn[:]
    drawn.clear()
    train(tiny(tiny_pairs, tmp_path / "cut", steps=2))
    saved = load_checkpoint(tmp_path / "cut/checkpoints/last.pt")["rng"][0]["torch"]
    train(tiny(tiny_pairs, tmp_path / "cut", steps=3), resume=True)
    assert torch.equal(drawn[2], saved) and torch.equal(drawn[2], whole[2])  # step 3 as if never stopped


def test_a_run_into_a_run_directory_or_past_its_steps_is_refused_in_library_terms(tiny_pairs, tmp_path):
    train(tiny(tiny_pairs, tmp_path / "run", steps=2))
    with pytest.raises(RunExists) as e:  # nrc-model train words it with its flags
        train(tiny(tiny_pairs, tmp_path / "run", steps=4))
    assert e.value.out == str(tmp_path / "run") and "holds a run already" in str(e.value)
    with pytest.raises(ConfigError) as e:
        train(tiny(tiny_pairs, tmp_path / "run", steps=2), resume=True)
    assert e.value.field == "steps" and e.value.message == f"must be more than 2 to go on: {tmp_path / 'run'} is at step 2 already"


def test_weights_that_explode_but_stay_finite_stop_the_run_keeping_its_last_checkpoint(tiny_pairs, tmp_path):
    from nrc_model.train import MAX_WEIGHT, NonFiniteLoss

    run = tmp_path / "run"
    train(tiny(tiny_pairs, run, steps=2))
    # lr 1e3: the loss (bounded by the sigmoid) stays finite while the weights grow by ~1e3 a
    # step; 15 such steps used to finish and save them (4.9e3 in the weights, 2e17 in batch norm's variances)
    with pytest.raises(NonFiniteLoss) as e:
        train(tiny(tiny_pairs, run, steps=15, lr=1e3, checkpoint_every=1), resume=True)
    assert str(e.value).startswith("step 3: the weights exploded (one reached ")
    assert f"past {MAX_WEIGHT:g}); stopped (checkpoints/last.pt kept at step 2)" in str(e.value)
    last = load_checkpoint(run / "checkpoints/last.pt")
    assert last["step"] == 2 and all(v.abs().max() < 100 for v in last["model"].values() if v.is_floating_point())
    assert [r["step"] for r in rows(run)] == [1, 2]


def _rank_with_a_nan_loss(rank, world, port, cfg, out):
    """A rank of a 2-rank run whose rank 1 sees a NaN loss at step 2 (its gradients finite: the
    other rank's weights stay fine, so only agreeing tells it to stop); each writes how it ended."""
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "MASTER_ADDR": "127.0.0.1",
                       "MASTER_PORT": str(port), "LOCAL_RANK": str(rank)})
    import nrc_model.train as t

    forward, calls = NRC.forward, [0]

    def spoiled(self, batch):
        result = forward(self, batch)
        calls[0] += 1
        if rank == 1 and calls[0] == 2:
            result["loss"] = result["loss"] + float("nan")  # the value only: no NaN in the gradients
        return result

    NRC.forward = spoiled
    try:
        t.train(cfg)
        ended = "finished"
    except t.NonFiniteLoss as e:
        ended = str(e)
    with open(os.path.join(out, f"rank{rank}.txt"), "w") as f:
        f.write(ended)


def test_a_nan_loss_on_one_rank_stops_every_rank_at_that_step_instead_of_hanging_them(tiny_pairs, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = TrainConfig(**{**vars(tiny(tiny_pairs, tmp_path / "run", steps=6)), "workers": 0})
    ranks = torch_mp.spawn(_rank_with_a_nan_loss, args=(2, port, cfg, str(tmp_path)), nprocs=2, join=False)
    deadline = time.time() + 300  # against a hang only (it waited in all-reduce for the dead rank)
    while not ranks.join(timeout=1) and time.time() < deadline:
        pass
    for process in ranks.processes:
        process.kill()  # any rank still waiting
    ended = [(tmp_path / f"rank{r}.txt").read_text() for r in range(2)]
    assert ended[1].startswith("step 2: the loss is nan; stopped (no checkpoint written)")
    assert ended[0].startswith("step 2: the loss or the weights diverged on another rank; stopped")
    assert [r["step"] for r in rows(tmp_path / "run")] == [1]


def test_persistent_loader_workers_train_the_run_restarted_ones_do(tiny_pairs, tmp_path):
    from nrc_data.loading import make_loader

    epoch = len(make_loader(tiny_pairs, batch_size=4, num_workers=0))
    for persistent in (True, False):  # into a second epoch, handed to the kept worker (or it replayed the first)
        train(tiny(tiny_pairs, tmp_path / str(persistent), steps=epoch + 2, workers=1, persistent_workers=persistent))
    kept, restarted = (load_checkpoint(tmp_path / f"{p}/checkpoints/last.pt")["model"] for p in (True, False))
    assert all(torch.equal(kept[k], restarted[k]) for k in kept)
    assert [r["loss"] for r in rows(tmp_path / "True")] == [r["loss"] for r in rows(tmp_path / "False")]
    assert json.loads((tmp_path / "True/config.json").read_text())["train"]["persistent_workers"] is True
