"""Whether a model's state is one a run can go on from, and when a training run has diverged,
why. A state is sane when each of its floating tensors is finite and within its bound (|x|, by
the tensor's state-dict name):

- a weight: ``MAX_WEIGHT`` (1e3). Adam moves a weight by about its learning rate a step, so a
  healthy run stays far below: the paper preset's 300k steps at 1e-4 move one by ~30 at most
  (measured: 4.3 at most after the tiny preset's 300 steps, in codebook.codes).
- a BatchNorm statistic (``running_mean``, ``running_var``): ``MAX_STATISTIC`` (1e6), the
  variance of activations of 1e3 (a weight's bound): batch norm feeds every layer unit-variance
  inputs, so its statistics are those of a layer's outputs (measured: 1.6 at most after the
  tiny preset's 300 steps; at lr 10, 2e6 at step 2 with the weights below 30, 2e10 by step 40).
- the codebook's score s: none (a gate's position, of the scale max_codes^2 / lambda, bounded
  by the loss's penalty on it).

Train checks the state every step (one reduction per tensor, read with the loss) and every
file of weights it starts from (``init_from``, a resumed checkpoint), so before each step the
state was sane: a step that leaves it otherwise diverged there, and ``divergence`` says what
went wrong (the data, a fixed encoder's features, or the optimizer's step, where a smaller
learning rate helps).
"""

from __future__ import annotations

import math
from typing import Iterable

import torch

MAX_WEIGHT = 1e3
MAX_STATISTIC = 1e6
STATISTICS = ("running_mean", "running_var")  # BatchNorm's buffers: the model's floating buffers
UNBOUNDED = ("codebook.score",)


def bound(name: str) -> float:
    """The largest |x| the tensor of state-dict name ``name`` may hold."""
    if name in UNBOUNDED:
        return math.inf
    return MAX_STATISTIC if name.rsplit(".", 1)[-1] in STATISTICS else MAX_WEIGHT


def past_bound(name: str, largest: float) -> str:
    """What is wrong with tensor ``name`` whose largest |x| is ``largest`` (NaN: it holds a
    NaN): "reaches 2.1e+06 (past 1e+06, a BatchNorm statistic's bound)", "holds NaN or
    infinite values"; "" where nothing is."""
    if not math.isfinite(largest):
        return "holds NaN or infinite values"
    limit = bound(name)
    if largest <= limit:
        return ""
    kind = "a BatchNorm statistic's" if limit == MAX_STATISTIC else "a weight's"
    return f"reaches {largest:.4g} (past {limit:g}, {kind} bound)"


def first_unfit(state: Iterable[tuple[str, torch.Tensor]]) -> str | None:
    """The first of the named tensors ``state`` (a state dict's items) that is not finite or
    is past its bound, with what is wrong ("'encoder.conv1.0.weight' reaches 1e+30 (past 1000,
    a weight's bound)"); None when all are sane."""
    for name, tensor in state:
        if torch.is_tensor(tensor) and tensor.is_floating_point() and tensor.numel():
            problem = past_bound(name, float(tensor.detach().abs().max()))
            if problem:
                return f"{name!r} {problem}"
    return None


class StateBounds:
    """A model's floating state tensors (its state dict's, by name) and their bounds, for the
    check on the device every step: no host sync of its own."""

    def __init__(self, model: torch.nn.Module):
        named = [(n, t) for n, t in model.state_dict(keep_vars=True).items() if t.is_floating_point()]
        self.names = [n for n, _ in named]
        self.tensors = [t for _, t in named]  # updated in place by Adam and batch norm: the same objects every step
        device = self.tensors[0].device
        self.limits = torch.tensor([bound(n) for n in self.names], device=device)

    def largest(self) -> torch.Tensor:
        """(N,) the largest |x| of each tensor (NaN for one holding a NaN)."""
        return torch.stack(torch._foreach_norm([t.detach() for t in self.tensors], math.inf))

    def unfit(self, largest: torch.Tensor) -> torch.Tensor:
        """0-dim bool: is any tensor of ``largest`` (as ``largest`` gives) past its bound or NaN?"""
        return (~(largest <= self.limits)).any()

    def first(self, largest: torch.Tensor) -> tuple[str, str] | None:
        """(name, what is wrong) of the first tensor past its bound in ``largest``; None if none
        is (a host sync: for the message only)."""
        for name, value in zip(self.names, largest.tolist()):
            problem = past_bound(name, value)
            if problem:
                return name, problem
        return None


def divergence(loss: float, unfit: tuple[str, str] | None, batch: dict, features: float | None) -> tuple[str, bool]:
    """What went wrong at a step that diverged, and whether the optimizer's step did it (then a
    smaller learning rate may help). ``loss``: the step's; ``unfit``: the first tensor out of
    bounds after it (``StateBounds.first``); ``batch``: its batch; ``features``: the largest |x|
    of the encoder's features on it where the encoder was held fixed, else None. The state
    was sane before the step, so what left it otherwise was, in this order: the batch (a
    value not finite), a fixed encoder's features past a weight's bound (codes are seeded from
    features, and take their size), or the step's update."""
    if not math.isfinite(loss):
        symptom = f"the loss is {loss}"
    elif unfit is not None:
        symptom = " ".join(unfit)
    else:
        return "the loss or the weights diverged on another rank", False
    spoiled = non_finite_inputs(batch)
    if spoiled:
        return f"{symptom}, from a batch that is not finite: {spoiled}", False
    if features is not None and not features <= MAX_WEIGHT:
        return (f"{symptom}, from the encoder's features, which reach {features:.4g} on this batch: held fixed in "
                f"eval mode (`freeze_encoder_steps`), the encoder normalises with BatchNorm statistics that do not fit "
                f"these images (a random encoder's, or one trained on other images: see `init_from`)"), False
    return symptom, True


def non_finite_inputs(batch: dict) -> str:
    """Which of the batch's tensors hold a value that is not finite, and in which of its pairs
    ("rays_o, rays_d of pair p000000003 (train/pairs-000000.tar)"); "" where none does."""
    fields = [name for name, v in batch.items() if torch.is_tensor(v) and v.is_floating_point()
              and not bool(v.isfinite().all())]
    if not fields:
        return ""
    rows = sorted({int(i) for name in fields for i in
                   (~batch[name].isfinite()).reshape(len(batch[name]), -1).any(-1).nonzero().flatten()})
    keys, urls = batch.get("__key__"), batch.get("__url__")
    pairs = ", ".join(f"{keys[i]} ({urls[i]})" if keys and urls else f"row {i}" for i in rows[:3])
    more = f" and {len(rows) - 3} more" if len(rows) > 3 else ""
    holds = "holds" if len(fields) == 1 else "hold"
    return f"{', '.join(fields)} of pair{'s' if len(rows) > 1 else ''} {pairs}{more} {holds} NaN or infinite values"
