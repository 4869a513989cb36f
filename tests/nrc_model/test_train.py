"""nrc_model/train.py: the loss falls, resume continues, stop ends, init_from copies, DDP syncs,
the generators go on."""

import hashlib
import json
import os
import re
import socket
import time

import pytest
import torch
import torch.multiprocessing as torch_mp

from nrc_data.run.errors import ConfigError
from nrc_model.checkpoint import load_checkpoint, run_settings
from nrc_model.configs import TrainConfig, preset_model, resolve_config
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


def test_init_from_copies_the_encoder_and_the_run_records_the_file_and_its_sha256(tiny_pairs, tmp_path):
    train(tiny(tiny_pairs, tmp_path / "a", steps=2))
    init = tmp_path / "a/checkpoints/last.pt"
    notes = []
    train(tiny(tiny_pairs, tmp_path / "b", steps=1, lr=1e-30, init_from=str(init)), note=notes.append)
    a = load_checkpoint(init)["model"]
    b = load_checkpoint(tmp_path / "b/checkpoints/last.pt")["model"]
    assert torch.equal(a["encoder.conv1.0.weight"], b["encoder.conv1.0.weight"])
    assert notes == [f"{init}: loaded the encoder of an nrc checkpoint at step 2 (54 tensors)"]
    sha = hashlib.sha256(init.read_bytes()).hexdigest()
    recorded = json.loads((tmp_path / "b/config.json").read_text())["train"]
    assert (recorded["init_from"], recorded["init_sha256"]) == (str(init), sha)
    assert load_checkpoint(tmp_path / "b/checkpoints/last.pt")["train_config"]["init_sha256"] == sha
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

    keys, to_device = [], t.batch_to
    t.NRC = Spy
    t.batch_to = lambda batch, device: keys.append(list(batch["__key__"])) or to_device(batch, device)
    t.train(cfg)
    total = sum(float(p.detach().double().sum()) for p in captured["model"].parameters())
    with open(os.path.join(out, f"rank{rank}.json"), "w") as f:
        json.dump({"checksum": total, "keys": keys}, f)


def two_ranks(cfg: TrainConfig, tmp_path) -> None:
    """Train ``cfg`` on two gloo ranks (processes of their own); each writes its weights' checksum
    and the keys of its batches."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    torch_mp.spawn(_rank, args=(2, port, cfg, str(tmp_path)), nprocs=2, join=True)


def test_two_ranks_on_gloo_train_in_sync_and_only_rank_0_writes(tiny_pairs, tmp_path):
    two_ranks(TrainConfig(**{**vars(tiny(tiny_pairs, tmp_path / "run", steps=4)), "workers": 0}), tmp_path)
    sums = [json.loads((tmp_path / f"rank{r}.json").read_text())["checksum"] for r in range(2)]
    assert sums[0] == pytest.approx(sums[1], rel=1e-9, abs=1e-9)
    assert [r["step"] for r in rows(tmp_path / "run")] == [1, 2, 3, 4]
    assert json.loads((tmp_path / "run/config.json").read_text())["world_size"] == 2


def test_two_ranks_train_in_sync_through_and_after_a_freeze_of_the_encoder(tiny_pairs, tmp_path):
    train(tiny(tiny_pairs, tmp_path / "init", steps=1))
    start = encoder_of(tmp_path / "init/checkpoints/last.pt")
    cfg = tiny(tiny_pairs, tmp_path / "run", steps=4, checkpoint_every=2, freeze_encoder_steps=2,
               init_from=str(tmp_path / "init/checkpoints/last.pt"))
    two_ranks(cfg, tmp_path)  # DDP without find_unused_parameters: every weight has its (zero) gradient
    sums = [json.loads((tmp_path / f"rank{r}.json").read_text())["checksum"] for r in range(2)]
    assert sums[0] == pytest.approx(sums[1], rel=1e-9, abs=1e-9)
    assert all(torch.equal(v, start[k]) for k, v in encoder_of(tmp_path / "run/checkpoints/step-0000002.pt").items())
    assert not torch.equal(encoder_of(tmp_path / "run/checkpoints/step-0000004.pt")["encoder.conv1.0.weight"],
                           start["encoder.conv1.0.weight"])


def test_a_resumed_run_draws_on_from_the_saved_generator_state(tiny_pairs, tmp_path, monkeypatch):
    drawn = []  # torch's generator state as each step's forward pass begins
    forward = NRC.forward

    def spy(self, batch, **options):
        drawn.append(torch.get_rng_state())
        return forward(self, batch, **options)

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


def encoder_of(path) -> dict:
    return {k: v for k, v in load_checkpoint(path)["model"].items() if k.startswith("encoder.")}


def encoder_moments(path, n_encoder: int) -> list:
    """Adam's state of the encoder's weights (the first of the model's parameters) in a checkpoint."""
    state = load_checkpoint(path)["optimizer"]["state"]
    return [state.get(i) for i in range(n_encoder)]


def test_a_frozen_encoder_keeps_its_weights_and_statistics_for_its_steps_across_a_resume(tiny_pairs, tmp_path):
    train(tiny(tiny_pairs, tmp_path / "init", steps=2))
    start = encoder_of(tmp_path / "init/checkpoints/last.pt")
    run = tmp_path / "run"
    init = str(tmp_path / "init/checkpoints/last.pt")
    train(tiny(tiny_pairs, run, steps=2, checkpoint_every=1, init_from=init, freeze_encoder_steps=3))
    resumed = resolve_config({"shards": str(tiny_pairs), "out": str(run), "steps": 5}, None,
                             run_settings(run / "checkpoints/last.pt"))
    assert (resumed.freeze_encoder_steps, resumed.init_from) == (3, init)  # the run's own
    train(resumed, resume=True)  # on from step 2, in the freeze
    ckpt = {step: run / f"checkpoints/step-{step:07d}.pt" for step in range(1, 6)}
    n_encoder = len(list(NRC(preset_model("tiny")).encoder.parameters()))
    for step in (1, 2, 3):  # weights, running statistics and batch counts as they started
        assert all(torch.equal(v, start[k]) for k, v in encoder_of(ckpt[step]).items()), step
        assert encoder_moments(ckpt[step], n_encoder) == [None] * n_encoder  # Adam never stepped them
    decoder = [load_checkpoint(ckpt[s])["model"]["decoder.out.weight"] for s in (1, 3)]
    assert not torch.equal(*decoder)  # the rest of the model trains meanwhile
    after = encoder_of(ckpt[4])
    assert not torch.equal(after["encoder.conv1.0.weight"], start["encoder.conv1.0.weight"])
    assert not torch.equal(after["encoder.conv1.1.running_mean"], start["encoder.conv1.1.running_mean"])
    assert int(after["encoder.conv1.1.num_batches_tracked"]) == int(start["encoder.conv1.1.num_batches_tracked"]) + 1
    assert all(int(m["step"]) == 1 for m in encoder_moments(ckpt[4], n_encoder))  # Adam's moments start afresh


def test_a_resume_keeps_its_init_and_refuses_another_and_a_wrong_sha256_is_refused(tiny_pairs, tmp_path):
    train(tiny(tiny_pairs, tmp_path / "a", steps=1))
    init = str(tmp_path / "a/checkpoints/last.pt")
    train(tiny(tiny_pairs, tmp_path / "b", steps=1, init_from=init))
    (tmp_path / "a/checkpoints/last.pt").write_bytes(b"gone")  # a resume reads it no more
    notes = []
    train(tiny(tiny_pairs, tmp_path / "b", steps=2, init_from=init), resume=True, note=notes.append)
    assert notes == [] and json.loads((tmp_path / "b/config.json").read_text())["train"]["init_from"] == init
    other = str(tmp_path / "other.pth")
    with pytest.raises(ConfigError) as e:
        train(tiny(tiny_pairs, tmp_path / "b", steps=3, init_from=other), resume=True)
    assert e.value.field == "init_from" and e.value.message == (
        f"cannot change on a resume (nothing is loaded again: the checkpoint's weights go on): "
        f"{tmp_path / 'b'} was started from {init}, not from {other}")
    train(tiny(tiny_pairs, tmp_path / "c", steps=1))
    with pytest.raises(ConfigError, match="was started without one, not from"):
        train(tiny(tiny_pairs, tmp_path / "c", steps=2, init_from=str(tmp_path / "b/checkpoints/last.pt")), resume=True)
    with pytest.raises(ConfigError) as e:
        train(tiny(tiny_pairs, tmp_path / "d", steps=1, init_from=str(tmp_path / "b/checkpoints/last.pt"),
                   init_sha256="0" * 64))
    assert e.value.field == "init_sha256" and e.value.message.startswith(f"is {'0' * 64}, but ")
    assert not (tmp_path / "d/checkpoints").exists()


def test_weights_that_explode_but_stay_finite_stop_the_run_keeping_its_last_checkpoint(tiny_pairs, tmp_path):
    from nrc_model.divergence import MAX_WEIGHT
    from nrc_model.train import NonFiniteLoss

    run = tmp_path / "run"
    train(tiny(tiny_pairs, run, steps=2))
    # lr 1e3: the loss (bounded by the sigmoid) stays finite while the weights grow by ~1e3 a
    # step; 15 such steps used to finish and save them (4.9e3 in the weights, 2e17 in batch norm's variances)
    with pytest.raises(NonFiniteLoss) as e:
        train(tiny(tiny_pairs, run, steps=15, lr=1e3, checkpoint_every=1), resume=True)
    assert re.fullmatch(rf"step 3: [\w.]+\.weight reaches [\d.e+]+ \(past {MAX_WEIGHT:g}, a weight's bound\); "
                        r"stopped \(checkpoints/last.pt kept at step 2\); a smaller learning rate may help",
                        str(e.value)), e.value
    last = load_checkpoint(run / "checkpoints/last.pt")
    assert last["step"] == 2 and all(v.abs().max() < 100 for v in last["model"].values() if v.is_floating_point())
    assert [r["step"] for r in rows(run)] == [1, 2]


def test_batch_norm_statistics_that_explode_under_sane_weights_stop_the_run_before_last_pt_is_overwritten(tiny_pairs,
                                                                                                         tmp_path):
    from nrc_model.train import NonFiniteLoss

    # issue 27, 3: at lr 10 the weights grow by ~10 a step, far below their bound, while the
    # variances of what they compute reach 2e6 at step 2 (2e10 by step 40, all of it saved)
    run = tmp_path / "run"
    with pytest.raises(NonFiniteLoss) as e:
        train(tiny(tiny_pairs, run, steps=6, lr=10.0, checkpoint_every=1))
    assert re.fullmatch(r"step 2: encoder\.[\w.]+\.running_(var|mean) reaches [\d.e+]+ \(past 1e\+06, a "
                        r"BatchNorm statistic's bound\); stopped \(checkpoints/last.pt kept at step 1\); a smaller "
                        r"learning rate may help", str(e.value)), e.value
    last = load_checkpoint(run / "checkpoints/last.pt")
    assert last["step"] == 1 and [r["step"] for r in rows(run)] == [1]
    assert all(v.abs().max() <= (1e6 if "running" in k else 1e3)  # the bounds of divergence.py
               for k, v in last["model"].items() if v.is_floating_point() and k != "codebook.score")


def test_weights_of_1e30_in_an_init_from_file_are_refused_at_load_naming_the_file_and_the_tensor(tiny_pairs, tmp_path):
    state = torch.load(tiny_pairs_checkpoint(tiny_pairs, tmp_path), weights_only=False)
    state["model"]["encoder.conv1.0.weight"].fill_(1e30)  # finite: it loaded, and step 1 blamed the learning rate
    torch.save(state, tmp_path / "huge.pt")
    with pytest.raises(ValueError) as e:
        train(tiny(tiny_pairs, tmp_path / "run", steps=2, init_from=str(tmp_path / "huge.pt")))
    assert str(e.value) == (f"{tmp_path / 'huge.pt'}: not a usable checkpoint: its 'encoder.conv1.0.weight' reaches "
                            "1e+30 (past 1000, a weight's bound)")
    assert not (tmp_path / "run/checkpoints").exists()


def tiny_pairs_checkpoint(tiny_pairs, tmp_path):
    """checkpoints/last.pt of a one-step tiny run in ``tmp_path``/first."""
    train(tiny(tiny_pairs, tmp_path / "first", steps=1))
    return tmp_path / "first/checkpoints/last.pt"


def test_codes_seeded_from_a_fixed_encoders_huge_features_blame_its_statistics_not_the_learning_rate(tiny_pairs,
                                                                                                    tmp_path):
    from nrc_model.train import NonFiniteLoss

    # an encoder whose BatchNorm statistics do not fit the images (variances of 1e-3, a
    # thousandth of the data's): held fixed in eval mode, it multiplies its features ~30x a layer
    state = torch.load(tiny_pairs_checkpoint(tiny_pairs, tmp_path), weights_only=False)
    for name, value in state["model"].items():
        if name.endswith("running_var"):
            value.fill_(1e-3)
    torch.save(state, tmp_path / "misfit.pt")
    with pytest.raises(NonFiniteLoss) as e:
        train(tiny(tiny_pairs, tmp_path / "run", steps=3, freeze_encoder_steps=3,
                   init_from=str(tmp_path / "misfit.pt")))
    message = str(e.value)
    assert re.fullmatch(r"step 1: codebook\.codes reaches [\d.e+]+ \(past 1000, a weight's bound\), from the encoder's "
                        r"features, which reach [\d.e+]+ on this batch: held fixed in eval mode "
                        r"\(`freeze_encoder_steps`\), the encoder normalises with BatchNorm statistics that do not fit "
                        r"these images \(a random encoder's, or one trained on other images: see `init_from`\); "
                        r"stopped \(no checkpoint written\)", message), message
    assert not (tmp_path / "run/checkpoints").exists()


def test_a_nan_loss_from_a_batch_that_is_not_finite_names_its_pairs_not_the_learning_rate(tiny_pairs, tmp_path,
                                                                                         monkeypatch):
    import nrc_model.train as t
    from nrc_model.train import NonFiniteLoss

    moved, spoiled_pairs = t.batch_to, []

    def spoiled(batch, device):  # a pose of 1e300 in a pair record loads as inf (issue 27, 4)
        batch = moved(batch, device)
        batch["src_cam2world"][1, 0, 3] = float("inf")
        spoiled_pairs.append(f"{batch['__key__'][1]} ({batch['__url__'][1]})")
        return batch

    monkeypatch.setattr(t, "batch_to", spoiled)
    with pytest.raises(NonFiniteLoss) as e:
        train(tiny(tiny_pairs, tmp_path / "run", steps=2))
    assert str(e.value) == (f"step 1: the loss is nan, from a batch that is not finite: src_cam2world of pair "
                            f"{spoiled_pairs[0]} holds NaN or infinite values; stopped (no checkpoint written)")
    assert spoiled_pairs[0].startswith("p") and str(tiny_pairs) in spoiled_pairs[0]


def _rank_with_a_nan_loss(rank, world, port, cfg, out):
    """A rank of a 2-rank run whose rank 1 sees a NaN loss at step 2 (its gradients finite: the
    other rank's weights stay fine, so only agreeing tells it to stop); each writes how it ended."""
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "MASTER_ADDR": "127.0.0.1",
                       "MASTER_PORT": str(port), "LOCAL_RANK": str(rank)})
    import nrc_model.train as t

    forward, calls = NRC.forward, [0]

    def spoiled(self, batch, **options):
        result = forward(self, batch, **options)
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


def test_a_model_too_large_to_build_is_one_line_and_leaves_no_run(tiny_pairs, tmp_path):
    from nrc_model.train import build_model

    cfg = tiny(tiny_pairs, tmp_path / "run", steps=1, model={"codebook": {"max_codes": 10**20}})  # past an int64
    with pytest.raises(ValueError) as e:
        build_model(cfg)  # where the estimate lets a model through that torch cannot build
    assert str(e.value).startswith("model config: no model of these sizes can be built here (")
    assert "\n" not in str(e.value)
    assert "Exception raised from" not in str(e.value)
    with pytest.raises(ValueError) as e:
        train(cfg)  # the memory estimate refuses it first, before anything is allocated
    assert str(e.value).startswith("a training step needs about ") and "\n" not in str(e.value)
    assert str(e.value).endswith("the weights with their gradients and Adam's moments: 1.02e+23 B)")
    assert not (tmp_path / "run/checkpoints").exists()


# --- the data stream: a resumed run sees the batches the uninterrupted one would -------------

def keys_per_step(monkeypatch) -> list:
    """The pair keys of each step's batch, as train hands them to the device (filled as it runs)."""
    import nrc_model.train as t

    seen, to_device = [], t.batch_to
    monkeypatch.setattr(t, "batch_to", lambda batch, device: seen.append(list(batch["__key__"])) or
                        to_device(batch, device))
    return seen


def weights(run) -> dict:
    return load_checkpoint(run / "checkpoints/last.pt")["model"]


def losses(run) -> list:
    return [(r["step"], r["loss"], r["psnr"], r["score"]) for r in rows(run)]


def test_a_run_stopped_and_resumed_sees_the_same_batches_and_ends_bit_identical(tiny_pairs, tmp_path, monkeypatch):
    # Issue 28: a resume set the epoch to its step ("a resumed run draws fresh data"). 30 train
    # pairs in batches of 4: 7 steps an epoch, so the runs cross epochs, and the stop falls mid-epoch.
    seen = keys_per_step(monkeypatch)
    train(tiny(tiny_pairs, tmp_path / "whole", steps=12, batch_size=4, checkpoint_every=4))
    whole = seen[:]
    seen.clear()
    train(tiny(tiny_pairs, tmp_path / "cut", steps=5, batch_size=4, checkpoint_every=4))
    stream = load_checkpoint(tmp_path / "cut/checkpoints/last.pt")["stream"]
    assert (stream["epoch"], stream["batches"], stream["global_batch"], stream["pairs"]) == (0, 5, 4, 30)
    train(tiny(tiny_pairs, tmp_path / "cut", steps=12, batch_size=4, checkpoint_every=4, workers=2), resume=True)
    assert seen == whole and len(whole) == 12
    assert len({k for batch in whole[:7] for k in batch}) == 28  # epoch 0: every pair once (2 dropped)
    a, b = weights(tmp_path / "whole"), weights(tmp_path / "cut")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # bit-identical, other workers too
    assert losses(tmp_path / "whole") == losses(tmp_path / "cut")


KEYS_LOGGED = """
import json, sys
import nrc_model.train as t
to_device = t.batch_to
def logged(batch, device):
    with open(sys.argv[1], "a") as f:
        f.write(json.dumps(batch["__key__"]) + "\\n")
    return to_device(batch, device)
t.batch_to = logged
from cli.model import main
main(sys.argv[2:], prog_name="nrc-model")
"""


def test_a_run_killed_after_a_checkpoint_resumes_to_the_same_batches_and_weights(tiny_pairs, tmp_path, monkeypatch):
    import subprocess
    import sys

    from conftest import ROOT

    seen = keys_per_step(monkeypatch)
    train(tiny(tiny_pairs, tmp_path / "whole", steps=10, batch_size=4, checkpoint_every=3))
    run, log = tmp_path / "killed", tmp_path / "keys.jsonl"
    args = ["train", "--shards", str(tiny_pairs), "--out", str(run), "--workers", "0", "--seed", "1",
            "--batch-size", "4", "--checkpoint-every", "3", "--no-progress"]
    killed = subprocess.Popen([sys.executable, "-c", KEYS_LOGGED, str(log), *args, "--steps", "100000"],
                              env={**os.environ, "PYTHONPATH": str(ROOT)}, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 600  # against a hang only
        while time.time() < deadline and killed.poll() is None and not (
                (run / "checkpoints/step-0000003.pt").exists() and len(log.read_text().splitlines()) >= 5):
            time.sleep(0.05)
    finally:
        killed.kill()  # kill -9, some steps past its last checkpoint
        killed.wait()
    assert (run / "checkpoints/step-0000003.pt").exists(), killed.stderr.read()
    at = load_checkpoint(run / "checkpoints/last.pt")["step"]
    before = [json.loads(line) for line in log.read_text().splitlines()][:at]
    log.unlink()
    resumed = subprocess.run([sys.executable, "-c", KEYS_LOGGED, str(log), *args, "--steps", "10", "--resume"],
                             env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    assert before + [json.loads(line) for line in log.read_text().splitlines()] == seen
    a, b = weights(tmp_path / "whole"), weights(run)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert losses(tmp_path / "whole") == losses(run)


def test_a_run_on_two_ranks_resumes_on_one_with_the_same_global_batches(tiny_pairs, tmp_path, monkeypatch):
    seen = keys_per_step(monkeypatch)
    train(tiny(tiny_pairs, tmp_path / "one", steps=6, batch_size=8))  # a global batch of 8 on one rank
    reference = seen[:]
    two_ranks(tiny(tiny_pairs, tmp_path / "run", steps=3, batch_size=4), tmp_path)  # 4 per rank x 2
    per_rank = [json.loads((tmp_path / f"rank{r}.json").read_text())["keys"] for r in range(2)]
    assert [a + b for a, b in zip(*per_rank)] == reference[:3]  # each rank its slice of the global batch
    seen.clear()
    notes = []
    train(tiny(tiny_pairs, tmp_path / "run", steps=6), resume=True, note=notes.append)  # on one rank now
    assert seen == reference[3:]
    assert "1 rank(s): a batch of 8 pairs per rank, the run's global batch of 8" in notes
    with pytest.raises(ConfigError, match="resume with --batch-size 8"):
        train(tiny(tiny_pairs, tmp_path / "run", steps=9, batch_size=3), resume=True)


def test_a_checkpoint_without_a_stream_resumes_in_a_new_order_and_says_so(tiny_pairs, tmp_path):
    train(tiny(tiny_pairs, tmp_path / "old", steps=2))
    path = tmp_path / "old/checkpoints/last.pt"
    state = torch.load(path, weights_only=False)
    del state["stream"]  # as older code saved it
    torch.save(state, path)
    notes = []
    train(tiny(tiny_pairs, tmp_path / "old", steps=3), resume=True, note=notes.append)
    assert [n for n in notes if "holds no loader state" in n] == [
        f"{path}: holds no loader state (saved before it was kept): its data goes on in a new order, not the "
        "batches an uninterrupted run would have seen"]
    assert load_checkpoint(path)["stream"]["epoch"] == 2  # the epoch set to the step, as such runs did


def _rank_interrupted_at_step_2(rank, world, port, cfg, out):
    import signal

    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "MASTER_ADDR": "127.0.0.1",
                       "MASTER_PORT": str(port), "LOCAL_RANK": str(rank)})
    import nrc_model.train as t

    row_of = t.metrics_row

    def ctrl_c_on_rank_1(run, step, *args, **kwargs):
        if rank == 1 and step == 2:
            signal.raise_signal(signal.SIGINT)  # as Ctrl-C reaching one rank first
        return row_of(run, step, *args, **kwargs)

    t.metrics_row = ctrl_c_on_rank_1
    try:
        t.train(cfg)
        ended = "finished"
    except KeyboardInterrupt:
        ended = "interrupted"
    with open(os.path.join(out, f"rank{rank}.json"), "w") as f:
        json.dump({"ended": ended}, f)


def test_ctrl_c_on_one_rank_stops_every_rank_at_one_step_saving_every_ranks_generators(tiny_pairs, tmp_path):
    # Issue 28: on Ctrl-C only rank 0's generators were saved (a resume reseeded the others).
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = tiny(tiny_pairs, tmp_path / "run", steps=50, batch_size=2)
    torch_mp.spawn(_rank_interrupted_at_step_2, args=(2, port, cfg, str(tmp_path)), nprocs=2, join=True)
    assert [json.loads((tmp_path / f"rank{r}.json").read_text())["ended"] for r in range(2)] == ["interrupted"] * 2
    state = load_checkpoint(tmp_path / "run/checkpoints/last.pt")
    assert state["step"] == 3 and len(state["rng"]) == 2  # the step after, which the ranks agreed on
    assert not torch.equal(state["rng"][0]["torch"], state["rng"][1]["torch"])
    assert state["stream"]["batches"] == 3 and state["stream"]["global_batch"] == 4
