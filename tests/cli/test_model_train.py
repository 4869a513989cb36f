"""nrc-model train: the command trains, and bad input is one line, leaves nothing half-made and
never hangs; learning rates on resume; progress in a log."""

import hashlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from servers import quick_retries, served  # noqa: F401: fixtures

from cli.model import main
from nrc_model.checkpoint import load_checkpoint


def rows(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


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
    for extra, message in [(["--samples", 0], "render.coarse must be at least 1, got 0"),
                           (["--fine-samples", -1], "render.fine must be at least 0, got -1"),
                           (["--workers", -1], "--workers")]:
        result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "z", "--no-progress", *extra)
        assert result.exit_code == 2 and message in result.output, (extra, result.output)
    for text, message in [("[1]", "JSON object"), ('{"steps": "x"}', "steps must be int"), ("{", "not a readable JSON"),
                          ("[" * 100_000 + "]" * 100_000, "not a readable JSON file (nested too deeply)"),  # a traceback
                          ('{"steps": ' + "9" * 5000 + "}", "bad.json: not a readable JSON file (Exceeds")]:  # no file
        (tmp_path / "bad.json").write_text(text)
        result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "z", "--config", tmp_path / "bad.json")
        assert result.exit_code == 2 and message in result.output, (text, result.output)
    (tmp_path / "cfg.json").write_text('{"stepz": 3}')
    result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "y", "--config", tmp_path / "cfg.json")
    assert result.exit_code == 2 and "unknown keys ['stepz']" in result.output
    result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "r", "--steps", 3, "--no-progress")
    assert result.exit_code == 2 and "--resume" in result.output


def test_ctrl_c_says_whether_a_checkpoint_was_saved(tiny_pairs, tmp_path, monkeypatch):
    import nrc_model.train

    def interrupted(cfg, **_):
        raise KeyboardInterrupt  # as train does after saving last.pt, or before a step was done

    result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "r", "--steps", 1, "--workers", 0,
                     "--no-progress")
    assert result.exit_code == 0, result.output
    monkeypatch.setattr(nrc_model.train, "train", interrupted)
    for out, flags, kept in [
        (tmp_path / "new", (), "nothing saved (no step was done): run the same command again, without --resume"),
        (tmp_path / "r", ("--resume", "--steps", 5), "checkpoints/last.pt saved, --resume continues")]:
        result = CliRunner().invoke(main, ["train", "--shards", str(tiny_pairs), "--out", str(out), "--workers", "0",
                                           "--no-progress", *map(str, flags)], prog_name="nrc-model")
        assert result.exit_code == 130 and result.output.strip() == f"nrc-model train: interrupted; {kept}", result.output


# --- failures: one line, nothing half-made left, no hang --------------------------------------

ROOT = Path(__file__).resolve().parents[2]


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


def every_target_zeroed(data: bytes) -> bytes:
    """The tar, its every sample's target JPEG zeroed but for its first bytes, in place: no
    sample decodes, and the index's offsets still hold."""
    from nrc_data.contract.tar import iter_samples_in

    out = bytearray(data)
    for _, members in iter_samples_in(data):
        for field, offset, size in members:
            if field == "tgt.jpg":
                out[offset + 40:offset + size] = bytes(size - 40)
    return bytes(out)


def test_no_train_shard_with_a_sample_is_one_line_and_no_hang(tiny_pairs, tmp_path):
    from nrc_data.contract.tar import TarShardWriter

    with open(tmp_path / "empty.tar", "wb") as f:
        TarShardWriter(f).close()
    (tmp_path / "zero.tar").write_bytes(b"")
    damaged = copy_pairs(tiny_pairs, tmp_path / "damaged", lambda data: b"\x01" + data[1:])  # each first header
    corrupt = copy_pairs(tiny_pairs, tmp_path / "corrupt", every_target_cut)  # tars intact, no sample decodes
    zeroed = copy_pairs(tiny_pairs, tmp_path / "zeroed", every_target_zeroed)  # the same, at the same offsets
    # (exact: the first pair, which train reads to size a step)
    exact_cut = "global batch 0: none of its 1 pair(s) decodes (each skipped, see the warnings)"
    cases = [(tmp_path / "empty.tar", "exact", "hold no pairs"), (tmp_path / "zero.tar", "exact", "hold no pairs"),
             (damaged, "resample", "no sample in any of the 3 shards"),  # the manifest's counts say 10 each
             (corrupt, "resample", "no sample in any of the 3 shards decodes"), (zeroed, "exact", exact_cut)]
    for shards, sampling, says in cases:
        code, _, err = finish(train_process("--shards", shards, "--out", tmp_path / "run", "--steps", 2,
                                            "--sampling", sampling, "--no-progress"))
        assert code == 2 and one_line_error(err, says, warned=shards in (damaged, corrupt, zeroed)), (shards, err)
        assert not (tmp_path / "run/config.json").exists()
    # Exact epochs read pairs by the index's offsets: damaged headers, the pairs' bytes intact, do not stop them.
    code, _, err = finish(train_process("--shards", damaged, "--out", tmp_path / "run", "--steps", 2, "--no-progress"))
    assert code == 0, err


@pytest.mark.parametrize("workers", [0, 2])
def test_an_error_in_the_loader_is_one_line_with_workers_too_and_leaves_no_config(tiny_pairs, tmp_path, workers):
    shards = copy_pairs(tiny_pairs, tmp_path / "nojson", without_json)
    run = tmp_path / "run"
    code, _, err = finish(train_process("--shards", shards, "--out", run, "--workers", workers, "--sampling", "resample",
                                        "--no-progress"))
    # Samples lacking their json are corrupt, skipped (issue 27, item 12): none decodes.
    assert code == 2 and one_line_error(err, "no sample in any of the 3 shards decodes", warned=True), err
    # Exact epochs read by the index's offsets, which no longer hold in shards written anew: said before any reading.
    code, _, err = finish(train_process("--shards", shards, "--out", run, "--workers", workers, "--no-progress"))
    assert code == 2 and one_line_error(err, "bytes, but", "it was written anew"), err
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
        deadline = time.time() + 600  # against a hang only: a busy machine takes its time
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
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1, result.output
    assert result.output.strip().endswith(f"{tmp_path / 'bad.pt'}: not a complete nrc checkpoint (no model, "
                                          "model_config, train_config)")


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
    assert result.exit_code == 2 and len(lines) == 1 and \
        re.search(r"error: step \d+: (the loss is (nan|inf)|[\w.]+ (reaches|holds))", lines[0]), result.output
    last = load_checkpoint(tmp_path / "run/checkpoints/last.pt")
    assert last["step"] >= good["step"] and f"kept at step {last['step']}" in lines[0]
    assert all(torch.isfinite(v).all() for v in last["model"].values() if v.is_floating_point())
    assert all(r["loss"] == r["loss"] for r in rows(tmp_path / "run"))  # no NaN row logged


@pytest.mark.parametrize("model", [{"codebook": {"score_weight": float("nan")}}, {"codebook": {"init_score": float("nan")}},
                                   {"variation": {"eps": float("inf")}}, {"render": {"near": float("nan")}}])
def test_a_number_that_is_not_finite_in_a_config_file_is_refused_before_anything_runs(tiny_pairs, tmp_path, model):
    (tmp_path / "c.json").write_text(json.dumps({"model": model}))  # JSON's NaN and Infinity, as Python writes them
    result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "run", "--config", tmp_path / "c.json",
                     "--workers", 0, "--no-progress")  # was: stopped at step 1, "the loss is nan"
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1 and ("nan" in lines[0] or "inf" in lines[0]), result.output
    (section, values), = model.items()
    assert f"{section}." in lines[0] or f"{section}:" in lines[0]
    assert not (tmp_path / "run").exists()


def test_a_config_files_values_are_checked_and_named_with_the_file_even_where_options_override_them(tiny_pairs,
                                                                                                     tmp_path):
    config = tmp_path / "c.json"
    for values, option, line in [
        ({"steps": float("nan")}, ["--steps", 1], "steps must be int, got nan"),  # --steps would have hidden it
        ({"checkpoint_every": 0}, [], "checkpoint_every must be at least 1, got 0"),  # not "--checkpoint-every"
        ({"lr": -1.0}, ["--lr", 0.1], "lr must be a positive finite number"),
        ({"model": {"codebook": {"seed_from": "x"}}}, [], "model config: codebook.seed_from must be 'normal' or"),
    ]:
        config.write_text(json.dumps(values))
        result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "run", "--config", config, *option,
                         "--workers", 0, "--no-progress")
        assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1, result.output
        assert f"train: error: {config}: {line}" in result.output, result.output
    assert not (tmp_path / "run").exists()


def test_a_resume_says_it_ignores_the_model_section_of_its_config(tiny_pairs, tmp_path):
    assert run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "r", "--steps", 1, "--workers", 0,
                   "--no-progress").exit_code == 0
    (tmp_path / "c.json").write_text(json.dumps({"model": {"encoder": {"width": 4}}}))
    result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "r", "--steps", 2, "--resume", "--config",
                     tmp_path / "c.json", "--no-variation", "--workers", 0, "--no-progress")
    assert result.exit_code == 0, result.output
    assert ("nrc-model train: note: --resume takes the model from the checkpoint and ignores the model flags and "
            "--config's model section") in result.output
    assert load_checkpoint(tmp_path / "r/checkpoints/last.pt")["model_config"]["encoder"]["width"] == 8  # as it was


def test_a_resume_records_the_model_that_runs_not_the_model_flags_it_ignores(tiny_pairs, tmp_path):
    from nrc_model.configs import TrainConfig, model_config

    args = ["train", "--shards", tiny_pairs, "--out", tmp_path / "r", "--workers", 0, "--no-progress"]
    assert run_cli(*args, "--steps", 1, "--input-norm", "imagenet").exit_code == 0
    # issue 27, 5: config.json said symmetric. (Another preset's batch would make another global
    # batch, which the run's stream cannot go on with: the run's is kept.)
    for steps, more in [(2, []), (3, ["--preset", "small", "--batch-size", 4])]:
        result = run_cli(*args, "--steps", steps, "--resume", "--input-norm", "symmetric", "--fixed-codes", 5, *more)
        assert result.exit_code == 0, result.output
        assert "ignores the model flags" in result.output
        recorded = json.loads((tmp_path / "r/config.json").read_text())
        running = load_checkpoint(tmp_path / "r/checkpoints/last.pt")["model_config"]
        assert recorded["train"]["model"]["encoder"] == {"input_norm": "imagenet"}
        assert model_config(TrainConfig(**recorded["train"])).to_dict() == running
        assert json.loads(json.dumps(running)) == recorded["model"]
        assert running["encoder"]["input_norm"] == "imagenet" and running["codebook"]["learned_size"] is True


def test_a_step_too_large_for_memory_is_one_line_with_the_estimate_before_anything_is_allocated(tiny_pairs, tmp_path):
    args = ["train", "--shards", tiny_pairs, "--out", tmp_path / "r", "--steps", 1, "--workers", 0, "--no-progress"]
    # issue 27, 7: killed by the OOM killer at 24 GB, or a traceback from an allocation
    for flags, terms in [(["--samples", 100_000_000], "--batch-size 4 x --rays 128 x 100000000 samples a ray"),
                         (["--fine-samples", 2_000_000_000], "x 16 coarse + 2000000000 fine samples a ray"),
                         (["--batch-size", 2_000_000_000], "--batch-size 2000000000 x --rays 128")]:
        result = run_cli(*args, *flags)
        lines = result.output.strip().splitlines()
        assert result.exit_code == 2 and len(lines) == 1, result.output
        assert re.match(r"main train: error: a training step needs about [\d.e+]+ [kMGTPE]?B, more than this "
                        r"machine's [\d.]+ GB of memory \(", lines[0]) and terms in lines[0], lines[0]
        assert not (tmp_path / "r/checkpoints").exists()
    for flags in (["--batch-size", 99999999999999999999], ["--batch-size", 10**400]):  # past 64 bits, past a float
        result = run_cli(*args, *flags)
        assert result.exit_code == 2 and result.output.strip().splitlines() == [
            f"main train: error: --batch-size must be at most 2147483647, got {flags[1]}"], result.output


# --- progress in a log ---------------------------------------------------------------------------


def test_progress_into_a_log_is_a_bounded_number_of_short_lines(tiny_pairs, tmp_path):
    # CliRunner's stderr is no terminal, as a log file is not (see test_progress.py for the bound).
    result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "r", "--steps", 6, "--workers", 0)
    assert result.exit_code == 0, result.output
    lines = result.stderr.split("\n")
    assert "\r" not in result.stderr and max(map(len, lines)) < 120, result.stderr[:500]
    progress = [line for line in lines if line.startswith("train: ")]
    assert len(progress) == 6 and progress[-1].startswith("train: 6/6 steps (100%)") and "loss" in progress[-1]


# --- starting from pretrained weights -----------------------------------------------------------

def paper_args(tiny_pairs, tmp_path, out, *extra):
    """train on the paper preset's encoder (a ResNet34's) with a small decoder, for a step or two on the CPU."""
    small = tmp_path / "small.json"
    small.write_text(json.dumps({"model": {"decoder": {"hidden": 32, "blocks": 1}, "variation": {"hidden": 32}}}))
    return ["train", "--shards", tiny_pairs, "--out", tmp_path / out, "--preset", "paper", "--steps", 2,
            "--batch-size", 1, "--rays", 8, "--samples", 4, "--fine-samples", 0, "--workers", 0, "--no-progress",
            "--config", small, *extra]


def test_train_starts_from_a_resnet34_with_imagenet_inputs_and_a_frozen_encoder(tiny_pairs, tmp_path):
    from conftest import resnet34_state_dict

    weights = tmp_path / "resnet34.pth"
    torch.save(resnet34_state_dict(), weights)
    result = run_cli(*paper_args(tiny_pairs, tmp_path, "run", "--init-from", weights, "--input-norm", "imagenet",
                                 "--freeze-encoder-steps", 1))
    assert result.exit_code == 0, result.output
    assert result.stderr.strip().splitlines() == [
        f"nrc-model train: {weights}: loaded 174 tensors of a ResNet34 (torchvision's layout) into the encoder's "
        "conv1 and layer1-3; ignored layer4, fc"]
    config = json.loads((tmp_path / "run/config.json").read_text())
    assert config["model"]["encoder"] == {"width": 64, "blocks": [3, 4, 6], "input_norm": "imagenet"}
    assert config["train"]["init_from"] == str(weights) and config["train"]["freeze_encoder_steps"] == 1
    assert config["train"]["init_sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()
    result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "run", "--resume", "--steps", 3,
                     "--workers", 0, "--no-progress", "--init-from", tmp_path / "other.pth")
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1 and lines[0].endswith(
        f"train: error: --init-from cannot change on a resume (nothing is loaded again: the checkpoint's "
        f"weights go on): {tmp_path / 'run'} was started from {weights}, not from {tmp_path / 'other.pth'}")


def test_weights_that_do_not_fit_are_refused_in_one_line_naming_the_file(tiny_pairs, tmp_path):
    from conftest import resnet34_state_dict

    torch.save(resnet34_state_dict(), tmp_path / "resnet34.pth")
    torch.save(resnet34_state_dict(width=32), tmp_path / "narrow.pth")
    torch.save([1, 2, 3], tmp_path / "list.pth")
    tiny = ["train", "--shards", tiny_pairs, "--out", tmp_path / "tiny", "--steps", 1, "--workers", 0, "--no-progress"]
    cases = [
        (tiny + ["--init-from", tmp_path / "resnet34.pth"],
         f"{tmp_path / 'resnet34.pth'}: a ResNet34's weights fit only an encoder of width 64 and blocks (3, 4, 6)"),
        (paper_args(tiny_pairs, tmp_path, "a", "--init-from", tmp_path / "narrow.pth"),
         f"{tmp_path / 'narrow.pth'}: 'conv1.weight' is (32, 3, 7, 7) in the file; the encoder's 'conv1.0.weight' is "
         "(64, 3, 7, 7)"),
        (paper_args(tiny_pairs, tmp_path, "b", "--init-from", tmp_path / "list.pth"), f"{tmp_path / 'list.pth'}: not a state dict"),
        (tiny + ["--freeze-encoder-steps", -1], "--freeze-encoder-steps must be at least 0, got -1"),
    ]
    for args, message in cases:
        result = run_cli(*args)
        lines = result.output.strip().splitlines()
        assert result.exit_code == 2 and len(lines) == 1 and message in lines[0], (args, result.output)
        assert not (Path(args[4]) / "config.json").exists() and not (Path(args[4]) / "checkpoints").exists()
    result = run_cli(*tiny, "--input-norm", "zscore")
    assert result.exit_code == 2 and "'zscore' is not one of 'symmetric', 'imagenet'" in result.output


def test_an_init_from_folder_is_one_line_saying_it_is_a_folder(tiny_pairs, tiny_checkpoint, tmp_path):
    result = run_cli("train", "--shards", tiny_pairs, "--out", tmp_path / "r", "--steps", 1, "--workers", 0,
                     "--no-progress", "--init-from", tiny_checkpoint.parent)
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1, result.output
    assert result.output.strip().endswith(  # was "...: no such file"
        f"{tiny_checkpoint.parent}: is a folder, not a weights file (an nrc checkpoint, or a ResNet34's .pth or "
        ".safetensors)")


def test_train_reads_a_pair_dataset_url_through_its_cache_and_resumes_there(served, tmp_path):
    # As a user runs it: its own process, the dataset served over HTTP on 127.0.0.1.
    run, cache = tmp_path / "run", tmp_path / "cache"
    shards = sum(e["bytes"] for e in json.loads((served.root / "manifest.json").read_text())["shards"]
                 if e["path"].startswith("train/"))
    common = ["--shards", served.url, "--out", run, "--cache-dir", cache, "--no-progress"]
    code, out, err = finish(train_process(*common, "--steps", 2, "--cache-limit", shards, "--workers", 2))
    assert code == 0, err
    held = {p.name: p.stat().st_size for p in cache.iterdir() if p.name.endswith(".tar")}
    assert len(held) == 3 and sum(held.values()) <= shards
    code, out, err = finish(train_process(*common, "--steps", 4, "--resume", "--workers", 0))
    assert code == 0, err
    assert [r["step"] for r in rows(run)] == [1, 2, 3, 4]
    assert {k for k in served.gets if k.endswith(".tar")} == {f"train/pairs-00000{i}.tar" for i in range(3)}
    assert all(served.gets[k] == 1 for k in served.gets if k.endswith(".tar"))  # the resume read them from the cache


def test_train_from_a_url_refuses_a_cache_too_small_and_a_server_down_in_one_line(served, tmp_path, quick_retries):
    result = run_cli("train", "--shards", served.url, "--out", tmp_path / "a", "--cache-dir", tmp_path / "cache",
                     "--cache-limit", 1000, "--no-progress")
    assert result.exit_code == 2 and result.output.strip().splitlines() == [
        f"main train: error: {tmp_path / 'cache'}: --cache-limit 1000 bytes is less than what a reader holds at "
        f"once, the 3 largest shards ({sum(s.stat().st_size for s in (served.root / 'train').glob('*.tar'))} bytes): "
        f"give at least {sum(s.stat().st_size for s in (served.root / 'train').glob('*.tar'))}"]
    served.stop()
    result = run_cli("train", "--shards", served.url, "--out", tmp_path / "b", "--cache-dir", tmp_path / "cache",
                     "--no-progress")
    assert result.exit_code == 2 and result.output.startswith(
        f"main train: error: {served.url}/manifest.json: cannot fetch after 3 tries (") and \
        len(result.output.strip().splitlines()) == 1
