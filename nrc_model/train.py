"""``nrc-model train``: the training loop, top to bottom.

config -> device and DDP -> data -> model (scratch, --init-from, or --resume) -> optimizer ->
loop (step, log, checkpoint). Only rank 0 writes. Checkpoints are explicit dicts written
atomically; --resume restores model, optimizer, step, RNG states and forces the architecture
from the checkpoint; Ctrl-C saves a checkpoint first.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
import torch.distributed as dist

from nrc_data.fileio import atomic_path, write_json_atomic
from nrc_data.loader import make_loader

from .config import PRESETS, ModelConfig, preset_model
from .model import NRC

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


def resolve_config(cli: dict, config_file: str | None) -> TrainConfig:
    """Preset defaults, then the --config JSON file, then command-line values (not None); the
    model overrides merge section by section."""
    file_values = {}
    if config_file:
        try:
            file_values = json.loads(Path(config_file).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{config_file}: not a readable JSON file ({e})") from None
        if not isinstance(file_values, dict):
            raise ValueError(f"{config_file}: must hold a JSON object of TrainConfig fields")
    preset = cli.get("preset") or file_values.get("preset") or "tiny"
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    given = {k: v for k, v in cli.items() if v is not None}
    model = _merge_sections(file_values.get("model", {}), given.pop("model", {}), config_file)
    values = {**PRESETS[preset]["train"], **file_values, **given, "model": model, "preset": preset}
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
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


def save_checkpoint(path: Path, model: NRC, optimizer, step: int, cfg: TrainConfig) -> None:
    state = {
        "version": CHECKPOINT_VERSION,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "model_config": model.cfg.to_dict(),
        "train_config": dataclasses.asdict(cfg),
        "step": step,
    }
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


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
    model = state.get("model", {})
    if "codebook.active_seen" in model:  # the buffer's name in the first checkpoints
        model["codebook.drawn"] = model.pop("codebook.active_seen")
    return state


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
    ckpt_dir = out / "checkpoints"

    # model: from scratch, from an encoder checkpoint, or resumed (architecture from the file)
    state = None
    if resume:
        state = load_checkpoint(ckpt_dir / "last.pt")
        mcfg = ModelConfig.from_dict(state["model_config"])
    else:
        if (ckpt_dir / "last.pt").exists():
            raise ValueError(f"{out}: holds a run already; pass --resume to continue it, or use another --out")
        mcfg = model_config(cfg)
    torch.manual_seed(cfg.seed + rank)
    model = NRC(mcfg).to(device)
    if cfg.init_from and state is None:
        init = load_checkpoint(Path(cfg.init_from))
        encoder = {k.removeprefix("encoder."): v for k, v in init["model"].items() if k.startswith("encoder.")}
        try:
            model.encoder.load_state_dict(encoder)
        except RuntimeError as e:
            raise ValueError(f"{cfg.init_from}: its encoder does not fit this config ({state_dict_error(e)})") from None
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    start = 0
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        start = state["step"]
        # Each rank reseeds from (seed, rank, step): resumed ranks draw neither rank 0's numbers
        # nor those of steps already taken.
        torch.manual_seed(hash((cfg.seed, rank, start)) & 0x7FFFFFFF)
        if start >= cfg.steps:
            raise ValueError(f"{out}: already at step {start}; pass a larger --steps to go on")
    ddp = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model

    # data: every rank the same number of batches per epoch (resampled shards)
    loader = make_loader(cfg.shards, batch_size=cfg.batch_size, num_workers=cfg.workers, rays=cfg.rays,
                         seed=cfg.seed, maps=())
    if master:
        out.mkdir(parents=True, exist_ok=True)
        truncate_metrics(out / "metrics.jsonl", start)
        write_json_atomic(out / "config.json", {"train": dataclasses.asdict(cfg), "model": mcfg.to_dict(),
                                                "world_size": world})
    step, row, stopping = start, {}, False
    interrupted = _InterruptFlag()
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if cfg.amp and device.type == "cuda" else contextlib.nullcontext()
    try:
        epoch = start  # a resumed run draws fresh data: a new epoch seed per resume point
        while step < cfg.steps and not interrupted.set and not stopping:
            loader.set_epoch(epoch)
            epoch += 1
            for batch in loader:
                tic = time.perf_counter()
                batch = batch_to(batch, device)
                with autocast:
                    result = ddp(batch)
                optimizer.zero_grad(set_to_none=True)
                result["loss"].backward()
                optimizer.step()
                step += 1
                pairs_per_s = cfg.batch_size * world / (time.perf_counter() - tic)
                row = {"step": step, "loss": float(result["loss"].detach()), "psnr": float(result["psnr"]),
                       "active_codes": model.codebook.active_codes(), "pairs_per_s": round(pairs_per_s, 2)}
                stopping = stop is not None and stop(row)
                if master:
                    log_row(out / "metrics.jsonl", row)
                    if step % cfg.checkpoint_every == 0 or step == cfg.steps or stopping:
                        save_checkpoint(ckpt_dir / "last.pt", model, optimizer, step, cfg)
                        if step % cfg.checkpoint_every == 0:
                            save_checkpoint(ckpt_dir / f"step-{step:07d}.pt", model, optimizer, step, cfg)
                if progress:
                    progress(row)
                if step >= cfg.steps or interrupted.set or stopping:
                    break
    except Exception:
        if not interrupted.set:  # a real error; an interrupted loader's workers also end here
            raise
    finally:
        interrupted.restore()
        if world > 1 and dist.is_initialized():
            dist.destroy_process_group()
    if interrupted.set:
        if master and step > start:  # whole steps only: Ctrl-C is honoured between steps
            save_checkpoint(ckpt_dir / "last.pt", model, optimizer, step, cfg)
        raise KeyboardInterrupt
    return row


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

