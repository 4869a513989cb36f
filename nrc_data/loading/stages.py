"""The loader's reading stages, webdataset style: generators over shard URLs and samples.

Shards resampled with replacement (training) or a reader's block of pairs in order
(evaluation); each shard read whole and split into samples by the lean tar parser, of which
those holding a pair member are the stream (what a manifest counts: a stray README.txt is not
one); ``NothingDecodes`` watches an endless stream for shards that can never deliver a pair.
"""

from __future__ import annotations

import itertools
import random
import warnings
from collections import Counter
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import webdataset as wds

from nrc_data.contract.fields import PAIR_FIELDS, RECORD
from nrc_data.contract.tar import TarFormatError, iter_samples_in
from nrc_data.run.errors import DatasetError

from .cache import RemoteShards, ShardCache
from .prefetch import Prefetch

# A pair field's member may carry any image extension, or none (plain WebDataset tars made
# elsewhere); a sample holding none of these members is no pair.
MEMBER_NAMES = {name: (f"{name}.jpg", f"{name}.png", name) for name in (*PAIR_FIELDS, RECORD)}
PAIR_MEMBERS = frozenset(member for names in MEMBER_NAMES.values() for member in names)


def resampled_shards(urls: Sequence[str], rng: random.Random) -> Iterator[str]:
    """Endless shard URLs, drawn with replacement."""
    while True:
        yield urls[rng.randrange(len(urls))]


class NothingDecodes:
    """Watches an endless (resampled) stream for shards that can never deliver a pair: once every
    one of its shards has been read and found empty, or holding only samples that were skipped
    as corrupt, and no pair was decoded meanwhile, DatasetError (the stream would otherwise skip
    them for ever). Shards do not change, so a key is counted once however often it is read."""

    def __init__(self, urls: Sequence[str]):
        self.urls = set(urls)
        self.decoded = False  # a pair decoded: the stream delivers, watching ends
        self.samples: dict[str, int] = {}  # url -> samples a read of it yields
        self.corrupt: dict[str, set[str]] = {}  # url -> keys skipped as corrupt
        self.dead: set[str] = set()  # shards known to hold no sample that decodes

    def read(self, url: str, samples: int) -> None:
        """A read of ``url`` ended after ``samples`` samples."""
        self.samples[url] = samples
        self._check(url)

    def skipped(self, sample: dict) -> None:
        """``sample`` did not decode."""
        if not self.decoded:
            self.corrupt.setdefault(sample["__url__"], set()).add(sample["__key__"])
            self._check(sample["__url__"])

    def good(self) -> None:
        if not self.decoded:
            self.decoded, self.corrupt = True, {}

    def _check(self, url: str) -> None:
        if self.decoded or url not in self.samples or len(self.corrupt.get(url, ())) < self.samples[url]:
            return
        self.dead.add(url)
        if self.dead >= self.urls:
            named = ", ".join(sorted(self.dead)[:3]) + (", ..." if len(self.dead) > 3 else "")
            what = " decodes; each is empty, damaged or holds only corrupt samples" if self.corrupt else \
                ", each empty or damaged"
            raise DatasetError(f"no sample in any of the {len(self.dead)} shards{what}: {named}")


def read_samples(urls: Iterable[str], watch: NothingDecodes | None = None,
                 remote: RemoteShards | None = None) -> Iterator[dict]:
    """Samples (key, url, field -> bytes) of each shard, read whole and split by a lean tar
    parser (tarfile's costs as much as decoding at 128 px). A damaged shard is reported and
    left after its last good sample. ``watch`` hears how many samples each read yielded;
    the shards of ``remote`` come through its cache (see shard_contents).

    Only samples holding a pair member are yielded. The others (strays: a README.txt) ride on
    the shard's next sample as "__strays__", a line naming each (those after the last ride on
    the last), for the decoder to skip and count; a sample holding a member twice says which as
    "__corrupt__" (the decoder skips and counts it: which copy is the pair's?)."""
    for url, buf in shard_contents(urls, remote):
        n = 0
        for sample in _pair_samples(buf, url):
            n += 1
            yield sample
        if watch is not None:
            watch.read(url, n)


def shard_contents(urls: Iterable[str], remote: RemoteShards | None = None) -> Iterator[tuple[str, bytes]]:
    """(url, bytes) of each shard: a remote one of ``remote`` from its cached copy, the next
    ones fetched meanwhile (prefetch.Prefetch, two held at once); a local one, or a URL
    webdataset opens (``pipe:``), through webdataset's gopen."""
    urls = iter(urls)
    if remote is None:
        for url in urls:
            yield url, _gopen_read(url)
        return
    listed = []  # the URLs of the steps Prefetch has read, in order

    def steps():
        for url in urls:
            listed.append(url)
            yield [remote.shards[url]] if url in remote.shards else []

    prefetch = Prefetch(ShardCache(remote.cache_dir, remote.cache_limit), steps(), window=2)
    try:
        for i, paths in enumerate(prefetch):
            url = listed[i]
            yield url, (Path(next(iter(paths.values()))).read_bytes() if paths else _gopen_read(url))
    finally:
        prefetch.close()


def _gopen_read(url: str) -> bytes:
    try:
        with wds.gopen(url) as stream:
            return stream.read()
    except OSError as e:
        raise DatasetError(f"{url}: cannot read shard ({e})") from None


def _pair_samples(buf: bytes, url: str) -> Iterator[dict]:
    """The samples of the shard ``buf`` that hold a pair member, strays riding on them (see
    read_samples); a damaged shard warned of and left after its last good sample."""
    held, strays = None, []  # the last sample, yielded once the next comes (the strays after it ride on it)
    try:
        for key, members in iter_samples_in(buf, url):
            # A stray holds no pair member; a pair sample's first is one, as a rule (checked first:
            # any() over all of them costs ~1.5 us a sample).
            if members[0][0] not in PAIR_MEMBERS and not any(field in PAIR_MEMBERS for field, _, _ in members):
                strays.append(f"{url}: sample {key} ({', '.join(f'{key}.{field}' for field, _, _ in members)})")
                continue
            sample = {"__key__": key, "__url__": url}
            for field, offset, size in members:
                sample[field] = buf[offset:offset + size]
            if len(sample) < len(members) + 2:  # a field held twice
                twice = next(field for field, n in Counter(field for field, _, _ in members).items() if n > 1)
                sample["__corrupt__"] = f"member {key}.{twice} written twice"
            if strays:
                sample["__strays__"], strays = strays, []
            if held is not None:
                yield held
            held = sample
    except TarFormatError as e:
        warnings.warn(f"{e}; skipping the rest of the shard", stacklevel=3)
    if held is not None:
        if strays:
            held["__strays__"] = held.get("__strays__", []) + strays
        yield held


def read_block(urls: Sequence[str], counts: Sequence[int] | None, start: int, stop: int,
               remote: RemoteShards | None = None) -> Iterator[dict]:
    """Samples ``start`` to ``stop`` of the shards' samples in order: only the shards they lie
    in are read (``counts``: each shard's samples), the samples outside skipped; without
    ``counts``, the shards are read from the first. A shard that delivers fewer samples than
    counted (damaged) shifts nothing: its block just comes short."""
    if counts is None:
        yield from itertools.islice(read_samples(urls, remote=remote), start, stop)
        return
    spans, first = [], 0  # (url, first sample, past the last) of each shard the block lies in
    for url, n in zip(urls, counts):
        lo, hi = max(start, first) - first, min(stop, first + n) - first
        if lo < hi:
            spans.append((url, lo, hi))
        first += n
    for (url, buf), (_, lo, hi) in zip(shard_contents([url for url, _, _ in spans], remote), spans):
        yield from itertools.islice(_pair_samples(buf, url), lo, hi)
