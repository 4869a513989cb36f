"""The order of a shuffled epoch, and where a stream stands in it.

An epoch is a permutation of the split's pairs that depends on (seed, epoch) alone, cut into
global batches of ``batch_size x world`` pairs (the last partial one dropped); rank r takes the
r-th slice of each global batch, and DataLoader workers only share the reading (worker w of W
makes global batches w, w + W, ..., which the DataLoader hands out round robin: in order). So
the pairs a step sees do not depend on the workers, the world size (for one global batch size)
or on where a run was resumed.

Pairs are numbered in the catalog's order (shards in order, samples in shard order). The
permutation is a full one where every pair can be read by offset (local shards); where shards
can only be read whole (a stream that cannot seek), ``block`` shards at a time: the shards
permuted, then the pairs of each run of ``block`` shards permuted among themselves.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, fields
from typing import Sequence

import numpy as np

from nrc_data.run.errors import DatasetError

SAMPLINGS = ("exact", "resample")


def epoch_order(seed: int, epoch: int, counts: Sequence[int], block: int | None = None) -> np.ndarray:
    """(N,) int64: the pairs of epoch ``epoch`` in the order they are read, as indices into the
    catalog's numbering (``counts``: the pairs of each shard, N their sum). ``block`` None: a
    permutation of all N; else shards permuted and the pairs of each ``block`` consecutive
    shards of that order permuted among themselves."""
    rng = np.random.default_rng([seed, epoch])
    counts = np.asarray(counts, np.int64)
    if block is None:
        return rng.permutation(int(counts.sum()))
    firsts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    shards = rng.permutation(len(counts))
    parts = []
    for start in range(0, len(shards), block):
        group = shards[start:start + block]
        pairs = np.concatenate([np.arange(firsts[s], firsts[s] + counts[s]) for s in group])
        parts.append(rng.permutation(pairs))
    return np.concatenate(parts) if parts else np.zeros(0, np.int64)


def rank_slice(order: np.ndarray, batch: int, rank: int, batch_size: int, world: int) -> np.ndarray:
    """The pairs of global batch ``batch`` that rank ``rank`` of ``world`` takes: its slice of
    ``batch_size`` pairs."""
    first = batch * batch_size * world + rank * batch_size
    return order[first:first + batch_size]


class PairGenerator:
    """A random generator per pair, keyed by (seed, epoch, pair index): what is drawn for a
    pair (its rays) depends on nothing else, not on the reader or what it read before. One
    generator, its state set from a hash of the key for each pair (a fresh Generator costs
    ~50 us, 10% of a pair's decoding; setting the state ~7 us)."""

    def __init__(self, seed: int, epoch: int):
        self.prefix = f"{seed},{epoch},".encode()
        self.rng = np.random.Generator(np.random.PCG64(0))

    def __call__(self, index: int) -> np.random.Generator:
        digest = hashlib.blake2b(self.prefix + str(index).encode(), digest_size=32).digest()
        state, inc = int.from_bytes(digest[:16], "little"), int.from_bytes(digest[16:], "little") | 1
        self.rng.bit_generator.state = {"bit_generator": "PCG64", "state": {"state": state, "inc": inc},
                                        "has_uint32": 0, "uinteger": 0}
        return self.rng


@dataclass(frozen=True)
class StreamState:
    """Where a shuffled stream stands: the whole of it, nothing that depends on the workers or
    the world size. ``batches``: the global batches of ``epoch`` consumed (counted by the
    batches handed to the training loop, not by what workers prefetched)."""

    seed: int
    epoch: int
    batches: int
    global_batch: int
    sampling: str
    shuffle_block: int | None
    pairs: int
    manifest_sha256: str | None

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, state: dict, where: str) -> "StreamState":
        names = {f.name for f in fields(cls)}
        if not isinstance(state, dict) or set(state) != names:
            raise DatasetError(f"{where}: not a loader state (expected the keys {', '.join(sorted(names))})")
        return cls(**state)

    def check_resumes(self, now: "StreamState", where: str) -> None:
        """DatasetError in one line unless a stream set up as ``now`` continues this one: the
        same data, seed and order settings (its position aside)."""
        for name in ("manifest_sha256", "pairs", "seed", "sampling", "shuffle_block", "global_batch"):
            was, is_ = getattr(self, name), getattr(now, name)
            if was != is_:
                raise DatasetError(f"{where}: cannot resume its data stream: its {name} was {was}, now {is_}"
                                   + _HINTS.get(name, ""))


_HINTS = {
    "manifest_sha256": " (other shards)",
    "pairs": " (other shards)",
    "global_batch": " (the global batch is the batch size per rank x the world size: keep their product)",
}
