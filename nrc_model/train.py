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
from nrc_model.configs import ModelConfig, TrainConfig, model_config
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
    note = note if rank == 0 else None
    resumed = load_checkpoint(last_checkpoint(cfg.out)) if resume else None
    cfg = rank_batch_size(cfg, resumed, world, note)
    # data first: bad shards are refused before anything is written; then a step that cannot fit
    # in memory (memory.py), before the loader or the model allocates anything
    image = image_size(cfg)
    model_cfg = model_config(cfg) if resumed is None else ModelConfig.from_dict(resumed["model_config"])
    check_step_fits(model_cfg, cfg.batch_size, cfg.rays, image, device)
    loader = make_loader(cfg.shards, batch_size=cfg.batch_size, num_workers=cfg.workers, rays=cfg.rays,
                         seed=cfg.seed, maps=(), pin_memory=device.type == "cuda",
                         persistent_workers=cfg.persistent_workers, sampling=cfg.sampling, cache_dir=cfg.cache_dir,
                         cache_limit=cfg.cache_limit)
    # rank 0 holds OUT's lock for the whole run: a second run on OUT is refused at once
    with output_lock(Path(cfg.out), "nrc-model train") if rank == 0 else contextlib.nullcontext():
        try:
            run = build_or_resume(cfg, resumed, device, rank, world, note)
            resume_stream(loader, resumed, run, note)
            return loop(run, loader, progress, stop)
        finally:
            loader.close()  # persistent workers end with the run, before its error is reported


def rank_batch_size(cfg: TrainConfig, resumed: dict | None, world: int, note: Callable[[str], None] | None) -> TrainConfig:
    """The config with the batch per rank a resume on ``world`` ranks takes: the run's global
    batch (per-rank batch x world size, in its checkpoint's stream) split over the ranks there
    are now, unless ``--batch-size`` asked for another (then it must make the same global batch).
    ConfigError in one line for a global batch the ranks cannot split."""
    stream = (resumed or {}).get("stream")
    if stream is None or cfg.batch_size * world == stream["global_batch"]:
        return cfg
    total = stream["global_batch"]
    if cfg.batch_size != resumed["train_config"]["batch_size"] or total % world:
        split = f"--batch-size {total // world}" if total % world == 0 else f"a world size that divides {total}"
        raise ConfigError("batch_size", f"{cfg.batch_size} on {world} rank(s) is a global batch of "
                                        f"{cfg.batch_size * world}, but {cfg.out} trains on global batches of {total} "
                                        f"pairs: resume with {split}")
    if note:
        note(f"{world} rank(s): a batch of {total // world} pairs per rank, the run's global batch of {total}")
    return dataclasses.replace(cfg, batch_size=total // world)


def resume_stream(loader, resumed: dict | None, run: "Run", note: Callable[[str], None] | None) -> None:
    """Set the loader where the resumed run's stream stood; a checkpoint from before the stream
    was saved resumes as such runs did (a new epoch order from its step), and says so."""
    if resumed is None:
        return
    path = last_checkpoint(run.cfg.out)
    if resumed.get("stream") is None:
        loader.set_epoch(run.start)
        if note:
            note(f"{path}: holds no loader state (saved before it was kept): its data goes on in a new order, "
                 "not the batches an uninterrupted run would have seen")
        return
    loader.load_state_dict(resumed["stream"], str(path))


def image_size(cfg: TrainConfig) -> tuple[int, int]:
    """(H, W) of the shards' images: their first pair's, from a loader of its own (one pair and
    its rays, no workers: what the loader refuses, it refuses here), for the memory estimate
    made before the run's loader allocates a batch."""
    peek = make_loader(cfg.shards, batch_size=1, num_workers=0, rays=cfg.rays, seed=cfg.seed, shuffle_buffer=1,
                       maps=(), sampling=cfg.sampling, cache_dir=cfg.cache_dir, cache_limit=cfg.cache_limit)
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


def build_or_resume(cfg: TrainConfig, state: dict | None, device: torch.device, rank: int, world: int,
                    note: Callable[[str], None] | None = None) -> Run:
    """The model and Adam: from scratch (the encoder from ``init_from``, if given, its sha256
    recorded in the run's config), or resumed from ``state``, OUT's last checkpoint (its
    architecture, weights, Adam's state, step and generators; ``init_from`` is not loaded
    again)."""
    last = last_checkpoint(cfg.out)
    torch.manual_seed(cfg.seed + rank)
    if state is not None:
        cfg = resumed_init(cfg, state["train_config"])
        model = model_from_checkpoint(state, last).to(device)
    else:
        if last.exists():
            raise RunExists(cfg.out)
        model = build_model(cfg)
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
    """Steps from ``run.start`` to ``cfg.steps`` (or until ``stop`` says so), the loader's
    batches from where its stream stands, epoch after epoch; each step logged, checkpoints (with
    the stream's state) at their steps. Ctrl-C ends the loop between steps, on every rank at the
    same step, with checkpoints/last.pt saved, and raises KeyboardInterrupt."""
    cfg = run.cfg
    if run.master:
        truncate_metrics(cfg.out, run.start)
    step, row, stopping, agreed = run.start, {}, False, False
    interrupted = _InterruptFlag()
    amp = cfg.amp and run.device.type == "cuda"
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if amp else contextlib.nullcontext()
    try:
        while step < cfg.steps and not agreed and not stopping:
            waited_from = time.perf_counter()
            for batch in loader:
                tic = time.perf_counter()
                fixed = step < cfg.freeze_encoder_steps
                batch = batch_to(batch, run.device)
                result = train_step(run, batch, autocast, interrupted, encoder_fixed=fixed)
                step += 1
                done = time.perf_counter()
                if result.diverged:  # here or on another rank: every rank stops at this step
                    raise diverged_at(run, step, batch, result, fixed)
                row = metrics_row(run, step, result, data_s=tic - waited_from, step_s=done - tic)
                stopping = stop is not None and stop(row)
                log_and_checkpoint(run, step, row, stopping, loader)
                if progress:
                    progress(row)
                # Ctrl-C: alone, honoured once the step is done; with other ranks, at the step they agree on
                agreed = result.interrupted or (run.world == 1 and interrupted.set)
                if step >= cfg.steps or agreed or stopping:
                    break
                waited_from = time.perf_counter()
            else:  # the epoch read to its end
                loader.set_epoch(loader.epoch + 1)
        if agreed and step > run.start and run.saved != step:  # whole steps only, every rank at this one
            checkpoint(run, step, loader)
    except Exception:
        if not interrupted.set:  # a real error; an interrupted loader's workers also end here
            raise
        if run.master and step > run.start and run.saved != step:  # this rank alone is left: its generators saved
            save_checkpoint(last_checkpoint(cfg.out), run.model, run.optimizer, step, cfg, [rng_state(run.device)],
                            loader.state_dict())
    finally:
        interrupted.restore()
        teardown(run.world)
    if interrupted.set or agreed:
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
    interrupted: bool  # Ctrl-C here or on any rank
    largest: torch.Tensor


def train_step(run: Run, batch: dict, autocast, interrupted: "_InterruptFlag | None" = None,
               encoder_fixed: bool = False) -> StepResult:
    """One optimizer step on ``batch``; ``interrupted``: Ctrl-C on this rank, which the ranks
    agree on with the step's divergence (one collective, read as late as it can be). With ``encoder_fixed`` the encoder
    stays as it is: in eval mode (its BatchNorm statistics do not move) and without a gradient,
    so Adam skips its weights (no update, no moments, no step count: after the freeze they start
    afresh)."""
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
    flags = torch.stack([(~torch.isfinite(loss) | run.bounds.unfit(largest)).float(),
                         torch.tensor(float(interrupted is not None and interrupted.set), device=loss.device)])
    diverged, stop = any_rank(flags, run.world)
    loss, psnr, score, diverged, stop = torch.stack([loss, result["psnr"].float(), codebook.score.detach(),
                                                    diverged, stop]).tolist()
    codebook.know_score(score)  # the next step's k, without reading s again
    return StepResult(loss, psnr, score, bool(diverged), bool(stop), largest)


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


def log_and_checkpoint(run: Run, step: int, row: dict, stopping: bool, loader) -> None:
    """Rank 0 logs the row (and after the first step, writes config.json: validated and one
    step taken, the run exists); every rank checkpoints at the checkpoint steps, at the last
    step and when stopping."""
    cfg = run.cfg
    if run.master:
        if step == run.start + 1:
            write_run_config(cfg.out, dataclasses.asdict(cfg), run.model.cfg.to_dict(), run.world)
        log_row(cfg.out, row)
    if step % cfg.checkpoint_every == 0 or step == cfg.steps or stopping:
        checkpoint(run, step, loader)


def checkpoint(run: Run, step: int, loader) -> None:
    """checkpoints/last.pt (and step-NNNNNNN.pt every checkpoint_every steps), with every rank's
    random generators (all ranks call this at the same steps) and where the loader's stream
    stands, after a step whose state was found sane (``train_step``)."""
    rng = gather_rng(run.device, run.world)
    if run.master:
        cfg, stream = run.cfg, loader.state_dict()
        save_checkpoint(last_checkpoint(cfg.out), run.model, run.optimizer, step, cfg, rng, stream)
        if step % cfg.checkpoint_every == 0:
            save_checkpoint(numbered_checkpoint(cfg.out, step), run.model, run.optimizer, step, cfg, rng, stream)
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
