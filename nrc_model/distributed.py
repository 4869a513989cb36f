"""Where training runs: the device, this process's rank in a torchrun job (and the process
group), and the random generators each rank draws from."""

from __future__ import annotations

import os

import torch
import torch.distributed as dist

from nrc_data.run.errors import ConfigError


def setup_device(device: str) -> tuple[torch.device, int, int]:
    """(device, rank, world size) for ``device`` (auto, cpu or cuda); joins the process group
    when run under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    want_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device", "cuda: no CUDA device here")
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


def gather_rng(device: torch.device, world: int) -> list[dict]:
    """Every rank's ``rng_state``, by rank (all ranks must call it together)."""
    if world == 1:
        return [rng_state(device)]
    states = [None] * world
    dist.all_gather_object(states, rng_state(device))
    return states


def any_rank(flag: torch.Tensor, world: int) -> torch.Tensor:
    """``flag`` (float flags, 1 for yes, of any shape) set where it is set on any rank: the ranks
    agree on whether to stop (all ranks must call it together; one collective, no host sync)."""
    if world > 1:
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    return flag


def teardown(world: int) -> None:
    """Leave the process group, if this run joined one."""
    if world > 1 and dist.is_initialized():
        dist.destroy_process_group()
