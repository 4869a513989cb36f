"""Which shards a loader reads: a pair dataset's split, a brace pattern, a glob, paths or URLs,
and how many pairs each holds (from the pair dataset's manifest, or counted from tar headers)."""

from __future__ import annotations

import glob
import re
from pathlib import Path
from typing import Sequence

import webdataset as wds

from nrc_data.contract.manifest import load_manifest
from nrc_data.contract.tar import count_samples
from nrc_data.run.errors import DatasetError

from .stages import PAIR_MEMBERS

BRACES = re.compile(r"\{[^{}]*(,|\.\.)[^{}]*\}")  # {a,b} or {0..9}: what braceexpand expands


def resolve_shards(spec, split: str = "train") -> tuple[list[str], list[int | None]]:
    """Shard URLs of ``spec`` and, per shard, the pairs it holds when its pair dataset's manifest
    says so (None otherwise; ``count_pairs`` counts local tars from their headers).

    ``spec``: a pair dataset directory (its ``split`` shards), a brace pattern as webdataset
    expands it (a range ``pairs-{000000..000009}.tar`` or a list ``{train,val}/pairs-000000.tar``),
    a glob, a path or any URL webdataset opens (``pipe:``, fsspec), or a list of those."""
    if isinstance(spec, (list, tuple)):
        urls, counts = [], []
        for item in spec:
            u, c = resolve_shards(item, split)
            urls += u
            counts += c
        return _nonempty(urls, spec), counts
    spec = str(spec)
    path = Path(spec)
    if path.is_dir():
        manifest = load_manifest(path, kind="pairs")
        entries = [e for e in manifest["shards"] if e["path"].split("/")[0] == split]
        if not entries:
            if split in manifest["splits"]:  # a split of the dataset, which the filters left empty
                raise DatasetError(f"{path}: split {split!r} holds no pairs " + (
                    f"(its {len(manifest['splits'][split])} scene(s) gave none that passed the filters)"
                    if manifest["splits"][split] else "(no scene fell in it; a dataset of fewer scenes than splits, "
                    "one capture say, trains on pairs sharded with nrc-data shard --split train=1)"))
            raise DatasetError(f"{path}: no split {split!r} (splits: {', '.join(manifest['splits'])})")
        return [str(path / e["path"]) for e in entries], [e["samples"] for e in entries]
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
    return _nonempty(urls, spec), _counts_from_manifests(urls)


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
        if not path.is_file() or not (root / "manifest.json").is_file():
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
