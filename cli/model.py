"""``nrc-model``: train NRC on pair shards. A thin layer: parse, call the library, print."""

from __future__ import annotations

import functools
import json
import os
import sys

import click
from tqdm import tqdm

from nrc_data.frames import DatasetError
from nrc_model.train import resolve_config, train as train_model


def one_line_errors(fn):
    """Bad input ends the command with one line on stderr and exit status 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (ValueError, DatasetError, OSError) as e:
            click.echo(f"nrc-model {click.get_current_context().info_name}: error: {e}", err=True)
            sys.exit(2)

    return wrapper


@click.group()
def main():
    """nrc-model: Neural Radiance Field Codebooks on posed frame-pair shards."""


@main.command()
@click.option("--shards", required=True, help="pair dataset directory (train split), brace pattern, glob or URLs")
@click.option("--out", required=True, help="run directory")
@click.option("--preset", type=click.Choice(["tiny", "paper"]), default=None, help="defaults: tiny (CPU, minutes) or paper (GPU)  [default: tiny]")
@click.option("--steps", type=int, default=None, help="optimizer steps in all (resume goes on to this)")
@click.option("--batch-size", type=int, default=None, help="pairs per step per rank")
@click.option("--rays", type=int, default=None, help="target rays per pair")
@click.option("--samples", type=int, default=None, help="coarse samples per ray")
@click.option("--fine-samples", type=int, default=None, help="importance samples per ray (0: none)")
@click.option("--lr", type=float, default=None, help="Adam learning rate")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None, help="[default: auto]")
@click.option("--amp", is_flag=True, default=None, help="bfloat16 autocast on CUDA")
@click.option("--seed", type=int, default=None)
@click.option("--workers", type=int, default=None, help="loader workers per rank [default: 2]")
@click.option("--checkpoint-every", type=int, default=None, help="steps between numbered checkpoints [default: 1000]")
@click.option("--init-from", default=None, help="start the encoder from this checkpoint")
@click.option("--no-variation", is_flag=True, help="ablation: no intra-code variation module")
@click.option("--fixed-codes", type=int, default=None, help="ablation: a fixed codebook of this size")
@click.option("--resume", is_flag=True, help="continue the run in --out from checkpoints/last.pt")
@click.option("--config", "config_file", default=None, help="JSON file of TrainConfig fields (model overrides under 'model')")
@click.option("--no-progress", is_flag=True, help="no progress bar")
@one_line_errors
def train(shards, out, preset, steps, batch_size, rays, samples, fine_samples, lr, device, amp, seed, workers,
          checkpoint_every, init_from, no_variation, fixed_codes, resume, config_file, no_progress):
    """Train NRC on the pair shards SHARDS; write OUT/config.json, OUT/metrics.jsonl (one row
    per step: step, loss, psnr, active_codes, pairs_per_s) and OUT/checkpoints/*.pt. Run it
    under `torchrun --no-python` for DDP (gloo on CPU, nccl on GPU)."""
    model: dict = {}
    if samples is not None or fine_samples is not None:
        model["render"] = {k: v for k, v in (("coarse", samples), ("fine", fine_samples)) if v is not None}
    if no_variation:
        model["variation"] = {"enabled": False}
    if fixed_codes is not None:
        model["codebook"] = {"learned_size": False, "fixed_codes": fixed_codes}
    cli = {"shards": shards, "out": out, "preset": preset, "steps": steps, "batch_size": batch_size, "rays": rays,
           "lr": lr, "device": device, "amp": amp or None, "seed": seed, "workers": workers,
           "checkpoint_every": checkpoint_every, "init_from": init_from, "model": model or None}
    cfg = resolve_config(cli, config_file)
    master = int(os.environ.get("RANK", "0")) == 0
    bar = tqdm(total=cfg.steps, desc="train", unit="step", disable=no_progress or not master)

    def progress(row):
        bar.n = row["step"]
        bar.set_postfix(loss=f"{row['loss']:.4f}", psnr=f"{row['psnr']:.2f}", codes=row["active_codes"],
                        pairs_s=row["pairs_per_s"], refresh=False)
        bar.refresh()

    try:
        row = train_model(cfg, resume=resume, progress=progress)
    except KeyboardInterrupt:
        bar.close()
        click.echo("nrc-model train: interrupted; checkpoints/last.pt saved, --resume continues", err=True)
        sys.exit(130)
    bar.close()
    if master:
        click.echo(json.dumps(row))
