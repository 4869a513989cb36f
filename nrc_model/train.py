"""``nrc-model train``: the training loop, top to bottom.

config (``configs.resolve_config``) -> device and DDP -> data -> the run directory's lock
(rank 0) -> model (from scratch, its encoder from ``init_from``, or resumed) -> optimizer ->
loop (step, log, checkpoint; the encoder held fixed for the first ``freeze_encoder_steps``).
Only rank 0 writes. Checkpoints are explicit dicts written atomically (``checkpoint.py``); a
resume restores model, optimizer, step and the random generators' states, and forces the
architecture from the checkpoint; Ctrl-C saves a checkpoint first. A run that diverges stops
before anything of it is saved: a loss that is not finite, or a weight or BatchNorm statistic
past its bound (divergence.py: the loss, bounded by the sigmoid, can stay finite while they
grow without bound), checked every step; the line says why (the data, a fixed encoder's
features, or the learning rate). Under DDP the ranks agree on it every step (one collective),
so all stop at the same step.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NamedTuple

import torch

from nrc_data.loading import make_loader
from nrc_data.run.errors import ConfigError
from nrc_data.run.fileio import sha256_file
from nrc_data.run.lock import output_lock
from nrc_model.checkpoint import (
    load_checkpoint,
    load_encoder,
    model_from_checkpoint,
    restore_training_state,
    save_checkpoint,
)
from nrc_model.configs import TrainConfig, model_config
from nrc_model.distributed import any_rank, gather_rng, rng_state, setup_device, teardown
from nrc_model.divergence import StateBounds, divergence
from nrc_model.memory import check_step_fits
from nrc_model.model import NRC
from nrc_model.run_dir import last_checkpoint, log_row, numbered_checkpoint, truncate_metrics, write_run_config


def train(cfg: TrainConfig, resume: bool = False, progress: Callable[[dict], None] | None = None,
          stop: Callable[[dict], bool] | None = None, note: Callable[[str], None] | None = None) -> dict:
    """Train; return the last metrics row. ``progress(row)`` is called after every step;
    ``stop(row)`` too, before that step's checkpoint: True ends training there, with
    checkpoints/last.pt written (e.g. a time budget; under DDP it must answer alike on every rank).
    ``note(line)`` (rank 0's) hears what the run has to say beside its metrics: what ``init_from``
    loaded."""
    device, rank, world = setup_device(cfg.device)
    # data first: bad shards are refused before anything is written
    image = image_size(cfg)
    loader = make_loader(cfg.shards, batch_size=cfg.batch_size, num_workers=cfg.workers, rays=cfg.rays,
                         seed=cfg.seed, maps=(), pin_memory=device.type == "cuda",
                         persistent_workers=cfg.persistent_workers)
    # rank 0 holds OUT's lock for the whole run: a second run on OUT is refused at once
    with output_lock(Path(cfg.out), "nrc-model train") if rank == 0 else contextlib.nullcontext():
        try:
            run = build_or_resume(cfg, resume, device, rank, world, image, note if rank == 0 else None)
            return loop(run, loader, progress, stop)
        finally:
            loader.close()  # persistent workers end with the run, before its error is reported


def image_size(cfg: TrainConfig) -> tuple[int, int]:
    """(H, W) of the shards' images: their first pair's, from a loader of its own (one pair and
    its rays, no workers: what the loader refuses, it refuses here), for the memory estimate
    made before the run's loader allocates a batch."""
    peek = make_loader(cfg.shards, batch_size=1, num_workers=0, rays=cfg.rays, seed=cfg.seed, shuffle_buffer=1,
                       maps=())
    try:
        return tuple(next(iter(peek))["src"].shape[-2:])
    finally:
        peek.close()


@dataclass
class Run:
    """What the loop works on: the model (and its DDP wrapper), Adam, where it runs, the step
    it starts from, the step checkpoints/last.pt holds (None: none written yet) and the
    bounds of the model's state, checked every step."""

    cfg: TrainConfig
    model: NRC
    ddp: torch.nn.Module
    optimizer: torch.optim.Optimizer
    device: torch.device
    rank: int
    world: int
    start: int
    saved: int | None
    bounds: StateBounds

    @property
    def master(self) -> bool:
        return self.rank == 0


def build_or_resume(cfg: TrainConfig, resume: bool, device: torch.device, rank: int, world: int,
                    image: tuple[int, int], note: Callable[[str], None] | None = None) -> Run:
    """The model and Adam: from scratch (the encoder from ``init_from``, if given, its sha256
    recorded in the run's config), or resumed from OUT's last checkpoint (its architecture,
    weights, Adam's state, step and generators; ``init_from`` is not loaded again). First, a
    step on (H, W) = ``image`` images is refused where it cannot fit in memory (memory.py)."""
    last = last_checkpoint(cfg.out)
    torch.manual_seed(cfg.seed + rank)
    if resume:
        state = load_checkpoint(last)
        cfg = resumed_init(cfg, state["train_config"])
        model = model_from_checkpoint(state, last)
        check_step_fits(model.cfg, cfg.batch_size, cfg.rays, image, device)
        model = model.to(device)
    else:
        if last.exists():
            raise RunExists(cfg.out)
        check_step_fits(model_config(cfg), cfg.batch_size, cfg.rays, image, device)
        state, model = None, build_model(cfg)
        if cfg.init_from:
            cfg = init_encoder(cfg, model, note)
        model = model.to(device)
    optimizer = torch.optim.Adam(model.param_groups(cfg.lr), lr=cfg.lr)
    step = 0 if state is None else resumed_step(state, last, cfg, model, optimizer, rank, device)
    ddp = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    return Run(cfg, model, ddp, optimizer, device, rank, world, start=step, saved=None if state is None else step,
               bounds=StateBounds(model))


def build_model(cfg: TrainConfig) -> NRC:
    """A new model of the run's config; ValueError in one line where its sizes, each in range,
    make one torch cannot build (a codebook of 1e8 codes: 25.6 GB; of 1e20: past an int64)."""
    try:
        return NRC(model_config(cfg))
    except (RuntimeError, OverflowError, MemoryError, TypeError) as e:  # what torch raises for a size it cannot take
        reason = " ".join(str(e).split()).split(" Exception raised from")[0][:200] or type(e).__name__  # no C++ trace
        raise ValueError(f"model config: no model of these sizes can be built here ({reason})") from None


def init_encoder(cfg: TrainConfig, model: NRC, note: Callable[[str], None] | None) -> TrainConfig:
    """Start ``model``'s encoder from ``cfg.init_from`` (telling ``note`` what was loaded);
    return the config with the file's sha256 recorded. ConfigError when ``init_sha256`` asks for
    another file."""
    line = load_encoder(model, Path(cfg.init_from))
    sha = sha256_file(Path(cfg.init_from))
    if cfg.init_sha256 is not None and cfg.init_sha256 != sha:
        raise ConfigError("init_sha256", f"is {cfg.init_sha256}, but {cfg.init_from} has sha256 {sha}")
    if note:
        note(line)
    return dataclasses.replace(cfg, init_sha256=sha)


def resumed_init(cfg: TrainConfig, recorded: dict) -> TrainConfig:
    """The config of a resume with the run's own ``init_from`` and ``init_sha256`` (from the
    checkpoint's ``recorded`` train config): nothing is loaded again, the checkpoint's weights go
    on. ConfigError for another ``init_from``."""
    started = recorded.get("init_from")
    if cfg.init_from is not None and cfg.init_from != started:
        how = f"from {started}" if started else "without one"
        raise ConfigError("init_from", f"cannot change on a resume (nothing is loaded again: the checkpoint's weights "
                                       f"go on): {cfg.out} was started {how}, not from {cfg.init_from}")
    return dataclasses.replace(cfg, init_from=started, init_sha256=recorded.get("init_sha256"))


def resumed_step(state: dict, path: Path, cfg: TrainConfig, model: NRC, optimizer, rank: int,
                 device: torch.device) -> int:
    """Restore Adam's state (at the lr asked for now, not the one saved) and this rank's
    generators from a checkpoint ``state`` read from ``path``; return its step."""
    restore_training_state(state, path, optimizer, rank, device)
    for group, fresh in zip(optimizer.param_groups, model.param_groups(cfg.lr)):
        group["lr"] = fresh["lr"]
    step = state["step"]
    if rank >= len(state.get("rng") or []):  # none saved for this rank: from (seed, rank, step), not rank 0's
        torch.manual_seed(hash((cfg.seed, rank, step)) & 0x7FFFFFFF)
    if step >= cfg.steps:
        raise ConfigError("steps", f"must be more than {step} to go on: {cfg.out} is at step {step} already")
    return step


def loop(run: Run, loader, progress: Callable[[dict], None] | None, stop: Callable[[dict], bool] | None) -> dict:
    """Steps from ``run.start`` to ``cfg.steps`` (or until ``stop`` says so), an epoch of the
    loader after another; each step logged, checkpoints at their steps. Ctrl-C ends the loop
    between steps, with checkpoints/last.pt saved, and raises KeyboardInterrupt."""
    cfg = run.cfg
    if run.master:
        truncate_metrics(cfg.out, run.start)
    step, row, stopping = run.start, {}, False
    interrupted = _InterruptFlag()
    amp = cfg.amp and run.device.type == "cuda"
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if amp else contextlib.nullcontext()
    try:
        epoch = run.start  # a resumed run draws fresh data: a new epoch seed per resume point
        while step < cfg.steps and not interrupted.set and not stopping:
            loader.set_epoch(epoch)
            epoch += 1
            waited_from = time.perf_counter()
            for batch in loader:
                tic = time.perf_counter()
                fixed = step < cfg.freeze_encoder_steps
                batch = batch_to(batch, run.device)
                result = train_step(run, batch, autocast, encoder_fixed=fixed)
                step += 1
                done = time.perf_counter()
                if result.diverged:  # here or on another rank: every rank stops at this step
                    raise diverged_at(run, step, batch, result, fixed)
                row = metrics_row(run, step, result, data_s=tic - waited_from, step_s=done - tic)
                stopping = stop is not None and stop(row)
                log_and_checkpoint(run, step, row, stopping)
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
        teardown(run.world)
    if interrupted.set:
        if run.master and step > run.start:  # whole steps only: Ctrl-C is honoured between steps
            save_checkpoint(last_checkpoint(cfg.out), run.model, run.optimizer, step, cfg, [rng_state(run.device)])
        raise KeyboardInterrupt
    return row


def batch_to(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


class StepResult(NamedTuple):
    """A training step's figures, read on the host (the step's one sync), and the largest |x|
    of each state tensor after it (``StateBounds.largest``), left on the device."""

    loss: float
    psnr: float
    score: float
    diverged: bool  # here or on any rank: the loss not finite, or a state tensor past its bound
    largest: torch.Tensor


def train_step(run: Run, batch: dict, autocast, encoder_fixed: bool = False) -> StepResult:
    """One optimizer step on ``batch``. With ``encoder_fixed`` the encoder stays as it is: in
    eval mode (its BatchNorm statistics do not move) and without a gradient, so Adam skips its
    weights (no update, no moments, no step count: after the freeze they start afresh)."""
    run.model.encoder.train(not encoder_fixed)
    with autocast:
        result = run.ddp(batch, encoder_fixed=encoder_fixed)
    run.optimizer.zero_grad(set_to_none=True)
    result["loss"].backward()
    if encoder_fixed:  # the zero gradients NRC.encode_fixed gives them (for DDP) are not a step
        for p in run.model.encoder.parameters():
            p.grad = None
    run.optimizer.step()
    codebook = run.model.codebook
    loss = result["loss"].detach().float()
    largest = run.bounds.largest()
    diverged = any_rank((~torch.isfinite(loss) | run.bounds.unfit(largest)).float(), run.world)
    loss, psnr, score, diverged = torch.stack([loss, result["psnr"].float(), codebook.score.detach(),
                                              diverged]).tolist()
    codebook.know_score(score)  # the next step's k, without reading s again
    return StepResult(loss, psnr, score, bool(diverged), largest)


def diverged_at(run: Run, step: int, batch: dict, result: StepResult, encoder_fixed: bool) -> "NonFiniteLoss":
    """The error that stops a run whose ``step`` diverged, saying why (``divergence``): with
    the encoder fixed, its features on ``batch`` are measured (eval mode: nothing moves)."""
    features = None
    if encoder_fixed:
        with torch.no_grad():
            features = float(run.model.encode(batch["src"]).abs().max())
    what, optimizer = divergence(result.loss, run.bounds.first(result.largest), batch, features)
    kept = "no checkpoint written" if run.saved is None else f"checkpoints/last.pt kept at step {run.saved}"
    advice = "; a smaller learning rate may help" if optimizer else ""
    return NonFiniteLoss(f"step {step}: {what}; stopped ({kept}){advice}")


def metrics_row(run: Run, step: int, result: StepResult, data_s: float, step_s: float) -> dict:
    """A row of the metrics log: the step's figures, throughput over all ranks, the time
    spent waiting for the batch (and on CUDA, the peak memory)."""
    row = {"step": step, "loss": result.loss, "psnr": result.psnr,
           "active_codes": run.model.codebook.codes_on(result.score), "score": round(result.score, 4),
           "pairs_per_s": round(run.cfg.batch_size * run.world / step_s, 2), "data_s": round(data_s, 5)}
    if run.device.type == "cuda":
        row["gpu_mem_mb"] = round(torch.cuda.max_memory_allocated(run.device) / 2**20, 1)
    return row


def log_and_checkpoint(run: Run, step: int, row: dict, stopping: bool) -> None:
    """Rank 0 logs the row (and after the first step, writes config.json: validated and one
    step taken, the run exists); every rank checkpoints at the checkpoint steps, at the last
    step and when stopping."""
    cfg = run.cfg
    if run.master:
        if step == run.start + 1:
            write_run_config(cfg.out, dataclasses.asdict(cfg), run.model.cfg.to_dict(), run.world)
        log_row(cfg.out, row)
    if step % cfg.checkpoint_every == 0 or step == cfg.steps or stopping:
        checkpoint(run, step)


def checkpoint(run: Run, step: int) -> None:
    """checkpoints/last.pt (and step-NNNNNNN.pt every checkpoint_every steps), with every rank's
    random generators (all ranks call this at the same steps), after a step whose state was
    found sane (``train_step``)."""
    rng = gather_rng(run.device, run.world)
    if run.master:
        cfg = run.cfg
        save_checkpoint(last_checkpoint(cfg.out), run.model, run.optimizer, step, cfg, rng)
        if step % cfg.checkpoint_every == 0:
            save_checkpoint(numbered_checkpoint(cfg.out, step), run.model, run.optimizer, step, cfg, rng)
    run.saved = step


class RunExists(ValueError):
    """OUT holds a run already (checkpoints/last.pt) and this one does not resume it."""

    def __init__(self, out):
        super().__init__(f"{out}: holds a run already; resume it, or train into another run directory")
        self.out = out


class NonFiniteLoss(ValueError):
    """The run diverged (a loss not finite, a state tensor past its bound): it stops, its
    checkpoints kept."""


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
