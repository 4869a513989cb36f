"""Where every pair of a split lies: its shard and the byte spans of its members, so that a
reader takes any pair by one ``pread`` (exact shuffled epochs read pairs in any order).

From a pair dataset's index (``pairs.parquet``: every member's offset and size), or, for tars
outside a pair dataset, from their headers (mapped, never read whole). Pairs are numbered in
order: shards in the order given, samples in shard order.
"""

from __future__ import annotations

import hashlib
import itertools
import mmap
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from nrc_data.contract.fields import PAIR_IMAGES, PAIR_MAPS, RECORD
from nrc_data.contract.manifest import INDEX_NAMES, MANIFEST, load_index, parse_index, parse_manifest
from nrc_data.contract.reader import FrameReader
from nrc_data.contract.tar import TarFormatError, iter_samples_in
from nrc_data.run.errors import DatasetError

from .cache import RemoteShards, ShardCache, cached_index
from .prefetch import Prefetch
from .stages import PAIR_MEMBERS

REQUIRED = (*PAIR_IMAGES, RECORD)  # the members every pair sample holds


def wanted_members(maps: Sequence[str]) -> tuple[str, ...]:
    """The members a reader takes: the images, the record, and the pair names of ``maps``."""
    return (*REQUIRED, *[name for m in maps for name in PAIR_MAPS[m]])


@dataclass
class PairCatalog:
    """Every pair's shard (an index into ``urls``), key and member spans, by pair number.

    ``offsets[name]``, ``sizes[name]`` (N,): where member ``name`` (a pair name: ``src``,
    ``tgt_depth``, ``json``) of each pair lies in its shard; offset -1 where a pair has none."""

    urls: list[str]
    counts: list[int]
    shard: np.ndarray  # (N,) int32
    keys: np.ndarray  # (N,) bytes
    offsets: dict[str, np.ndarray]  # name -> (N,) int64
    sizes: dict[str, np.ndarray]  # name -> (N,) int64
    corrupt: dict[int, str] = field(default_factory=dict)  # pair number -> why it is corrupt
    strays: list[str] = field(default_factory=list)  # samples left out, each a line naming it

    def __len__(self) -> int:
        return len(self.shard)

    def reader(self) -> "CatalogReader":
        return CatalogReader(self)

    def shard_part(self, i: int, path: str) -> "PairCatalog":
        """The catalog of shard ``i`` alone, read from the file ``path`` (its pairs numbered
        from 0; a catalog's pairs lie shard after shard)."""
        first = sum(self.counts[:i])
        pairs = slice(first, first + self.counts[i])
        return PairCatalog([path], [self.counts[i]], np.zeros(self.counts[i], np.int32), self.keys[pairs],
                           {name: o[pairs] for name, o in self.offsets.items()},
                           {name: size[pairs] for name, size in self.sizes.items()})

    @classmethod
    def from_index(cls, root: Path, manifest: dict, urls: list[str], split_paths: list[str],
                   members: Sequence[str]) -> "PairCatalog":
        """The pairs of the shards ``split_paths`` (relative to the pair dataset ``root``, in
        order; ``urls`` their paths as the loader names them) from its index."""
        listed = {e["path"]: e["bytes"] for e in manifest["shards"]}
        for url, rel in zip(urls, split_paths):  # offsets into a shard written anew would read other bytes
            size = Path(url).stat().st_size
            if size != listed.get(rel, size):
                raise DatasetError(f"{url}: {size} bytes, but {Path(root) / MANIFEST} lists it at {listed[rel]}: "
                                   f"it was written anew, and the index's offsets no longer hold; see nrc-data verify {root}")
        return cls.from_table(load_index(root, manifest), urls, split_paths, members)

    @classmethod
    def from_table(cls, table: pa.Table, urls: list[str], split_paths: list[str],
                   members: Sequence[str]) -> "PairCatalog":
        """The pairs of the shards ``split_paths`` (as the index names them, in order; ``urls``
        as the loader names them) from a pair dataset's index ``table``."""
        paths = pa.array(split_paths, pa.string())
        table = table.filter(pc.is_in(table.column("shard"), value_set=paths))
        shard = pc.index_in(table.column("shard"), value_set=paths).to_numpy().astype(np.int32)
        json_offset = table.column(f"{RECORD}_offset").to_numpy()
        order = np.lexsort((json_offset, shard))  # shards in order, samples in shard order
        offsets, sizes = {}, {}
        for name in members:
            if f"{name}_offset" not in table.column_names:
                continue
            offset = table.column(f"{name}_offset").fill_null(-1).to_numpy()[order]
            if (offset < 0).all():
                continue  # the dataset holds no such member
            offsets[name] = offset.astype(np.int64)
            sizes[name] = table.column(f"{name}_size").fill_null(0).to_numpy()[order].astype(np.int64)
        keys = np.array(table.column("key").to_pylist(), dtype="S")[order]
        counts = np.bincount(shard, minlength=len(split_paths)).tolist()
        return cls(list(urls), counts, shard[order], keys, offsets, sizes)

    @classmethod
    def concat(cls, parts: list["PairCatalog"], members: Sequence[str]) -> "PairCatalog":
        """One catalog of ``parts`` in order (their shards numbered on)."""
        if len(parts) == 1:
            return parts[0]
        firsts = np.cumsum([0, *[len(p.urls) for p in parts[:-1]]])
        present = [name for name in members if any(name in p.offsets for p in parts)]

        def column(part, table, name, fill):
            return table[name] if name in table else np.full(len(part), fill, np.int64)

        pair_firsts = np.cumsum([0, *[len(p) for p in parts[:-1]]])
        return cls([u for p in parts for u in p.urls], [n for p in parts for n in p.counts],
                   np.concatenate([p.shard + first for p, first in zip(parts, firsts)]).astype(np.int32),
                   np.concatenate([p.keys for p in parts]),
                   {name: np.concatenate([column(p, p.offsets, name, -1) for p in parts]) for name in present},
                   {name: np.concatenate([column(p, p.sizes, name, 0) for p in parts]) for name in present},
                   {int(first) + i: why for p, first in zip(parts, pair_firsts) for i, why in p.corrupt.items()},
                   [line for p in parts for line in p.strays])

    @classmethod
    def from_tars(cls, urls: list[str], members: Sequence[str]) -> "PairCatalog":
        """The pairs of local tar files, from their headers, as the stream reads them (see
        stages.read_samples): a sample holding no pair member (a stray: a README.txt) is no
        pair, left out and said once (``strays``); one holding a member twice is kept as
        corrupt (``corrupt``: skipped and counted each time it is read)."""
        shard, keys, corrupt, strays = [], [], {}, []
        offsets: dict[str, list[int]] = {name: [] for name in members}
        sizes: dict[str, list[int]] = {name: [] for name in members}
        counts = []
        for i, url in enumerate(urls):
            n = 0
            for key, found in _samples_of(url):
                if not any(field in PAIR_MEMBERS for field, _, _ in found):
                    strays.append(f"{url}: sample {key} ({', '.join(f'{key}.{field}' for field, _, _ in found)})")
                    continue
                spans: dict[str, tuple[int, int]] = {}
                for field, offset, size in found:
                    name = field.split(".")[0]
                    if name in spans:
                        corrupt[len(keys)] = f"member {key}.{field} written twice"
                    spans.setdefault(name, (offset, size))
                shard.append(i)
                keys.append(key)
                for name in members:
                    offset, size = spans.get(name, (-1, 0))
                    offsets[name].append(offset)
                    sizes[name].append(size)
                n += 1
            counts.append(n)
        present = [name for name in members if any(o >= 0 for o in offsets[name])]
        catalog = cls(list(urls), counts, np.array(shard, np.int32), np.array(keys, dtype="S"),
                      {name: np.array(offsets[name], np.int64) for name in present},
                      {name: np.array(sizes[name], np.int64) for name in present}, corrupt, strays)
        for line in strays:
            warnings.warn(f"skipping a sample that holds no pair member: {line}", stacklevel=2)
        return catalog


def catalog_of(urls: list[str], members: Sequence[str]) -> tuple[PairCatalog, str | None]:
    """The catalog of local shards ``urls`` (in order) and, when they are shards of one pair
    dataset, its manifest's sha256 (what a resumed stream checks it reads the same data by).
    Shards of a pair dataset are taken from its index, others from their headers; ValueError
    for a shard that is not a local file (exact epochs read pairs by offset)."""
    for url in urls:
        if not Path(url).is_file():
            raise ValueError(f"exact epochs read pairs by offset from local shard files: {url} is not one "
                             "(sampling='resample' with epoch_pairs reads any stream)")
    parts, shas = [], []
    for root, run in itertools.groupby(urls, key=_dataset_root):
        run = list(run)
        if root is None:
            parts.append(PairCatalog.from_tars(run, members))
            shas.append(None)
        else:
            data = (root / MANIFEST).read_bytes()  # read once: checked, and its sha256
            manifest = parse_manifest(data, str(root / MANIFEST), kind="pairs")
            parts.append(PairCatalog.from_index(root, manifest, run, [_in_dataset(u) for u in run], members))
            shas.append(hashlib.sha256(data).hexdigest())
    return PairCatalog.concat(parts, members), shas[0] if len(shas) == 1 else None


def _dataset_root(url: str) -> Path | None:
    """The pair dataset a shard lies in (``ROOT/<split>/<shard>.tar``, beside ``ROOT``'s
    manifest and index), or None."""
    root = Path(url).parent.parent
    if not (root / MANIFEST).is_file() or not (root / INDEX_NAMES["pairs"]).is_file():
        return None
    return root


def _in_dataset(url: str) -> str:
    """A shard's path as its pair dataset's manifest and index name it: ``<split>/<shard>.tar``."""
    path = Path(url)
    return f"{path.parent.name}/{path.name}"


def _samples_of(url: str):
    """(key, members) of a local tar, walked through a map of it (its data never read)."""
    with open(url, "rb") as f:
        if f.seek(0, 2) == 0:
            return
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            try:
                yield from iter_samples_in(buf, url)
            except TarFormatError as e:
                warnings.warn(f"{e}; its pairs after the damage are left out", stacklevel=3)


class CatalogReader:
    """Reads pairs of a catalog by number: one ``pread`` of the span holding the members a
    pair needs, split into a sample (key, url, member name -> bytes), shards kept open."""

    def __init__(self, catalog: PairCatalog):
        self.catalog = catalog
        self.files = FrameReader(Path())  # urls are paths: absolute, or relative to the working directory
        self.names = list(catalog.offsets)

    def sample(self, index: int) -> dict:
        cat = self.catalog
        url = cat.urls[cat.shard[index]]
        sample = {"__key__": cat.keys[index].decode(), "__url__": url, "__index__": index}
        if index in cat.corrupt:
            sample["__corrupt__"] = cat.corrupt[index]
        spans = [(name, int(cat.offsets[name][index]), int(cat.sizes[name][index])) for name in self.names]
        spans = [s for s in spans if s[1] >= 0]
        if not spans:  # no member this reader takes: the decoder says which it lacks
            return sample
        start = min(offset for _, offset, _ in spans)
        try:
            data = self.files.read_span(url, start, max(offset + size for _, offset, size in spans) - start)
        except DatasetError as e:  # a shard shorter than its index says: this pair is lost, not the epoch
            sample["__corrupt__"] = str(e)
            return sample
        for name, offset, size in spans:
            sample[name] = data[offset - start:offset - start + size]
        return sample

    def batches(self, slices: Sequence[np.ndarray]) -> Iterator[list[dict]]:
        """The samples of each batch of pairs ``slices`` (pair numbers), in turn."""
        for pairs in slices:
            yield [self.sample(index) for index in pairs.tolist()]

    def close(self) -> None:
        self.files.close()


@dataclass
class RemotePairs:
    """The pairs of remote shards (their counts from the manifest), numbered as a local copy's
    catalog numbers them; each shard's members found in its pair dataset's index (``index``:
    the catalog of the shards from it, their URLs as its names), or without one in its cached
    copy's headers when it is first read (see CachedCatalogReader)."""

    remote: RemoteShards
    urls: list[str]
    counts: list[int]
    members: tuple[str, ...]
    window: int  # shards a reader holds at once, at most (see prefetch.Prefetch)
    index: PairCatalog | None = None
    strays: list[str] = field(default_factory=list)  # none known: a shard's are met as it is read

    def __len__(self) -> int:
        return sum(self.counts)

    def reader(self) -> "CachedCatalogReader":
        return CachedCatalogReader(self)


def remote_index(root: str, manifest: dict, urls: list[str], counts: list[int], members: Sequence[str],
                 cache_dir: Path) -> PairCatalog:
    """The catalog of the remote shards ``urls`` of the pair dataset at ``root`` (its URL) from
    its index, fetched once per machine into the cache at ``cache_dir`` (``cached_index``) and
    checked against ``manifest``'s sha256; DatasetError in one line for an index whose pair
    counts are not the manifest's ``counts``."""
    where = f"{root}/{manifest['index']['path']}"
    data, sha256 = cached_index(cache_dir, where, manifest["index"]["sha256"])
    table = parse_index(data, manifest, where, sha256)
    catalog = PairCatalog.from_table(table, urls, [url[len(root) + 1:] for url in urls], members)
    if catalog.counts != list(counts):
        raise DatasetError(f"{where}: its pairs per shard are not its manifest's")
    return catalog


class CachedCatalogReader:
    """Reads batches of remote pairs through the shard cache: the shards of the coming batches
    fetched ahead (at most ``pairs.window`` held at once), each read by ``pread`` as a local
    shard is (its members found in the index, or in its headers without one)."""

    def __init__(self, pairs: RemotePairs):
        self.pairs = pairs
        self.firsts = np.concatenate([[0], np.cumsum(pairs.counts)]).astype(np.int64)
        self.shards = [pairs.remote.shards[url] for url in pairs.urls]
        self.cache = ShardCache(pairs.remote.cache_dir, pairs.remote.cache_limit)
        self.open: dict[int, CatalogReader] = {}  # shard number -> its reader, while it is held
        self.prefetch: Prefetch | None = None

    def batches(self, slices: Sequence[np.ndarray]) -> Iterator[list[dict]]:
        shard_of = [np.searchsorted(self.firsts, pairs, side="right") - 1 for pairs in slices]
        number = {shard: i for i, shard in enumerate(self.shards)}
        self.prefetch = Prefetch(self.cache, ([self.shards[s] for s in np.unique(of)] for of in shard_of), self.pairs.window,
                                 on_release=lambda shard: self.open.pop(number[shard]).close())
        for pairs, of, paths in zip(slices, shard_of, self.prefetch):
            yield [self._sample(int(index), int(s), paths) for index, s in zip(pairs, of)]

    def _sample(self, index: int, shard: int, paths: dict) -> dict:
        if shard not in self.open:
            path = paths[self.shards[shard]]
            self.open[shard] = CatalogReader(self.pairs.index.shard_part(shard, str(path))) \
                if self.pairs.index is not None else self._read_headers(shard, path)
        sample = self.open[shard].sample(index - int(self.firsts[shard]))
        sample.update(__url__=self.pairs.urls[shard], __index__=index)
        return sample

    def _read_headers(self, shard: int, path: Path) -> CatalogReader:
        url = self.pairs.urls[shard]
        with warnings.catch_warnings(record=True) as said:
            warnings.simplefilter("always")
            catalog = PairCatalog.from_tars([str(path)], self.pairs.members)
        for w in said:  # named by the shard's URL, not its cached copy
            warnings.warn(str(w.message).replace(str(path), url), stacklevel=2)
        if len(catalog) != self.pairs.counts[shard]:
            raise DatasetError(f"{url}: holds {len(catalog)} pairs, but its manifest lists {self.pairs.counts[shard]}")
        return CatalogReader(catalog)

    def close(self) -> None:
        if self.prefetch is not None:
            self.prefetch.close()
        for reader in self.open.values():
            reader.close()
        self.open.clear()
