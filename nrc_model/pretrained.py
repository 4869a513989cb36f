"""Foreign weights for the encoder: a ResNet34 in torchvision's layout (the ``.pth`` state dict
users download, or the same tensors as safetensors) or a MoCo run's checkpoint (its query
encoder), mapped onto nrc's encoder (encoder.py), whose conv1 and layer1..3 are a ResNet34's.

torchvision names the stem ``conv1`` / ``bn1`` and a block's shortcut ``downsample``; nrc's
encoder names them ``conv1.0`` / ``conv1.1`` and ``down`` (its own checkpoints keep those
names). layer4 and the classifier (``fc``), which the encoder does not have, are ignored, and
so is everything outside the backbone of a MoCo checkpoint (the key encoder, the queue, the
predictor). Files are read with ``torch.load(weights_only=True)``: tensors and containers
only, never code.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import torch

from nrc_data.run.fileio import loads_json
from nrc_model.divergence import first_unfit
from nrc_model.encoder import SpatialEncoder

RESNET34 = (64, (3, 4, 6))  # (width, blocks of layer1..3) of the encoder that takes a ResNet34's weights
# Where the backbone's keys start in a file, in the order tried: torchvision's own state dict,
# one saved from under DDP, MoCo v1/v2 (the query encoder), MoCo v3 and other self-supervised
# runs (the base encoder, the backbone).
PREFIXES = ("", "module.", "module.encoder_q.", "encoder_q.", "module.base_encoder.", "base_encoder.",
            "module.backbone.", "backbone.")
ENCODER_GROUPS = ("conv1", "bn1", "layer1", "layer2", "layer3")  # torchvision's groups the encoder takes
# safetensors' dtype names (the format's header), as torch's dtypes
SAFETENSORS_DTYPES = {"F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
                      "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8,
                      "U8": torch.uint8, "BOOL": torch.bool}


def read_weights(path: Path):
    """What the file at ``path`` holds: a ``.safetensors`` file's tensors by name, or what
    ``torch.load(weights_only=True)`` gives; ValueError naming the file when it cannot."""
    if path.suffix == ".safetensors":
        return read_safetensors(path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for a file that is not one of its own
        refused = re.search(r"Unsupported global: GLOBAL (\S+)", str(e))
        if refused:
            raise ValueError(f"{path}: holds {refused.group(1)} objects, and foreign weights are loaded with "
                             "torch.load(weights_only=True) (tensors and containers only): save its state dict "
                             "alone") from None
        reason = re.search(r"WeightsUnpickler error: (.*)", " ".join(str(e).split()))
        detail = reason.group(1).split(" Check the documentation")[0] if reason else str(e) or type(e).__name__
        raise ValueError(f"{path}: not a readable weights file ({detail[:200]})") from None


def read_safetensors(path: Path) -> dict[str, torch.Tensor]:
    """The tensors of a safetensors file, read here rather than by the safetensors package (no
    dependency for a format this plain): an unsigned 8-byte little-endian header length N, N
    bytes of JSON ({name: {"dtype", "shape", "data_offsets": [begin, end]}}, and an optional
    "__metadata__"), then the tensors' little-endian bytes, offsets counted from the header's end."""
    data = bytearray(path.read_bytes())
    try:
        n = int.from_bytes(data[:8], "little")
        if len(data) < 8 or 8 + n > len(data):
            raise ValueError(f"a header of {n} bytes in a file of {len(data)}")
        header = loads_json(bytes(data[8:8 + n]))
        if not isinstance(header, dict):
            raise ValueError("its header is not a JSON object")
        body = memoryview(data)[8 + n:]
        return {name: _safetensor(name, entry, body) for name, entry in header.items() if name != "__metadata__"}
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a readable safetensors file ({e})") from None


def _safetensor(name: str, entry: dict, body: memoryview) -> torch.Tensor:
    dtype = SAFETENSORS_DTYPES.get(entry["dtype"])
    if dtype is None:
        raise ValueError(f"tensor {name!r} has dtype {entry['dtype']}, which nrc does not read")
    shape, (begin, end) = [int(d) for d in entry["shape"]], entry["data_offsets"]
    size = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
    if not 0 <= begin <= end <= len(body) or end - begin != size:
        raise ValueError(f"tensor {name!r} of shape {tuple(shape)} lies at bytes {begin}..{end} of {len(body)}")
    if size == 0:
        return torch.zeros(shape, dtype=dtype)
    return torch.frombuffer(body[begin:end], dtype=dtype).reshape(shape)


def state_dict_in(loaded, path: Path) -> dict:
    """The state dict a loaded file holds: the file's dict of tensors itself, or the one under
    "state_dict" (MoCo's checkpoints, and most training scripts')."""
    if isinstance(loaded, dict) and isinstance(loaded.get("state_dict"), dict):
        loaded = loaded["state_dict"]
    if not isinstance(loaded, dict) or not any(torch.is_tensor(v) for v in loaded.values()):
        what = type(loaded).__name__ if not isinstance(loaded, dict) else "a dict without tensors"
        raise ValueError(f"{path}: not a state dict (a dict of named tensors, or a checkpoint holding one "
                         f"under 'state_dict'): it holds {what}")
    return loaded


def backbone_prefix(state: dict, path: Path) -> str:
    """The first of PREFIXES under which ``state`` holds a ResNet's ``conv1.weight``."""
    for prefix in PREFIXES:
        if prefix + "conv1.weight" in state:
            return prefix
    raise ValueError(f"{path}: not a ResNet34 in torchvision's layout: no 'conv1.weight' at the top or under "
                     f"{', '.join(repr(p) for p in PREFIXES if p)}")


def torchvision_name(name: str) -> str:
    """torchvision's ResNet name of the encoder's tensor ``name`` (conv1.0 is conv1, conv1.1 is
    bn1, a block's down is its downsample; the layers' names are the same)."""
    if name.startswith("conv1.0."):
        return "conv1." + name.removeprefix("conv1.0.")
    if name.startswith("conv1.1."):
        return "bn1." + name.removeprefix("conv1.1.")
    return name.replace(".down.", ".downsample.")


def load_resnet34(encoder: SpatialEncoder, loaded, path: Path) -> str:
    """Copy a ResNet34's conv1 and layer1..3 from ``loaded`` (what ``read_weights`` read from
    ``path``) into ``encoder``; return the line saying what was loaded and what ignored.
    ValueError naming the file for an encoder that is not a ResNet34's, a missing key (a
    BatchNorm's num_batches_tracked may be: older files lack it, and eval does not use it), the
    first tensor of another shape, or one that is not finite or past its bound (divergence.py)."""
    state = state_dict_in(loaded, path)  # what the file is comes first, then whether it fits
    prefix = backbone_prefix(state, path)
    width, blocks = encoder.cfg.width, tuple(encoder.cfg.blocks)
    if (width, blocks) != RESNET34:
        raise ValueError(f"{path}: a ResNet34's weights fit only an encoder of width 64 and blocks (3, 4, 6), as the "
                         f"paper preset's; this model's has width {width} and blocks {blocks}")
    own = encoder.state_dict()
    taken = {}
    for name, mine in own.items():
        key = prefix + torchvision_name(name)
        if key not in state:
            if name.endswith("num_batches_tracked"):
                continue
            raise ValueError(f"{path}: no {key!r}, which a ResNet34 has (for the encoder's {name!r})")
        theirs = state[key]
        if not torch.is_tensor(theirs) or theirs.shape != mine.shape:
            found = tuple(theirs.shape) if torch.is_tensor(theirs) else type(theirs).__name__
            raise ValueError(f"{path}: {key!r} is {found} in the file; the encoder's {name!r} is {tuple(mine.shape)}")
        unfit = first_unfit([(key, theirs)])  # not finite, or past a bound train holds weights to
        if unfit:
            raise ValueError(f"{path}: {unfit}")
        taken[key] = name
    ignored = _ignored_groups(state, prefix, taken, path)
    encoder.load_state_dict({**own, **{name: state[key].to(own[name].dtype) for key, name in taken.items()}})
    where = f"keys under {prefix!r}" if prefix else "torchvision's layout"
    return (f"{path}: loaded {len(taken)} tensors of a ResNet34 ({where}) into the encoder's conv1 and layer1-3; "
            f"ignored {', '.join(ignored) or 'nothing'}")


def _ignored_groups(state: dict, prefix: str, taken: dict, path: Path) -> list[str]:
    """The groups of the keys not taken, in the file's order (a backbone's layer4, fc; outside
    it, e.g. module.encoder_k, module.queue); ValueError for a key of conv1 or layer1..3 that a
    ResNet34 does not have (another architecture whose first keys happened to fit)."""
    groups: list[str] = []
    for key in state:
        if key in taken:
            continue
        if key.startswith(prefix):
            group = key[len(prefix):].split(".")[0]
            if group in ENCODER_GROUPS:
                raise ValueError(f"{path}: {key!r} is not a ResNet34's (the encoder has no place for it)")
            group = prefix + group
        else:
            parts = key.split(".")
            group = ".".join(parts[:2] if parts[0] == "module" else parts[:1])
        if group not in groups:
            groups.append(group)
    return groups
