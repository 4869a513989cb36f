"""nrc-model train: the loss falls, checkpoints round-trip, resume continues, DDP syncs."""

import io
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as torch_mp
from click.testing import CliRunner

from cli.model import main
from nrc_model.checkpoint import load_checkpoint
from nrc_model.configs import ModelConfig, TrainConfig, resolve_config
from nrc_model.model import NRC
from nrc_model.train import train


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
    train(tiny(tiny_pairs, tmp_path / "b", steps=1, lr=1e-30, init_from=str(tmp_path / "a/checkpoints/last.pt")))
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


# --- failures: one line, nothing half-made left, no hang --------------------------------------

ROOT = Path(__file__).resolve().parents[1]


def train_process(*args, **popen):
    """``nrc-model train ARGS`` in its own process (a hang fails the test through a timeout)."""
    cmd = [sys.executable, "-c", "from cli.model import main; main(prog_name='nrc-model')", "train", *map(str, args)]
    return subprocess.Popen(cmd, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **popen)


def finish(proc, timeout=180):
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise AssertionError(f"nrc-model train still running after {timeout} s") from None
    return proc.returncode, out, err


def one_line_error(err: str, *words, warned: bool = False) -> bool:
    """``err`` is one error line holding ``words`` (after warnings about damaged shards, if
    ``warned``), no traceback."""
    lines = err.strip().splitlines()
    if warned:
        assert "Traceback" not in err and all("UserWarning" in w for w in lines[:-1:2]), err
        lines = lines[-1:]
    return len(lines) == 1 and lines[0].startswith("nrc-model train: error:") and all(w in lines[0] for w in words)


def copy_pairs(tiny_pairs, root, edit):
    """A copy of the tiny pair dataset whose train shards' tar bytes went through ``edit``
    (the manifest left as it was)."""
    shutil.copytree(tiny_pairs, root)
    for tar in sorted((root / "train").glob("*.tar")):
        tar.write_bytes(edit(tar.read_bytes()))
    return root


def edit_members(data: bytes, edit) -> bytes:
    """The tar with each member's bytes through ``edit(field, bytes)``; None drops the member."""
    from nrc_data.contract.tar import TarShardWriter, iter_samples_in

    out = io.BytesIO()
    writer = TarShardWriter(out)
    for key, members in iter_samples_in(data):
        for field, offset, size in members:
            member = edit(field, data[offset:offset + size])
            if member is not None:
                writer.add(f"{key}.{field}", member)
    writer.close()
    return out.getvalue()


def without_json(data: bytes) -> bytes:
    """The tar with its samples' json members dropped."""
    return edit_members(data, lambda field, member: None if field == "json" else member)


def every_target_cut(data: bytes) -> bytes:
    """The tar, intact, with every sample's target JPEG cut short: no sample decodes."""
    return edit_members(data, lambda field, member: member[:100] if field == "tgt.jpg" else member)


def test_no_train_shard_with_a_sample_is_one_line_and_no_hang(tiny_pairs, tmp_path):
    from nrc_data.contract.tar import TarShardWriter

    with open(tmp_path / "empty.tar", "wb") as f:
        TarShardWriter(f).close()
    (tmp_path / "zero.tar").write_bytes(b"")
    damaged = copy_pairs(tiny_pairs, tmp_path / "damaged", lambda data: b"\x01" + data[1:])  # each first header
    corrupt = copy_pairs(tiny_pairs, tmp_path / "corrupt", every_target_cut)  # tars intact, no sample decodes
    cases = [(tmp_path / "empty.tar", "hold no pairs"), (tmp_path / "zero.tar", "hold no pairs"),
             (damaged, "no sample in any of the 3 shards"),  # the manifest's counts say 10 each
             (corrupt, "no sample in any of the 3 shards decodes")]
    for shards, says in cases:
        code, _, err = finish(train_process("--shards", shards, "--out", tmp_path / "run", "--steps", 2, "--no-progress"))
        assert code == 2 and one_line_error(err, says, warned=shards in (damaged, corrupt)), (shards, err)
        assert not (tmp_path / "run/config.json").exists()


@pytest.mark.parametrize("workers", [0, 2])
def test_an_error_in_the_loader_is_one_line_with_workers_too_and_leaves_no_config(tiny_pairs, tmp_path, workers):
    shards = copy_pairs(tiny_pairs, tmp_path / "nojson", without_json)
    run = tmp_path / "run"
    code, _, err = finish(train_process("--shards", shards, "--out", run, "--workers", workers, "--no-progress"))
    assert code == 2 and one_line_error(err, "lacks its json field"), err
    assert not (run / "config.json").exists()  # a run that never took a step leaves none
    # More rays than a 48 x 48 image has pixels: refused once the images are seen, not capped.
    code, _, err = finish(train_process("--shards", tiny_pairs, "--out", run, "--workers", workers, "--rays", 100000000,
                                        "--no-progress"))
    assert code == 2 and one_line_error(err, "100000000 rays", "2304 pixels"), err
    assert not (run / "config.json").exists()


def test_a_second_run_on_the_same_out_is_refused_and_a_killed_one_resumes_at_once(tiny_pairs, tmp_path):
    run = tmp_path / "run"
    first = train_process("--shards", tiny_pairs, "--out", run, "--steps", 100000, "--checkpoint-every", 2,
                          "--workers", 0, "--no-progress")
    try:
        deadline = time.time() + 120
        while not (run / "checkpoints/last.pt").exists() and time.time() < deadline and first.poll() is None:
            time.sleep(0.05)
        assert (run / "checkpoints/last.pt").exists(), first.stderr.read() if first.poll() is not None else "no checkpoint"
        second = run_cli("train", "--shards", tiny_pairs, "--out", run, "--steps", 3, "--workers", 0, "--no-progress",
                         "--resume")
        assert second.exit_code == 2 and str(run) in second.output and "in use by another run" in second.output
        assert len(second.output.strip().splitlines()) == 1
    finally:
        first.kill()
        first.wait()
    step = load_checkpoint(run / "checkpoints/last.pt")["step"]
    resumed = run_cli("train", "--shards", tiny_pairs, "--out", run, "--steps", step + 2, "--workers", 0,
                      "--no-progress", "--resume")
    assert resumed.exit_code == 0, resumed.output
    assert load_checkpoint(run / "checkpoints/last.pt")["step"] == step + 2


def test_a_checkpoint_without_its_model_is_one_line_naming_the_file(tiny_pairs, tmp_path):
    torch.save({"version": 1, "step": 3, "optimizer": {}}, tmp_path / "bad.pt")
    result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "r", "--steps", 1, "--workers", 0,
                     "--no-progress", "--init-from", tmp_path / "bad.pt")
    assert result.exit_code == 2 and str(tmp_path / "bad.pt") in result.output and "model" in result.output
    assert len(result.output.strip().splitlines()) == 1, result.output


@pytest.mark.parametrize("spoil, says", [
    (lambda s: s["model"].pop("encoder.conv1.0.weight"), "does not fit its model config"),  # older code's weights
    (lambda s: s["model_config"]["codebook"].update(max_codes=7), "does not fit its model config"),
    (lambda s: s.update(model_config=5), "model_config"),
    (lambda s: s.update(train_config=5), "train_config"),
    (lambda s: s.update(step="3"), "step"),
    (lambda s: s["optimizer"]["param_groups"].clear(), "optimizer"),
    (lambda s: s.update(rng=[{"torch": torch.zeros(3)}]), "rng"),
])
def test_resuming_a_checkpoint_that_does_not_fit_is_one_line_naming_it(tiny_checkpoint, tiny_pairs, tmp_path, spoil,
                                                                       says):
    state = torch.load(tiny_checkpoint, weights_only=False)
    spoil(state)
    last = tmp_path / "run/checkpoints/last.pt"
    last.parent.mkdir(parents=True)
    torch.save(state, last)
    result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "run", "--steps", 9, "--resume",
                     "--workers", 0, "--no-progress")
    assert result.exit_code == 2 and str(last) in result.output and says in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1, result.output


# --- learning rates, non-finite losses ---------------------------------------------------------

def test_resume_applies_the_lr_given_and_keeps_the_runs_otherwise(tiny_pairs, tmp_path):
    run = tmp_path / "run"
    args = ["train", "--shards", tiny_pairs, "--out", run, "--workers", 0, "--no-progress"]
    assert run_cli(*args, "--steps", 2, "--lr", 2e-3).exit_code == 0

    def used():
        """(the model's lr, the score's, config.json's lr)"""
        state = load_checkpoint(run / "checkpoints/last.pt")
        model, score = (group["lr"] for group in state["optimizer"]["param_groups"])
        return model, score, json.loads((run / "config.json").read_text())["train"]["lr"]

    assert used() == (2e-3, 0.02, 2e-3)  # s at its own rate (codebook.score_lr)
    assert run_cli(*args, "--steps", 4, "--resume").exit_code == 0
    assert used() == (2e-3, 0.02, 2e-3)  # not the preset's 1e-3: the run's own
    assert run_cli(*args, "--steps", 6, "--resume", "--lr", 5e-4).exit_code == 0
    assert used() == (5e-4, 0.02, 5e-4)
    result = run_cli(*args, "--steps", 8, "--resume", "--preset", "paper")
    assert result.exit_code == 0, result.output
    assert used() == (1e-4, 0.02, 1e-4)  # the paper preset's


def test_a_bad_lr_is_refused_and_a_diverging_run_stops_keeping_its_good_checkpoint(tiny_pairs, tmp_path):
    args = ["train", "--shards", tiny_pairs, "--out", tmp_path / "run", "--workers", 0, "--no-progress"]
    for lr in ["inf", "nan", "0", "-1e-3", "1e300"]:  # 1e300: past float32, Adam's step overflowed (a traceback)
        result = run_cli(*args, "--steps", 2, "--lr", lr)
        assert result.exit_code == 2 and "--lr must be a positive finite number" in result.output, (lr, result.output)
    for seed in ["-1", str(2**31)]:  # numpy, torch and OpenCV (segment's k-means) messages named no option
        result = run_cli(*args, "--steps", 2, "--seed", seed)
        assert result.exit_code == 2 and "--seed must be in 0..2147483647" in result.output, (seed, result.output)
    assert run_cli(*args, "--steps", 2).exit_code == 0
    good = load_checkpoint(tmp_path / "run/checkpoints/last.pt")
    result = run_cli(*args, "--steps", 40, "--resume", "--lr", 1e10, "--checkpoint-every", 1)
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1 and re.search(r"error: step \d+: the (loss is nan|loss is inf|weights)", lines[0]), result.output
    last = load_checkpoint(tmp_path / "run/checkpoints/last.pt")
    assert last["step"] >= good["step"] and f"kept at step {last['step']}" in lines[0]
    assert all(torch.isfinite(v).all() for v in last["model"].values() if v.is_floating_point())
    assert all(r["loss"] == r["loss"] for r in rows(tmp_path / "run"))  # no NaN row logged


# --- random generators ---------------------------------------------------------------------------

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


# --- progress in a log ---------------------------------------------------------------------------

def test_progress_into_a_log_is_a_bounded_number_of_short_lines(tiny_pairs, tmp_path):
    # CliRunner's stderr is no terminal, as a log file is not (see test_progress.py for the bound).
    result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "r", "--steps", 6, "--workers", 0)
    assert result.exit_code == 0, result.output
    lines = result.stderr.split("\n")
    assert "\r" not in result.stderr and max(map(len, lines)) < 120, result.stderr[:500]
    progress = [line for line in lines if line.startswith("train: ")]
    assert len(progress) == 6 and progress[-1].startswith("train: 6/6 steps (100%)") and "loss" in progress[-1]
