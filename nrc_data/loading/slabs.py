"""Batch buffers ("slabs"): pairs are decoded into reusable buffers, which are then converted
into the documented batch types.

A slab holds one batch's fields as decoded: each field's stored values (images (B, H, W, 3)
uint8, maps (B, H, W) uint16, a map of C channels (B, H, W, C)), cameras float32, rays. Their
batch types and shapes are the field table's (contract/fields.py). It is allocated once and reused: allocating, page-faulting and zeroing
fresh memory for each batch (~12 MB at 128 px for 16 pairs, ~1 ms per 3 MB in shared memory)
cost a DataLoader worker as much as decoding. In a worker the slabs lie in shared memory
(``SlabRing(shared=True)``): the worker only parses and decodes each pair into its row (the
loader's ``decode_into_slabs``; ``store_row`` copies what is not decoded in place), and the
main process converts the batch out of the slab (``SlabReader``) and hands the slab back.
"""

from __future__ import annotations

import os
from typing import Iterable

import numpy as np
import torch

from nrc_data.contract.fields import FIELDS, PAIR_FIELDS, Field
from nrc_data.run.errors import DatasetError

# --- converting to the documented types --------------------------------------------------------


def _converter(field: Field | None, compact: bool):
    """``convert(slab, out)``: a slab's stored values of ``field`` (B, H, W) or (B, H, W, C) into
    the batch's ``out`` (B, H, W) or (B, C, H, W), in one pass over the whole batch (row by row
    measured 1.4x slower): (stored - zero) * scale, or for a compact batch or a field without a
    scale, the stored values cast. None for a field not in the table (cameras, rays): copied."""
    first = field is not None and field.channels > 1
    scale = None if field is None or compact or field.scale is None else np.float32(field.scale)
    zero = np.float32(field.zero) if scale is not None and field.zero else None  # float32: uint16 - zero would wrap

    def convert(slab: np.ndarray, out: np.ndarray) -> None:
        values = slab.transpose(0, 3, 1, 2) if first else slab
        if scale is None:
            np.copyto(out, values, casting="unsafe")
        elif zero is None:
            np.multiply(values, scale, out=out, casting="unsafe")
        else:
            np.subtract(values, zero, out=out, casting="unsafe")
            np.multiply(out, scale, out=out)
    return convert


def _batch_layout(name: str, first: np.ndarray, compact: bool) -> tuple[tuple, torch.dtype, object]:
    """Per-pair shape, batch dtype and converter of a decoded field (the table's, for a field
    of it: channels first; the batch's type, or in a compact batch the stored one)."""
    field = PAIR_FIELDS.get(name)
    convert = _CONVERTERS[field, compact] if field is not None else _COPY
    if field is None:
        return first.shape, torch.from_numpy(first[:0]).dtype, convert
    shape = first.shape if field.channels == 1 else (first.shape[2], *first.shape[:2])
    return shape, getattr(torch, field.stored if compact else field.batch), convert


_COPY = _converter(None, False)
_CONVERTERS = {(f, compact): _converter(f, compact) for f in FIELDS.values() for compact in (False, True)}


def convert_slab(slab: dict[str, np.ndarray], compact: bool = False, pin: bool = False,
                 rows: int | None = None) -> dict[str, torch.Tensor]:
    """Batch tensors from a slab's fields (B, ...), converting types on the way as the field
    table says: images (B, 3, H, W) float32 in [0, 1], depth float32 metres, ids int64; ``compact``
    keeps the stored types, images uint8 and maps uint16, channels first (a quarter of the bytes;
    ``expand_compact`` converts). ``pin``:
    page-locked memory, for fast copies to a GPU. ``rows``: the slab's first rows only (a
    short batch)."""
    out = {}
    for name, arrays in slab.items():
        arrays = arrays[:rows]
        shape, dtype, convert = _batch_layout(name, arrays[0], compact)
        tensor = torch.empty((len(arrays), *shape), dtype=dtype, pin_memory=pin)
        convert(arrays, tensor.numpy())
        out[name] = tensor
    return out


def expand_compact(batch: dict) -> dict:
    """A compact batch (see ``make_loader(compact=True)``) in the documented types, on the
    tensors' own device, as the field table says: images to float32 in [0, 1], depth to float32
    metres, ids to int64."""
    out = dict(batch)
    for name, field in PAIR_FIELDS.items():
        if name not in batch:
            continue
        values = batch[name]
        if field.scale is None:
            out[name] = values.to(getattr(torch, field.batch))
            continue
        if values.dtype == torch.uint16:  # read unsigned, through int32 (uint16's arithmetic is sparse)
            values = values.to(torch.int32)
        values = values.to(getattr(torch, field.batch))
        out[name] = (values - field.zero if field.zero else values) * field.scale
    return out


# --- filling slabs ------------------------------------------------------------------------------

def store_row(pair: dict, slab: dict[str, np.ndarray], row: int, first: str, copied: Iterable[str]) -> None:
    """Copy the fields ``copied`` of a decoded pair into row ``row`` of ``slab`` (the others were
    decoded into it), made for the fields of the batch's first sample ``first`` (a key);
    DatasetError naming both where the pair's fields differ."""
    if len(pair) - 2 != len(slab) or not pair.keys() >= slab.keys():
        missing = sorted(slab.keys() - pair.keys())
        if missing:
            raise mixed_sizes_error(pair, missing[0], "missing", first, slab[missing[0]])
        extra = sorted(pair.keys() - slab.keys() - {"__key__", "__url__"})
        raise DatasetError(f"{pair['__url__']}: sample {pair['__key__']} has {extra[0]}, the batch's first sample {first} not")
    for name in copied:
        a, target = pair[name], slab[name]
        if a.shape != target.shape[1:] or a.dtype != target.dtype:
            raise mixed_sizes_error(pair, name, f"{a.shape} {a.dtype}", first, target)
        target[row] = a


def mixed_sizes_error(sample: dict, name: str, found: str, first: str, target: np.ndarray) -> DatasetError:
    """The error for a pair (or sample) whose field ``name`` is ``found`` (shape and dtype, or
    missing) where the slab ``target`` (B, ...) of the batch's first sample ``first`` differs."""
    return DatasetError(f"{sample['__url__']}: sample {sample['__key__']}: {name} is {found}, in the batch's "
                        f"first sample {first} {target.shape[1:]} {target.dtype}")


class SlabRing:
    """Slabs reused round robin. With ``shared``, they lie in shared memory and ``free``, a
    semaphore the main process releases, counts those it has finished with: the main process
    consumes each worker's batches in order, so the next slab in the ring is the one freed."""

    def __init__(self, size: int, shared: bool = False, free=None):
        self.shared, self.free = shared, free
        self.parent = os.getppid()
        self.tensors: list[dict[str, torch.Tensor] | None] = [None] * size
        self.arrays: list[dict[str, np.ndarray] | None] = [None] * size
        self.layouts: list[dict | None] = [None] * size  # of each slab: field -> (shape, dtype)
        self.unsent: set[int] = set()
        self.next = 0

    def acquire(self, first: dict, batch_size: int) -> tuple[int, dict[str, np.ndarray]]:
        """The next slab, (re)allocated for the fields of ``first`` (a decoded pair) unless it
        has them already: its slot and its arrays (B, ...)."""
        if self.free is not None:
            while not self.free.acquire(timeout=1.0):
                if os.getppid() != self.parent:  # the main process died: do not wait forever
                    raise SystemExit(0)
        slot, self.next = self.next, (self.next + 1) % len(self.arrays)
        fields = {name: a for name, a in sorted(first.items()) if not name.startswith("__")}
        layout = {name: ((batch_size, *a.shape), a.dtype) for name, a in fields.items()}
        arrays = self.arrays[slot]
        if self.layouts[slot] != layout:
            self.layouts[slot] = layout
            tensors = {name: torch.empty(shape, dtype=torch.from_numpy(fields[name][:0]).dtype)
                       for name, (shape, _) in layout.items()}
            if self.shared:
                tensors = {name: t.share_memory_() for name, t in tensors.items()}
                self.unsent.add(slot)
            self.tensors[slot] = tensors
            self.arrays[slot] = arrays = {name: t.numpy() for name, t in tensors.items()}
        return slot, arrays

    def hand_over(self, slot: int) -> dict[str, torch.Tensor] | None:
        """The slab's tensors, to send to the main process the first time (by file descriptor);
        None once it has them."""
        if slot in self.unsent:
            self.unsent.discard(slot)
            return self.tensors[slot]
        return None


class SlabReader:
    """The main process's side of the workers' rings: converts each batch out of its slab into
    ordinary tensors of the documented types, then frees the slab for its worker."""

    def __init__(self, free: list, compact: bool, pin: bool):
        self.free, self.compact, self.pin = free, compact, pin
        self.slabs: dict[tuple[int, int], dict[str, np.ndarray]] = {}

    def read(self, batch: dict) -> dict:
        worker, slot, tensors = batch.pop("__worker__"), batch.pop("__slot__"), batch.pop("__slab__")
        if tensors is not None:
            self.slabs[worker, slot] = {name: t.numpy() for name, t in tensors.items()}
        batch.update(convert_slab(self.slabs[worker, slot], self.compact, self.pin, rows=len(batch["__key__"])))
        self.free[worker].release()
        return batch
