"""``nrc-model train``: the training loop, top to bottom.

config -> device and DDP -> data -> the run directory's lock (rank 0) -> model (scratch,
--init-from, or --resume) -> optimizer -> loop (step, log, checkpoint). Only rank 0 writes.
Checkpoints are explicit dicts written atomically; --resume restores model, optimizer, step and
the random generators' states, forces the architecture from the checkpoint and takes the run's
recorded settings where none are given anew; Ctrl-C saves a checkpoint first. A non-finite
loss stops the run before anything of it is saved.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import signal
import threading
import time
from pathlib import Path
from typing import Callable

import torch
import torch.distributed as dist

from nrc_data.loading import make_loader
from nrc_data.run.fileio import atomic_path, write_json_atomic
from nrc_data.run.lock import output_lock
from nrc_model.checkpoint import (load_checkpoint, model_from_checkpoint, restore_training_state, save_checkpoint,
                                  state_dict_error)
from nrc_model.configs import TrainConfig, model_config
from nrc_model.distributed import rng_state, setup_device
from nrc_model.model import NRC


# --- small named helpers ------------------------------------------------------------------------


def batch_to(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def truncate_metrics(path: Path, step: int) -> None:
    """Keep the rows up to ``step``: steps logged after the last checkpoint are redone."""
    if path.exists():
        rows = []
        for line in path.read_text().splitlines():
            try:
                if json.loads(line)["step"] <= step:
                    rows.append(line)
            except (json.JSONDecodeError, KeyError, TypeError):
                pass  # a line cut short by a kill
        with atomic_path(path) as tmp:
            tmp.write_text("".join(r + "\n" for r in rows))


def log_row(path: Path, row: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


# --- the loop -------------------------------------------------------------------------------------

def train(cfg: TrainConfig, resume: bool = False, progress: Callable[[dict], None] | None = None,
          stop: Callable[[dict], bool] | None = None) -> dict:
    """Train; return the last metrics row. ``progress(row)`` is called after every step;
    ``stop(row)`` too, before that step's checkpoint: True ends training there, with
    checkpoints/last.pt written (e.g. a time budget; under DDP it must answer alike on every rank)."""
    out = Path(cfg.out)
    device, rank, world = setup_device(cfg.device)
    master = rank == 0
    # data first: bad shards are refused before anything is written
    loader = make_loader(cfg.shards, batch_size=cfg.batch_size, num_workers=cfg.workers, rays=cfg.rays,
                         seed=cfg.seed, maps=(), pin_memory=device.type == "cuda")
    # rank 0 holds OUT's lock for the whole run: a second run on OUT is refused at once
    with output_lock(out, "nrc-model train") if master else contextlib.nullcontext():
        return _train_locked(cfg, resume, progress, stop, loader, device, rank, world)


def _train_locked(cfg: TrainConfig, resume: bool, progress: Callable[[dict], None] | None,
                  stop: Callable[[dict], bool] | None, loader,
                  device: torch.device, rank: int, world: int) -> dict:
    out = Path(cfg.out)
    master = rank == 0
    ckpt_dir = out / "checkpoints"

    # model: from scratch, from an encoder checkpoint, or resumed (architecture from the file)
    state = None
    torch.manual_seed(cfg.seed + rank)
    if resume:
        state = load_checkpoint(ckpt_dir / "last.pt")
        model = model_from_checkpoint(state, ckpt_dir / "last.pt").to(device)
    else:
        if (ckpt_dir / "last.pt").exists():
            raise ValueError(f"{out}: holds a run already; pass --resume to continue it, or use another --out")
        model = NRC(model_config(cfg)).to(device)
    mcfg = model.cfg
    if cfg.init_from and state is None:
        init = load_checkpoint(Path(cfg.init_from))
        encoder = {k.removeprefix("encoder."): v for k, v in init["model"].items() if k.startswith("encoder.")}
        try:
            model.encoder.load_state_dict(encoder)
        except RuntimeError as e:
            raise ValueError(f"{cfg.init_from}: its encoder does not fit this config ({state_dict_error(e)})") from None
    optimizer = torch.optim.Adam(model.param_groups(cfg.lr), lr=cfg.lr)
    start = 0
    if state is not None:
        restore_training_state(state, ckpt_dir / "last.pt", optimizer, rank, device)
        for group, fresh in zip(optimizer.param_groups, model.param_groups(cfg.lr)):
            group["lr"] = fresh["lr"]  # the lr asked for now, not the one saved
        start = state["step"]
        if rank >= len(state.get("rng") or []):  # none saved for this rank: from (seed, rank, step), not rank 0's
            torch.manual_seed(hash((cfg.seed, rank, start)) & 0x7FFFFFFF)
        if start >= cfg.steps:
            raise ValueError(f"{out}: already at step {start}; pass a larger --steps to go on")
    ddp = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model

    if master:
        truncate_metrics(out / "metrics.jsonl", start)
    step, row, stopping = start, {}, False
    saved = start if state is not None else None  # the step checkpoints/last.pt holds
    interrupted = _InterruptFlag()
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if cfg.amp and device.type == "cuda" else contextlib.nullcontext()
    try:
        epoch = start  # a resumed run draws fresh data: a new epoch seed per resume point
        while step < cfg.steps and not interrupted.set and not stopping:
            loader.set_epoch(epoch)
            epoch += 1
            waited_from = time.perf_counter()
            for batch in loader:
                tic = time.perf_counter()
                batch = batch_to(batch, device)
                with autocast:
                    result = ddp(batch)
                optimizer.zero_grad(set_to_none=True)
                result["loss"].backward()
                optimizer.step()
                step += 1
                # The step's one host sync: what the metrics row logs, read together.
                loss, psnr, score = torch.stack([result["loss"].detach(), result["psnr"],
                                                 model.codebook.score.detach()]).tolist()
                model.codebook.know_score(score)  # the next step's k, without reading s again
                done = time.perf_counter()
                if not math.isfinite(loss):
                    raise NonFiniteLoss(_stopped(step, f"the loss is {loss}", saved))
                row = {"step": step, "loss": loss, "psnr": psnr, "active_codes": model.codebook.codes_on(score),
                       "score": round(score, 4), "pairs_per_s": round(cfg.batch_size * world / (done - tic), 2),
                       "data_s": round(tic - waited_from, 5)}
                if device.type == "cuda":
                    row["gpu_mem_mb"] = round(torch.cuda.max_memory_allocated(device) / 2**20, 1)
                stopping = stop is not None and stop(row)
                if master:
                    if step == start + 1:  # validated and one step taken: the run exists
                        write_json_atomic(out / "config.json", {"train": dataclasses.asdict(cfg),
                                                                "model": mcfg.to_dict(), "world_size": world})
                    log_row(out / "metrics.jsonl", row)
                if step % cfg.checkpoint_every == 0 or step == cfg.steps or stopping:
                    checkpoint(model, optimizer, step, cfg, ckpt_dir, device, world, master, saved)
                    saved = step
                if progress:
                    progress(row)
                if step >= cfg.steps or interrupted.set or stopping:
                    break
                waited_from = time.perf_counter()
    except Exception:
        if not interrupted.set:  # a real error; an interrupted loader's workers also end here
            raise
    finally:
        interrupted.restore()
        if world > 1 and dist.is_initialized():
            dist.destroy_process_group()
    if interrupted.set:
        if master and step > start:  # whole steps only: Ctrl-C is honoured between steps
            check_finite(model, step, saved)
            save_checkpoint(ckpt_dir / "last.pt", model, optimizer, step, cfg, [rng_state(device)])
        raise KeyboardInterrupt
    return row


class NonFiniteLoss(ValueError):
    """The loss (or the weights) became NaN or infinite: the run stops, its checkpoints kept."""


def checkpoint(model: NRC, optimizer, step: int, cfg: TrainConfig, ckpt_dir: Path, device: torch.device,
               world: int, master: bool, saved: int | None) -> None:
    """checkpoints/last.pt (and step-NNNNNNN.pt every --checkpoint-every steps), with every rank's
    random generators (all ranks call this at the same steps). Weights that are no longer finite
    are never saved; ``saved``: the step last.pt holds."""
    check_finite(model, step, saved)
    rng = [rng_state(device)]
    if world > 1:
        rng = [None] * world
        dist.all_gather_object(rng, rng_state(device))
    if master:
        save_checkpoint(ckpt_dir / "last.pt", model, optimizer, step, cfg, rng)
        if step % cfg.checkpoint_every == 0:
            save_checkpoint(ckpt_dir / f"step-{step:07d}.pt", model, optimizer, step, cfg, rng)


def check_finite(model: NRC, step: int, saved: int | None) -> None:
    """NonFiniteLoss unless every weight is finite (one host sync: called at checkpoints only)."""
    if not bool(torch.stack([p.detach().isfinite().all() for p in model.parameters()]).all()):
        raise NonFiniteLoss(_stopped(step, "the weights are no longer finite", saved))


def _stopped(step: int, what: str, saved: int | None) -> str:
    kept = "no checkpoint written" if saved is None else f"checkpoints/last.pt kept at step {saved}"
    return f"step {step}: {what}; stopped ({kept}); a smaller --lr may help"


class _InterruptFlag:
    """Turns Ctrl-C (SIGINT) into a flag the loop checks between steps, so a checkpoint never
    holds weights one update ahead of its step."""

    def __init__(self):
        self.set = False
        self._previous = None
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum, frame):
        self.set = True

    def restore(self):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None

