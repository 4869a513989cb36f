"""The loader's reading stages (loading/stages.py): shards resampled with replacement, a block of
pairs read from the shards it lies in only, a damaged shard read up to the damage, URLs
webdataset opens streamed, a resampled stream of shards none of which can deliver a pair
ending in an error, a member written twice and stray members skipped and counted."""

import itertools
import json
import random
import shutil
import signal
import warnings

import pytest
from conftest import first_shard_samples, write_layout, write_pair_shard, zero_tail

import nrc_data.loading.dataset as dataset_module
from nrc_data.contract.tar import TarShardWriter
from nrc_data.loading import make_loader
from nrc_data.loading.shards import resolve_shards
from nrc_data.loading.stages import NothingDecodes, read_block, read_samples, resampled_shards
from nrc_data.run.errors import DatasetError


def test_pipe_urls_stream(tiny_pairs):
    urls, counts = resolve_shards(tiny_pairs, "val")
    loader = make_loader([f"pipe:cat {u}" for u in urls], batch_size=2, num_workers=0, epoch_pairs=sum(counts), shuffle=False)
    assert sum(len(b["__key__"]) for b in loader) == sum(counts)


@pytest.mark.parametrize("workers", [0, 1])
def test_shuffled_shards_none_of_whose_samples_decodes_end_in_an_error_not_an_endless_stream(tiny_pairs, tmp_path,
                                                                                            workers):
    # The tars are intact (counted, read), but every sample is corrupt: the resampled stream
    # would skip them for ever. A good sample among them keeps the stream going.
    samples = first_shard_samples(tiny_pairs)
    corrupt = [write_pair_shard(tmp_path / f"corrupt{i}.tar", samples, lambda key, name, data: zero_tail(data)
                           if name == "tgt.jpg" else data) for i in range(2)]
    empty = write_pair_shard(tmp_path / "empty.tar", [])
    one_good = write_pair_shard(tmp_path / "one_good.tar", samples, lambda key, name, data: zero_tail(data)
                           if name == "tgt.jpg" and key != samples[-1]["__key__"] else data)

    def on_alarm(*_):
        raise AssertionError("the loader is still skipping corrupt samples after 300 s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(300)  # against a hang only (it skips for ever): generous for a busy machine
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with pytest.raises(DatasetError, match="no sample in any of the 3 shards decodes") as e:
                list(make_loader(corrupt + [empty], batch_size=2, num_workers=workers, epoch_pairs=8,
                                 sampling="resample"))
            assert "\n" not in str(e.value)
            keys = [k for b in make_loader(corrupt + [one_good], batch_size=2, num_workers=workers, epoch_pairs=8,
                                           sampling="resample") for k in b["__key__"]]
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert keys == [samples[-1]["__key__"]] * 8


def test_resampled_shards_draw_every_shard_with_replacement_and_repeat_with_the_generator():
    urls = ["a.tar", "b.tar", "c.tar"]
    drawn = list(itertools.islice(resampled_shards(urls, random.Random(5)), 300))
    assert set(drawn) == set(urls) and all(80 < drawn.count(u) < 120 for u in urls)
    assert drawn == list(itertools.islice(resampled_shards(urls, random.Random(5)), 300))
    assert drawn != list(itertools.islice(resampled_shards(urls, random.Random(6)), 300))


def test_a_block_reads_its_pairs_in_order_from_the_shards_it_lies_in_only(tiny_pairs, tmp_path):
    samples = first_shard_samples(tiny_pairs)
    keys = [s["__key__"] for s in samples]
    shards = write_layout(tmp_path, samples, [4, 0, 3, 3])
    counts = [4, 0, 3, 3]
    for start, stop in ((0, 10), (2, 5), (4, 7), (6, 10), (3, 3)):
        assert [s["__key__"] for s in read_block(shards, counts, start, stop)] == keys[start:stop]
        assert [s["__key__"] for s in read_block(shards, None, start, stop)] == keys[start:stop]
    gone = [str(tmp_path / "gone.tar"), *shards[1:]]  # the first shard is not needed for pairs 4..9
    assert [s["__key__"] for s in read_block(gone, counts, 4, 10)] == keys[4:10]
    with pytest.raises(DatasetError, match="gone.tar: cannot read shard"):
        list(read_block(gone, None, 4, 10))  # without counts every shard is read from the first


def test_a_damaged_shard_is_read_up_to_its_damage_with_a_warning_and_the_watch_told(tiny_pairs, tmp_path):
    samples = first_shard_samples(tiny_pairs)
    path = write_pair_shard(tmp_path / "damaged.tar", samples[:6])
    data = bytearray(open(path, "rb").read())
    key = samples[3]["__key__"].encode()
    first_header = next(i for i in range(0, len(data), 512) if data[i:i + len(key) + 1] == key + b".")
    data[first_header + 148] ^= 0x01  # the fourth sample's first header checksum
    open(path, "wb").write(bytes(data))
    watch = NothingDecodes([path])
    with pytest.warns(UserWarning, match="damaged.tar.*skipping the rest of the shard"):
        read = list(read_samples([path], watch))
    assert [s["__key__"] for s in read] == [s["__key__"] for s in samples[:2]]  # the third may lack members
    assert all(s["__url__"] == path for s in read) and read[1]["json"] == samples[1]["json"]
    assert watch.samples == {path: 2}


def test_the_watch_ends_a_stream_once_every_shard_is_known_to_deliver_nothing():
    watch = NothingDecodes(["a.tar", "b.tar"])
    watch.read("a.tar", 0)  # empty
    for _ in range(2):  # the same corrupt sample read twice counts once
        watch.skipped({"__url__": "b.tar", "__key__": "p1"})
        watch.read("b.tar", 2)
    assert watch.dead == {"a.tar"}
    with pytest.raises(DatasetError) as e:
        watch.skipped({"__url__": "b.tar", "__key__": "p2"})  # now every sample of b.tar is corrupt
    assert watch.dead == {"a.tar", "b.tar"}
    assert str(e.value) == ("no sample in any of the 2 shards decodes; each is empty, damaged or holds only corrupt "
                            "samples: a.tar, b.tar")
    alive = NothingDecodes(["a.tar"])
    alive.good()  # a pair decoded: watching ends
    alive.read("a.tar", 0)
    assert alive.dead == set()


def members_of(samples):
    """(name, bytes) of each member of ``samples``, in the order write_pair_shard writes them."""
    return [(f"{s['__key__']}.{name}", s[name]) for s in samples for name in sorted(k for k in s if not k.startswith("__"))]


def write_members(path, members):
    with open(path, "wb") as f:
        writer = TarShardWriter(f)
        for name, data in members:
            writer.add(name, data)
        writer.close()
    return str(path)


def keys_and_warnings(loader):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        keys = [k for b in loader for k in b["__key__"]]
    return keys, [str(w.message) for w in caught]


READINGS = {"in order": dict(shuffle=False), "exact": dict(), "resample": dict(sampling="resample", epoch_pairs=45)}


@pytest.mark.parametrize("reading", READINGS)
def test_a_sample_holding_a_member_twice_is_skipped_counted_and_named_in_every_mode(tiny_pairs, tmp_path, reading):
    # Issue 27, item 6: the second src.jpg (another frame's) silently replaced the first.
    samples = first_shard_samples(tiny_pairs)
    bad = samples[2]["__key__"]
    members = members_of(samples)
    members.insert(members.index((f"{bad}.json", samples[2]["json"])), (f"{bad}.src.jpg", samples[0]["src.jpg"]))
    path = write_members(tmp_path / "twice.tar", members)
    loader = make_loader(path, batch_size=3, num_workers=0, **READINGS[reading])
    keys, caught = keys_and_warnings(loader)
    assert bad not in keys and keys
    if reading == "resample":
        assert loader.skipped >= 1  # as often as it was drawn
    elif reading == "in order":
        assert keys == [s["__key__"] for s in samples if s["__key__"] != bad] and loader.skipped == 1
    else:  # an exact epoch (9 of the 10 pairs, the bad one among them): every other pair once
        assert len(set(keys)) == len(keys) == 8 and set(keys) <= {s["__key__"] for s in samples}
        assert loader.skipped == 1
    assert f"skipping corrupt sample: {path}: sample {bad}: member {bad}.src.jpg written twice" in caught


STRAYS = [(0, "README.txt"), (4, "notes/about.md"), (10, "zz.txt")]  # before, between and after pair samples


def with_strays(samples):
    """The members of ``samples`` with STRAYS among them, none of which is a pair's member."""
    members = members_of(samples)
    per_sample = len(members) // len(samples)
    for i, name in reversed(STRAYS):
        members.insert(i * per_sample, (name, b"not a pair\n"))
    return members


@pytest.mark.filterwarnings("ignore:This DataLoader will create 3 worker processes")
@pytest.mark.parametrize("workers", [0, 3])
def test_in_order_stray_members_shift_no_reader_s_block_and_each_is_skipped_and_counted_once(tiny_pairs, tmp_path,
                                                                                         monkeypatch, workers):
    # Issue 27, item 12: a README.txt inside a tar aborted the loader ("sample README lacks its
    # src field"); and it is no pair, so a block counted from the manifest must not shift by it.
    samples = first_shard_samples(tiny_pairs)
    plain = write_members(tmp_path / "strays.tar", with_strays(samples))
    copy = tmp_path / "pairs"  # a pair dataset whose first shard gained the strays: its manifest counts 10
    shutil.copytree(tiny_pairs, copy)
    first = sorted((copy / "train").glob("*.tar"))[0]
    write_members(first, with_strays(samples))
    counted = json.loads((copy / "manifest.json").read_text())["shards"][0]
    assert counted["path"] == f"train/{first.name}" and counted["samples"] == 10
    for shards in ([plain], [str(first)]):
        for world in (1, 2):
            keys, skipped = [], 0
            for rank in range(world):
                monkeypatch.setattr(dataset_module, "rank_and_world", lambda: (rank, world))
                loader = make_loader(shards, batch_size=2, num_workers=workers, shuffle=False)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    keys += [k for b in loader for k in b["__key__"]]
                skipped += loader.skipped
            assert sorted(keys) == [s["__key__"] for s in samples] and skipped == len(STRAYS), (shards, world)
    monkeypatch.undo()  # one rank again
    keys, caught = keys_and_warnings(make_loader(plain, batch_size=3, num_workers=0, shuffle=False))
    assert keys == [s["__key__"] for s in samples]
    assert caught == [f"skipping a sample that holds no pair member: {plain}: sample {name.split('.')[0]} ({name})"
                      for _, name in STRAYS]


@pytest.mark.parametrize("reading", ["exact", "resample"])
def test_shuffled_stray_members_are_skipped_and_counted(tiny_pairs, tmp_path, reading):
    samples = first_shard_samples(tiny_pairs)
    path = write_members(tmp_path / "strays.tar", with_strays(samples))
    if reading == "resample":
        loader = make_loader(path, batch_size=3, num_workers=0, **READINGS[reading])
        keys, caught = keys_and_warnings(loader)
        assert len(keys) == 45 and set(keys) <= {s["__key__"] for s in samples}
        assert loader.skipped >= 1
    else:  # left out of the epoch's catalog, said and counted once, as it is made
        with warnings.catch_warnings(record=True) as made:
            warnings.simplefilter("always")
            loader = make_loader(path, batch_size=3, num_workers=0)
        keys, caught = keys_and_warnings(loader)
        caught += [str(w.message) for w in made]
        assert len(samples) == 10 and len(set(keys)) == len(keys) == 9  # 10 // 3 batches: one pair dropped
        assert set(keys) <= {s["__key__"] for s in samples} and loader.skipped == len(STRAYS)
    assert caught and all("holds no pair member" in m and "strays.tar: sample " in m for m in caught)
