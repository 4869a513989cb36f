"""Which shards a loader reads: a pair dataset's split (a directory or a URL), a brace pattern,
a glob, paths or URLs, how many pairs each holds (from the pair dataset's manifest, or counted
from tar headers), and for remote shards what their manifest lists of them."""

from __future__ import annotations

import glob
import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import webdataset as wds

from nrc_data.contract.manifest import MANIFEST, load_manifest, parse_manifest
from nrc_data.contract.tar import count_samples
from nrc_data.run.errors import DatasetError

from .remote import RemoteShard, is_remote, read_remote
from .stages import PAIR_MEMBERS

BRACES = re.compile(r"\{[^{}]*(,|\.\.)[^{}]*\}")  # {a,b} or {0..9}: what braceexpand expands


@dataclass
class Shards:
    """The shards a loader reads, in order: their URLs, the pairs each holds where a manifest
    says so (None otherwise), each remote shard (s3://, gs://, http(s)://) by URL, and the
    manifests of the remote pair datasets they lie in, by the datasets' URLs."""

    urls: list[str]
    counts: list[int | None]
    remote: dict[str, RemoteShard] = field(default_factory=dict)
    datasets: dict[str, dict] = field(default_factory=dict)

    @classmethod
    def joined(cls, parts: Sequence["Shards"]) -> "Shards":
        """The shards of ``parts``, one after another."""
        return cls([url for p in parts for url in p.urls], [n for p in parts for n in p.counts],
                   {url: r for p in parts for url, r in p.remote.items()},
                   {root: m for p in parts for root, m in p.datasets.items()})


def resolve_shards(spec, split: str = "train") -> tuple[list[str], list[int | None]]:
    """``find_shards(spec, split)``'s URLs and pair counts."""
    found = find_shards(spec, split)
    return found.urls, found.counts


def find_shards(spec, split: str = "train") -> Shards:
    """The shards of ``spec`` and, per shard, the pairs it holds when its pair dataset's
    manifest says so (``count_pairs`` counts local tars from their headers).

    ``spec``: a pair dataset directory or URL (``s3://bucket/pairs``, ``gs://...``,
    ``https://host/pairs``: its manifest.json lists them; its ``split`` shards), a brace pattern
    as webdataset expands it (a range ``pairs-{000000..000009}.tar`` or a list
    ``{train,val}/pairs-000000.tar``), a glob, a path, a shard's URL (of those schemes, or any
    webdataset opens: ``pipe:``), or a list of those."""
    return _find(spec, split, manifests={})


def _find(spec, split: str, manifests: dict) -> Shards:
    """``find_shards``, the remote pair datasets' manifests fetched once into ``manifests``
    (see ``_remote_manifest``) however many items of a list lie in one."""
    if isinstance(spec, (list, tuple)):
        found = Shards.joined([_find(item, split, manifests) for item in spec])
        _nonempty(found.urls, spec)
        return found
    spec = str(spec)
    if is_remote(spec):
        return _remote_shards(spec, split, manifests)
    path = Path(spec)
    if path.is_dir():
        entries = split_entries(load_manifest(path, kind="pairs"), split, path)
        return Shards([str(path / e["path"]) for e in entries], [e["samples"] for e in entries])
    if BRACES.search(spec):
        urls = list(wds.shardlists.expand_urls(spec))
        missing = next((url for url in urls if _is_local(url) and not Path(url).exists()), None)
        if missing is not None:
            raise DatasetError(f"{missing}: no such shard (of {spec})")
    elif _is_local(spec) and any(c in spec for c in "*?["):
        urls = sorted(glob.glob(spec))
    elif _is_local(spec) and not path.exists():
        raise DatasetError(f"{spec}: no such shard or pair dataset directory")
    else:
        urls = [spec]
    return Shards(_nonempty(urls, spec), _counts_from_manifests(urls))


def split_entries(manifest: dict, split: str, root) -> list[dict]:
    """The manifest's shard entries of ``split`` (of the pair dataset at ``root``); DatasetError
    in one line for a split it lacks or holds no pairs in."""
    entries = [e for e in manifest["shards"] if e["path"].split("/")[0] == split]
    if not entries:
        if split in manifest["splits"]:  # a split of the dataset, which the filters left empty
            raise DatasetError(f"{root}: split {split!r} holds no pairs " + (
                f"(its {len(manifest['splits'][split])} scene(s) gave none that passed the filters)"
                if manifest["splits"][split] else "(no scene fell in it; a dataset of fewer scenes than splits, "
                "one capture say, trains on pairs sharded with nrc-data shard --split train=1)"))
        raise DatasetError(f"{root}: no split {split!r} (splits: {', '.join(manifest['splits'])})")
    return entries


def _remote_shards(spec: str, split: str, manifests: dict) -> Shards:
    """A pair dataset's URL (``s3://bucket/pairs``: its manifest's ``split`` shards), or shard
    URLs (``.../train/pairs-000000.tar``, a brace pattern of them: what the manifest of the
    pair dataset they lie in lists of them, where there is one)."""
    if BRACES.search(spec):
        return _listed(list(wds.shardlists.expand_urls(spec)), manifests)
    if spec.endswith(".tar"):
        return _listed([spec], manifests)
    root = spec.rstrip("/")
    listed = _remote_manifest(root, manifests)
    if listed is None:
        raise DatasetError(f"{root}/{MANIFEST}: not found: {spec} is no pair dataset (a shard's URL ends in .tar)")
    manifest, _, dataset = listed
    entries = split_entries(manifest, split, root)
    urls = [f"{root}/{e['path']}" for e in entries]
    return Shards(urls, [e["samples"] for e in entries],
                  {url: RemoteShard(url, e["sha256"], e["bytes"], dataset) for url, e in zip(urls, entries)},
                  {root: manifest})


def _remote_manifest(root: str, manifests: dict) -> tuple[dict, dict, str] | None:
    """The manifest of the remote pair dataset at ``root``, its shard entries by path and its
    sha256, fetched and checked once into ``manifests``; None where there is none."""
    if root not in manifests:
        where = f"{root}/{MANIFEST}"
        data = read_remote(where, missing_ok=True)
        manifest = None if data is None else parse_manifest(data, where, kind="pairs")
        manifests[root] = None if manifest is None else (
            manifest, {e["path"]: e for e in manifest["shards"]}, hashlib.sha256(data).hexdigest())
    return manifests[root]


def _listed(urls: list[str], manifests: dict) -> Shards:
    """Shard URLs with what the manifest of the pair dataset each lies in (``ROOT/<split>/<shard>.tar``
    beside ``ROOT/manifest.json``, fetched once per dataset) lists of it; nothing where there is
    no such manifest."""
    counts, remote, datasets = [], {}, {}
    for url in urls:
        root, rel = _dataset_of(url)
        listed = None if root is None else _remote_manifest(root, manifests)
        entry = None if listed is None else listed[1].get(rel)
        if entry is None:
            counts.append(None)
            remote[url] = RemoteShard(url)
        else:
            manifest, _, dataset = listed
            counts.append(entry["samples"])
            remote[url] = RemoteShard(url, entry["sha256"], entry["bytes"], dataset)
            datasets[root] = manifest
    return Shards(urls, counts, remote, datasets)


def _dataset_of(url: str) -> tuple[str | None, str]:
    """The URL of the pair dataset a shard's URL would lie in and the shard's path there
    (``<split>/<shard>.tar``); (None, "") for a URL with no such place (a query, too short)."""
    head, split, name = ([None, "", ""] + url.rsplit("/", 2))[-3:]
    if "?" in url or head is None or "://" not in head or not split:
        return None, ""
    return head, f"{split}/{name}"


def _is_local(url: str) -> bool:
    return "://" not in url and not url.startswith("pipe:")


def _nonempty(urls: list[str], spec) -> list[str]:
    if not urls:
        raise DatasetError(f"{spec}: matches no shards")
    return urls


def _counts_from_manifests(urls: Sequence[str]) -> list[int | None]:
    """Pairs in each local shard, from the manifest of the pair dataset it lies in (read and
    checked once per dataset, as for a dataset directory: a damaged one is an error); None for
    a shard outside any pair dataset."""
    samples: dict[Path, dict[str, int]] = {}
    counts = []
    for url in urls:
        path = Path(url)
        root = path.parent.parent
        if not path.is_file() or not (root / MANIFEST).is_file():
            counts.append(None)
            continue
        if root not in samples:
            samples[root] = {e["path"]: e["samples"] for e in load_manifest(root, kind="pairs")["shards"]}
        counts.append(samples[root].get(f"{path.parent.name}/{path.name}"))
    return counts


def count_pairs(urls: Sequence[str], counts: Sequence[int | None]) -> list[int | None]:
    """``counts`` with the unknown ones of local files counted from their tar headers (fast: the
    data is never read): the samples holding a pair member, as the loader reads them; None
    stays for remote shards."""
    return [count_samples(url, PAIR_MEMBERS) if n is None and _is_local(url) and Path(url).is_file() else n
            for url, n in zip(urls, counts)]
