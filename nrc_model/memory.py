"""The memory a training step needs, estimated from the config before anything is allocated,
and the memory there is: train refuses a step that cannot fit in one line, instead of being
killed by the OOM killer or tracing back from an allocation.

The estimate counts the dominant terms, in float32 values of 4 bytes (python integers: a size
past any machine's stays a number), each what the forward pass keeps for the backward pass
(counted by torch's saved-tensor hooks on models of several widths):

- the sample points: B R (S + S') points decoded, S = ``render.coarse`` in the coarse pass and
  S' = coarse + fine in the fine pass (both passes' graphs are kept), each keeping about 2 D
  values (the feature sampled, its assigned code; D = 8 w), 5 D + 2.5 V more with the
  variation module (its input, output and hidden layers), 3 K (distances, softmax and
  one-hot over at most K = ``max_codes`` codes), (1 + 2.5 blocks) Hd (the decoder's layers)
  and 6 F + 30 (positional encoding, projection, compositing); the what-if decode of the
  next code's points (model.py), a share of them that depends on the data, aside;
- the encoder's activations, per pair: 14 w + 24 values a pixel at H/2 x W/2 (the input, the
  stem, the feature map the points sample), and 4 a block at its layer's width and
  resolution;
- the batch: 6 H W + 11 R values a pair (source and target images, the rays);
- the weights P, four times: weights, gradients and Adam's two moments.

At the step's peak, in the backward pass, the activations' gradients are held beside them:
the activations count 1.5 times (``AT_PEAK``). Measured against the peak resident memory a
step adds on the CPU (tests/nrc_model/test_memory.py: 1.0 and 1.3 times it, on a step of
sample points and one of the encoder), the estimate is within a factor of 2 either way.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from decimal import Decimal

from nrc_model.configs import ModelConfig

FLOAT = 4  # bytes
AT_PEAK = 3  # halves: the activations at the step's peak, over what the forward pass saves for the backward


@dataclass(frozen=True)
class StepMemory:
    """The terms of a training step's memory, in bytes."""

    points: int
    encoder: int
    batch: int
    weights: int

    @property
    def total(self) -> int:
        return self.points + self.encoder + self.batch + self.weights


def step_memory(model: ModelConfig, batch: int, rays: int, image: tuple[int, int]) -> StepMemory:
    """The memory a training step of ``batch`` pairs of ``rays`` rays each, on (H, W) =
    ``image`` images, needs with the model of config ``model`` (the module's docstring)."""
    enc, dec, var, render = model.encoder, model.decoder, model.variation, model.render
    d = enc.out_channels
    samples = render.coarse + (render.coarse + render.fine if render.fine else 0)
    variation = 5 * d + 5 * var.hidden // 2 if var.enabled else 0
    per_point = (2 * d + 3 * model.codebook.max_codes + variation + (2 + 5 * dec.blocks) * dec.hidden // 2
                 + 6 * dec.frequencies + 30)
    h, w = image
    pixels = (h // 2) * (w // 2)  # conv1's resolution; each layer below it has a quarter of its pixels
    per_pair = (14 * enc.width + 24) * pixels + sum(4 * enc.width * 2**i * blocks * pixels // 4 ** (i + 1)
                                                    for i, blocks in enumerate(enc.blocks))
    return StepMemory(points=AT_PEAK * FLOAT * batch * rays * samples * per_point // 2,
                      encoder=AT_PEAK * FLOAT * batch * per_pair // 2,
                      batch=FLOAT * batch * (6 * h * w + 11 * rays),
                      weights=4 * FLOAT * parameters(model))


def parameters(model: ModelConfig) -> int:
    """About how many weights the model of config ``model`` has: the encoder's conv1 and 3x3
    convolutions (two in a block, 9 c^2 each at its layer's width c; the first of layer2 and
    layer3 takes c/2 channels, with a 1x1 shortcut: 14 c^2), the codebook's codes, the
    variation module's and the decoder's layers (biases and batch norms aside)."""
    enc, dec, var = model.encoder, model.decoder, model.variation
    d = enc.out_channels
    widths = [enc.width * 2**i for i in range(3)]
    encoder = (147 * enc.width + sum(18 * c * c * blocks for c, blocks in zip(widths, enc.blocks))
               - 4 * (widths[1] ** 2 + widths[2] ** 2))
    inputs = 3 + 6 * dec.frequencies + (3 if dec.view_dirs else 0)
    decoder = dec.hidden * (inputs + dec.blocks * (d + 2 * dec.hidden) + 4)
    variation = var.hidden * (2 * d + var.hidden + d) if var.enabled else 0
    return encoder + model.codebook.max_codes * d + variation + decoder


def machine_memory(device) -> tuple[int, str]:
    """(bytes, what they are) of the memory a step on ``device`` (a torch.device) runs in: the
    GPU's, or this machine's physical memory."""
    if device.type == "cuda":
        import torch

        return torch.cuda.get_device_properties(device).total_memory, f"{torch.cuda.get_device_name(device)}'s"
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "this machine's"


def check_step_fits(model: ModelConfig, batch: int, rays: int, image: tuple[int, int], device) -> StepMemory:
    """The step's ``step_memory``; ValueError in one line, saying the estimate and the memory,
    where it needs more than the memory of ``device``."""
    need = step_memory(model, batch, rays, image)
    have, whose = machine_memory(device)
    if need.total > have:
        h, w = image
        render = model.render
        samples = f"{render.coarse} coarse + {render.fine} fine" if render.fine else f"{render.coarse}"
        raise ValueError(
            f"a training step needs about {size(need.total)}, more than {whose} {size(have)} of memory "
            f"(`batch_size` {batch} x `rays` {rays} x {samples} samples a ray: {size(need.points)}; "
            f"the encoder on {w} x {h} images: {size(need.encoder)}; the batch: {size(need.batch)}; "
            f"the weights with their gradients and Adam's moments: {size(need.weights)})")
    return need


def size(n: int) -> str:
    """Bytes as a person reads them: 1.2 TB, 24 GB, 310 MB (powers of 1000); from 1000 EB on,
    in bytes as a power of ten (exact: past a float's range too)."""
    units = ("B", "kB", "MB", "GB", "TB", "PB", "EB")
    power = (len(str(n)) - 1) // 3
    if power >= len(units):
        return f"{Decimal(n):.2e} B"
    return f"{n / 1000**power:.3g} {units[power]}"
