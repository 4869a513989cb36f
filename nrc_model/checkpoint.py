"""The checkpoint: an explicit dict, written atomically, read back with its keys and types
checked. Version 1 holds: version, model (the state dict), optimizer (Adam's), model_config,
train_config (the TrainConfig as a dict), step, rng (each rank's random generators) and stream
(where the loader's stream stands: ``PairLoader.state_dict``; older checkpoints lack it)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from nrc_data.run.fileio import atomic_path
from nrc_model.configs import ModelConfig, RunSettings, TrainConfig
from nrc_model.distributed import restore_rng
from nrc_model.divergence import first_unfit
from nrc_model.model import NRC
from nrc_model.pretrained import load_resnet34, read_weights

CHECKPOINT_VERSION = 1
# What load_checkpoint requires, and of what type; "rng" (a list) too is saved, but checkpoints
# older than it lack it (a resume from one reseeds from seed, rank and step).
CHECKPOINT_KEYS = {"model": dict, "optimizer": dict, "model_config": dict, "train_config": dict, "step": int}


def save_checkpoint(path: Path, model: NRC, optimizer, step: int, cfg: TrainConfig, rng: list[dict],
                    stream: dict | None = None) -> None:
    """``rng``: each rank's ``rng_state``, by rank (rank 0's alone when the others' are not at hand);
    ``stream``: the loader's state after ``step``. OSError in one line naming ``path`` where it
    cannot be written (a full disk), the file there before left as it was."""
    state = {
        "version": CHECKPOINT_VERSION,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "model_config": model.cfg.to_dict(),
        "train_config": dataclasses.asdict(cfg),
        "step": step,
        "rng": rng,
        "stream": stream,
    }
    try:
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            torch.save(state, f)  # through Python's file: a full disk is OSError(ENOSPC), not torch's C++ trace
    except OSError as e:
        raise OSError(f"{path}: cannot write the checkpoint ({e.strerror or e}); nothing there was replaced") from None


def load_checkpoint(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such checkpoint")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # torch raises several types for a damaged file
        raise ValueError(f"{path}: not a readable checkpoint ({e})") from None
    return checked_checkpoint(state, path)


def run_settings(path: Path) -> RunSettings:
    """The settings the checkpoint at ``path`` was trained with, which a resume of its run goes
    on with (configs.resolve_config takes them)."""
    state = load_checkpoint(path)
    return RunSettings.recorded(state["train_config"], state["model_config"], str(path))


def is_nrc_checkpoint(state) -> bool:
    """Does a loaded file look like an nrc checkpoint (rather than foreign weights)?"""
    # its version and any of its keys: one that lacks the others is an incomplete checkpoint, not foreign weights
    return isinstance(state, dict) and "version" in state and any(key in state for key in CHECKPOINT_KEYS)


def checked_checkpoint(state, path: Path) -> dict:
    """The checkpoint ``state`` loaded from ``path``, its keys and types checked (and the
    buffers of older versions renamed); ValueError naming the file for what does not fit."""
    if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: not an nrc checkpoint (version {CHECKPOINT_VERSION})")
    missing = [key for key in CHECKPOINT_KEYS if key not in state]
    if missing:
        raise ValueError(f"{path}: not a complete nrc checkpoint (no {', '.join(missing)})")
    kinds = {**CHECKPOINT_KEYS, "rng": list, "stream": (dict, type(None))}
    wrong = [key for key, kind in kinds.items() if key in state and not isinstance(state[key], kind)]
    if wrong or isinstance(state["step"], bool) or state["step"] < 0:
        bad = ", ".join(f"{key} {type(state[key]).__name__}" for key in wrong) or f"step {state['step']!r}"
        raise ValueError(f"{path}: not a valid nrc checkpoint ({bad})")
    model = state["model"]
    if "codebook.active_seen" in model:  # the buffer's name in the first checkpoints
        model["codebook.drawn"] = model.pop("codebook.active_seen")
    # train never saves such weights (divergence.py): a file that holds them was damaged or
    # diverged, and would evaluate to made-up scores or start a run that fails at its first step
    unfit = first_unfit(model.items())
    if unfit:
        raise ValueError(f"{path}: not a usable checkpoint: its {unfit}")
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


def load_encoder(model: NRC, path: Path) -> str:
    """Start ``model``'s encoder from the file at ``path``: an nrc checkpoint's encoder, or a
    ResNet34's weights (pretrained.py); return the line that says what was loaded. ValueError
    naming the file when it cannot be read or does not fit. The file is read with
    ``torch.load(weights_only=True)`` (an nrc checkpoint holds only tensors and containers)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path}: is a folder, not a weights file (an nrc checkpoint, or a ResNet34's .pth or "
                         ".safetensors)")
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    loaded = read_weights(path)
    if not is_nrc_checkpoint(loaded):
        return load_resnet34(model.encoder, loaded, path)
    init = checked_checkpoint(loaded, path)
    encoder = {k.removeprefix("encoder."): v for k, v in init["model"].items() if k.startswith("encoder.")}
    try:
        model.encoder.load_state_dict(encoder)
    except RuntimeError as e:
        raise ValueError(f"{path}: its encoder does not fit this config ({state_dict_error(e)})") from None
    line = f"{path}: loaded the encoder of an nrc checkpoint at step {init['step']} ({len(encoder)} tensors)"
    trained = init["model_config"].get("encoder", {}).get("input_norm", "symmetric")
    if trained != model.cfg.encoder.input_norm:  # allowed (a choice to try), but said
        line += f"; it was trained on {trained} inputs, this model takes {model.cfg.encoder.input_norm}"
    return line


def state_dict_error(e: Exception) -> str:
    """torch's load_state_dict error on one line, with the keys that do not fit."""
    return " ".join(line.strip() for line in str(e).splitlines())[:300]
