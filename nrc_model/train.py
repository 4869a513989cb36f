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
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
import torch.distributed as dist

from nrc_data.loading import make_loader
from nrc_data.run.fileio import atomic_path, write_json_atomic
from nrc_data.run.lock import output_lock
from nrc_model.config import PRESETS, ModelConfig, preset_model
from nrc_model.model import NRC

CHECKPOINT_VERSION = 1


@dataclass
class TrainConfig:
    shards: str = ""
    """pair dataset directory (train split), brace pattern, glob or URLs"""
    out: str = ""
    """run directory: config.json, metrics.jsonl, checkpoints/"""
    preset: str = "tiny"
    """model and training defaults: tiny (CPU, minutes) or paper"""
    steps: int = 300
    """optimizer steps in all (a resumed run goes on to this count)"""
    batch_size: int = 4
    """pairs per step per rank"""
    rays: int = 128
    """target rays per pair"""
    lr: float = 1e-4
    """Adam learning rate (the paper: 1e-4)"""
    device: str = "auto"
    """auto, cpu or cuda"""
    amp: bool = False
    """bfloat16 autocast on CUDA"""
    seed: int = 0
    workers: int = 2
    """loader worker processes per rank"""
    checkpoint_every: int = 1000
    """steps between numbered checkpoints (checkpoints/last.pt is written with each)"""
    init_from: str | None = None
    """start the encoder from this checkpoint's encoder"""
    model: dict = field(default_factory=dict)
    """overrides of the preset's model config, by section (encoder, codebook, ...)"""


FLOAT32_MAX = float(torch.finfo(torch.float32).max)
MAX_SEED = 2**31 - 1  # what every generator seeded from it takes (OpenCV's, in segment's k-means, the least)


def resolve_config(cli: dict, config_file: str | None, resume: bool = False) -> TrainConfig:
    """Preset defaults, then the --config JSON file, then command-line values (not None); the
    model overrides merge section by section. With ``resume``, the settings the run's last
    checkpoint was trained with come between the preset's defaults and the file (over them
    when a preset is given anew), so a resumed run goes on as it was unless told otherwise."""
    file_values = {}
    if config_file:
        try:
            file_values = json.loads(Path(config_file).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{config_file}: not a readable JSON file ({e})") from None
        if not isinstance(file_values, dict):
            raise ValueError(f"{config_file}: must hold a JSON object of TrainConfig fields")
    given = {k: v for k, v in cli.items() if v is not None}
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    recorded = {}
    if resume:
        out = given.get("out", file_values.get("out", ""))
        recorded = load_checkpoint(Path(out) / "checkpoints" / "last.pt")["train_config"]
        recorded = {k: v for k, v in recorded.items() if k in fields}
    explicit = given.get("preset") or file_values.get("preset")
    preset = explicit or recorded.get("preset") or "tiny"
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    defaults = PRESETS[preset]["train"]
    base = {**recorded, **defaults} if explicit else {**defaults, **recorded}
    model = _merge_sections(file_values.get("model", {}), given.pop("model", {}), config_file)
    model = _merge_sections(recorded.get("model", {}), model, "the checkpoint's train_config")
    values = {**base, **file_values, **given, "model": model, "preset": preset}
    unknown = set(values) - set(fields)
    if unknown:
        raise ValueError(f"{config_file or 'config'}: unknown keys {sorted(unknown)}")
    for name, value in values.items():
        _check_type(name, value, fields[name].type, config_file)
    cfg = TrainConfig(**values)
    for name in ("steps", "batch_size", "rays", "checkpoint_every"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(cfg, name)}")
    if cfg.workers < 0:
        raise ValueError(f"--workers must be at least 0, got {cfg.workers}")
    if not 0 < cfg.lr <= FLOAT32_MAX:  # the weights are float32: a larger lr overflowed in Adam's step
        raise ValueError(f"--lr must be a positive finite number (at most float32's {FLOAT32_MAX:.3g}), got {cfg.lr}")
    if not 0 <= cfg.seed <= MAX_SEED:
        raise ValueError(f"--seed must be in 0..{MAX_SEED}, got {cfg.seed}")
    if cfg.device not in ("auto", "cpu", "cuda"):
        raise ValueError(f"--device must be auto, cpu or cuda, got {cfg.device!r}")
    model_config(cfg)  # validates the model overrides now, not after the data is loaded
    return cfg


def _merge_sections(base: dict, over: dict, where) -> dict:
    if not isinstance(base, dict) or not all(isinstance(v, dict) for v in base.values()):
        raise ValueError(f"{where or 'config'}: 'model' must map sections (encoder, codebook, ...) to objects")
    out = {k: dict(v) for k, v in base.items()}
    for section, values in over.items():
        out.setdefault(section, {}).update(values)
    return out


_TYPES = {"int": (int,), "float": (int, float), "str": (str,), "bool": (bool,), "dict": (dict,),
          "str | None": (str, type(None))}


def _check_type(name: str, value, annotation: str, where) -> None:
    allowed = _TYPES.get(str(annotation))
    ok = allowed is None or (isinstance(value, allowed) and not (isinstance(value, bool) and bool not in allowed))
    if not ok:
        raise ValueError(f"{where or 'config'}: {name} must be {annotation}, got {value!r}")


def model_config(cfg: TrainConfig) -> ModelConfig:
    base = preset_model(cfg.preset).to_dict()
    for section, values in cfg.model.items():
        base.setdefault(section, {}).update(values)
    return ModelConfig.from_dict(base)


# --- small named helpers ------------------------------------------------------------------------

def setup_device(cfg: TrainConfig) -> tuple[torch.device, int, int]:
    """(device, rank, world size); joins the process group when run under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    want_cuda = cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available())
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device here")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if want_cuda else "gloo")
    if want_cuda:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        return torch.device("cuda", local), rank, world
    return torch.device("cpu"), rank, world


def rng_state(device: torch.device) -> dict:
    """This process's random generators (what the model draws: stratified and importance
    samples): torch's CPU generator, and the device's when it is CUDA."""
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def restore_rng(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def restore_training_state(state: dict, path: Path, optimizer, rank: int, device: torch.device) -> None:
    """Adam's state and this rank's random generators (if saved) from a checkpoint ``state``
    read from ``path``; ValueError naming the file for what does not fit."""
    try:
        optimizer.load_state_dict(state["optimizer"])
    except (ValueError, KeyError, TypeError, RuntimeError) as e:
        raise ValueError(f"{path}: its optimizer state does not fit its model ({state_dict_error(e)})") from None
    saved = state.get("rng") or []
    if rank < len(saved):
        try:
            restore_rng(saved[rank], device)
        except (ValueError, KeyError, TypeError, RuntimeError) as e:
            raise ValueError(f"{path}: its rng state for rank {rank} is not a generator's "
                             f"({state_dict_error(e)})") from None


def save_checkpoint(path: Path, model: NRC, optimizer, step: int, cfg: TrainConfig, rng: list[dict]) -> None:
    """``rng``: each rank's ``rng_state``, by rank (rank 0's alone when the others' are not at hand)."""
    state = {
        "version": CHECKPOINT_VERSION,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "model_config": model.cfg.to_dict(),
        "train_config": dataclasses.asdict(cfg),
        "step": step,
        "rng": rng,
    }
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


# What load_checkpoint requires, and of what type; "rng" (a list) too is saved, but checkpoints
# older than it lack it (a resume from one reseeds from seed, rank and step).
CHECKPOINT_KEYS = {"model": dict, "optimizer": dict, "model_config": dict, "train_config": dict, "step": int}


def load_checkpoint(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such checkpoint")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # torch raises several types for a damaged file
        raise ValueError(f"{path}: not a readable checkpoint ({e})") from None
    if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: not an nrc checkpoint (version {CHECKPOINT_VERSION})")
    missing = [key for key in CHECKPOINT_KEYS if key not in state]
    if missing:
        raise ValueError(f"{path}: not a complete nrc checkpoint (no {', '.join(missing)})")
    kinds = {**CHECKPOINT_KEYS, "rng": list}
    wrong = [key for key, kind in kinds.items() if key in state and not isinstance(state[key], kind)]
    if wrong or isinstance(state["step"], bool) or state["step"] < 0:
        bad = ", ".join(f"{key} {type(state[key]).__name__}" for key in wrong) or f"step {state['step']!r}"
        raise ValueError(f"{path}: not a valid nrc checkpoint ({bad})")
    model = state["model"]
    if "codebook.active_seen" in model:  # the buffer's name in the first checkpoints
        model["codebook.drawn"] = model.pop("codebook.active_seen")
    return state


def model_from_checkpoint(state: dict, path: Path) -> NRC:
    """The model (on the CPU) of a checkpoint ``state`` read from ``path``; ValueError naming
    the file when its weights do not fit its model config (as a checkpoint of older code's)."""
    try:
        model = NRC(ModelConfig.from_dict(state["model_config"]))
        model.load_state_dict(state["model"])
    except (ValueError, RuntimeError, TypeError, KeyError) as e:
        raise ValueError(f"{path}: does not fit its model config ({state_dict_error(e)})") from None
    return model


def state_dict_error(e: Exception) -> str:
    """torch's load_state_dict error on one line, with the keys that do not fit."""
    return " ".join(line.strip() for line in str(e).splitlines())[:300]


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
    device, rank, world = setup_device(cfg)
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

