"""Which shards a loader reads and how many pairs each holds (loading/shards.py): a pair
dataset's split, braces, globs, lists and URLs; counts from a checked manifest or tar headers."""

import json
import re
import shutil
import warnings
from pathlib import Path

import pytest
import webdataset as wds
from conftest import first_shard_samples, write_layout
from servers import served  # noqa: F401: a fixture

from nrc_data.loading import make_loader
from nrc_data.loading.shards import count_pairs, find_shards, resolve_shards
from nrc_data.run.errors import DatasetError


def test_directories_braces_globs_and_lists_resolve(tiny_pairs):
    urls, counts = resolve_shards(tiny_pairs, "train")
    manifest = json.loads((tiny_pairs / "manifest.json").read_text())
    assert sum(counts) == manifest["counts"]["train"] and len(urls) == len(list((tiny_pairs / "train").glob("*.tar")))
    n = len(urls) - 1
    braces, brace_counts = resolve_shards(str(tiny_pairs / f"train/pairs-{{000000..{n:06d}}}.tar"))
    assert braces == urls and brace_counts == counts
    assert resolve_shards(str(tiny_pairs / "train/*.tar"))[0] == urls
    assert resolve_shards([urls[0], urls[1:]]) == (urls, counts)
    assert resolve_shards(f"pipe:cat {urls[0]}") == ([f"pipe:cat {urls[0]}"], [None])
    with pytest.raises(DatasetError, match="matches no shards"):
        resolve_shards(str(tiny_pairs / "nope/*.tar"))
    with pytest.raises(DatasetError, match=r"no split 'holdout' \(splits: test, train, val\)"):
        resolve_shards(tiny_pairs, "holdout")
    with pytest.raises(ValueError, match="epoch_pairs"):
        make_loader(f"pipe:cat {urls[0]}", batch_size=2)


def test_shards_of_a_pair_dataset_are_counted_from_its_checked_manifest(tiny_pairs, tmp_path):
    copy = tmp_path / "pairs"
    shutil.copytree(tiny_pairs, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["shards"][0]["samples"] = "many"  # a damaged manifest must not be taken for counts
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"manifest.json: not a valid manifest record: at shards/0/samples"):
        resolve_shards(str(copy / "train/*.tar"))


def test_plain_tars_are_counted_from_their_headers(tiny_pairs, tmp_path):
    samples = first_shard_samples(tiny_pairs)
    shards = write_layout(tmp_path, samples, [7, 3])
    loader = make_loader(shards, batch_size=2, num_workers=0)  # no manifest, no epoch_pairs
    assert len(loader) == 5 and sum(len(b["__key__"]) for b in loader) == 10
    # A tar written by webdataset's own TarWriter (its member order, its headers) counts too.
    with wds.TarWriter(str(tmp_path / "wds.tar")) as sink:
        for s in samples[:4]:
            sink.write({k: v for k, v in s.items() if k != "__url__"})
    assert len(make_loader(str(tmp_path / "wds.tar"), batch_size=1, num_workers=0, shuffle=False)) == 4
    # A tar damaged in its fourth sample's first header counts the samples the reader delivers
    # (the third is left out too: it may lack members).
    data = bytearray(open(shards[0], "rb").read())
    key = samples[3]["__key__"].encode()
    starts = [i for i in range(0, len(data), 512) if data[i:i + len(key) + 1] == key + b"."]
    data[starts[0] + 148] ^= 0x01  # a header checksum
    (tmp_path / "damaged.tar").write_bytes(bytes(data))
    loader = make_loader(str(tmp_path / "damaged.tar"), batch_size=1, num_workers=0, shuffle=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        keys = [k for b in loader for k in b["__key__"]]
    assert keys == [s["__key__"] for s in samples[:2]] and len(loader) == 2


def test_count_pairs_counts_local_tars_from_their_headers_and_keeps_what_is_known(tiny_pairs, tmp_path):
    samples = first_shard_samples(tiny_pairs)
    shards = write_layout(tmp_path, samples, [3, 0, 7])
    urls, counts = resolve_shards(shards)
    assert urls == shards and counts == [None, None, None]  # outside any pair dataset: unknown
    remote = f"pipe:cat {shards[0]}"
    assert count_pairs([*urls, remote], [*counts, None]) == [3, 0, 7, None]  # a remote shard stays unknown
    assert count_pairs(urls, [5, None, 1]) == [5, 0, 1]  # a count the manifest gave is kept
    in_dataset, from_manifest = resolve_shards(tiny_pairs, "val")  # a pair dataset's: what its headers count
    assert from_manifest == count_pairs(in_dataset, [None] * len(in_dataset)) and sum(from_manifest) > 0


def test_what_is_not_a_shard_or_a_pair_dataset_is_named(tiny_dataset, tmp_path):
    missing = re.escape(str(tmp_path / "nope.tar"))
    with pytest.raises(DatasetError, match=f"^{missing}: no such shard or pair dataset directory$"):
        resolve_shards(tmp_path / "nope.tar")
    with pytest.raises(DatasetError, match="a frames dataset, expected a pairs dataset"):
        resolve_shards(tiny_dataset)


def test_a_brace_list_expands_as_webdataset_expands_it_and_a_missing_shard_is_named(tiny_pairs):
    (train, train_counts), (val, val_counts) = (resolve_shards(tiny_pairs, split) for split in ("train", "val"))
    name = Path(train[0]).name
    listed = str(tiny_pairs / f"{{train,val}}/{name}")  # was "no such shard or pair dataset directory"
    urls, counts = resolve_shards(listed)
    assert urls == [train[0], str(tiny_pairs / "val" / name)] == list(wds.shardlists.expand_urls(listed))
    assert counts == [train_counts[0], val_counts[val.index(urls[1])]]
    for spec in (str(tiny_pairs / "{train,nope}/pairs-000000.tar"), str(tiny_pairs / "train/pairs-{000000..000099}.tar")):
        with pytest.raises(DatasetError, match=f"^{re.escape(str(tiny_pairs))}/.*: no such shard \\(of "):
            resolve_shards(spec)  # was a list holding the missing shard, refused later for its unknown count


def test_a_pair_dataset_url_resolves_as_its_directory_does_and_shard_urls_by_its_manifest(served):
    local = find_shards(served.root, "val")
    remote = find_shards(served.url, "val")
    rel = [str(Path(u).relative_to(served.root)) for u in local.urls]
    assert remote.urls == [f"{served.url}/{r}" for r in rel] and remote.counts == local.counts
    manifest = json.loads((served.root / "manifest.json").read_text())
    listed = {e["path"]: e for e in manifest["shards"]}
    assert [(s.sha256, s.bytes) for s in remote.remote.values()] == [(listed[r]["sha256"], listed[r]["bytes"]) for r in rel]
    assert len({s.dataset for s in remote.remote.values()}) == 1
    n = len(rel) - 1
    braces = find_shards(f"{served.url}/val/pairs-{{000000..{n:06d}}}.tar")
    assert (braces.urls, braces.counts, braces.remote) == (remote.urls, remote.counts, remote.remote)
    (served.root / "elsewhere").mkdir()
    shutil.copy(served.root / rel[0], served.root / "elsewhere/a.tar")
    outside = find_shards([f"{served.url}/elsewhere/a.tar"])  # no pair dataset's manifest lists it
    assert outside.counts == [None] and outside.remote[outside.urls[0]].sha256 is None
    with pytest.raises(DatasetError, match=f"{served.url}/elsewhere/manifest.json: not found: .* is no pair dataset"):
        find_shards(f"{served.url}/elsewhere")
    with pytest.raises(DatasetError, match="no split 'holdout'"):
        find_shards(served.url, "holdout")
