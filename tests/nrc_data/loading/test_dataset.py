"""The streaming loader (loading/dataset.py): batches as documented, exact epochs on every rank,
every pair once in order, split between ranks and workers."""

import contextlib
import datetime
import hashlib
import itertools
import json
import os
import shutil
import warnings

import cv2
import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as torch_mp
from conftest import all_records, first_shard_samples, write_layout, write_pair_shard
from servers import FileServer, quick_retries, s3_env, s3_server, served  # noqa: F401: fixtures

import nrc_data.loading.dataset as dataset_module
from nrc_data.loading import make_loader
from nrc_data.loading.cache import ShardCache
from nrc_data.run.errors import DatasetError


def test_batches_have_the_documented_keys_shapes_and_dtypes(tiny_pairs):
    loader = make_loader(tiny_pairs, batch_size=3, num_workers=0, rays=16)
    batch = next(iter(loader))
    B, H, W = 3, 48, 48
    expect = {"src": ((B, 3, H, W), torch.float32), "tgt": ((B, 3, H, W), torch.float32),
              "K_src": ((B, 3, 3), torch.float32), "K_tgt": ((B, 3, 3), torch.float32),
              "src_cam2world": ((B, 4, 4), torch.float32), "tgt_cam2world": ((B, 4, 4), torch.float32),
              "src_depth": ((B, H, W), torch.float32), "tgt_depth": ((B, H, W), torch.float32),
              "src_inst": ((B, H, W), torch.int64), "tgt_inst": ((B, H, W), torch.int64),
              "rays_o": ((B, 16, 3), torch.float32), "rays_d": ((B, 16, 3), torch.float32),
              "rays_rgb": ((B, 16, 3), torch.float32), "rays_uv": ((B, 16, 2), torch.int64),
              "rays_depth": ((B, 16), torch.float32)}
    for name, (shape, dtype) in expect.items():
        assert tuple(batch[name].shape) == shape and batch[name].dtype == dtype, name
    assert len(batch["__key__"]) == B
    assert 0.0 <= batch["src"].min() and batch["src"].max() <= 1.0


def test_an_epoch_has_the_stated_length_and_a_seed_repeats_it(tiny_pairs):
    manifest = json.loads((tiny_pairs / "manifest.json").read_text())
    loader = make_loader(tiny_pairs, batch_size=4, num_workers=2, seed=5)
    assert len(loader) == manifest["counts"]["train"] // 4
    keys = [k for b in loader for k in b["__key__"]]
    assert len(keys) == len(loader) * 4
    again = [k for b in make_loader(tiny_pairs, batch_size=4, num_workers=2, seed=5) for k in b["__key__"]]
    assert keys == again
    loader.set_epoch(1)
    assert [k for b in loader for k in b["__key__"]] != keys


def epochs_of(loader, epochs, stop_after=None):
    """The keys of each epoch's batches, its rays too (what the workers draw); an epoch is left
    after ``stop_after`` batches (as a training loop leaves its last one)."""
    out = []
    for epoch in range(epochs):
        loader.set_epoch(epoch)
        keys, rays = [], []
        for i, batch in enumerate(loader):
            keys += batch["__key__"]
            rays.append(batch["rays_uv"])
            if stop_after is not None and i + 1 == stop_after:
                break
        out.append((keys, torch.cat(rays)))
    return out


@pytest.mark.parametrize("workers", [1, 2])
def test_persistent_workers_give_each_epoch_the_batches_of_workers_started_anew(tiny_pairs, workers):
    fresh = epochs_of(make_loader(tiny_pairs, batch_size=2, num_workers=workers, seed=4, rays=8), 3)
    loader = make_loader(tiny_pairs, batch_size=2, num_workers=workers, seed=4, rays=8, persistent_workers=True)
    kept = epochs_of(loader, 1)
    started = [p.pid for p in loader.loader._iterator._workers]  # torch's own record of its workers
    kept += epochs_of(loader, 3)[1:]
    assert [p.pid for p in loader.loader._iterator._workers] == started  # the same processes: none restarted
    assert [k for k, _ in kept] == [k for k, _ in fresh]  # was: epoch 0 three times (set_epoch reached no worker)
    assert all(torch.equal(a, b) for (_, a), (_, b) in zip(kept, fresh))
    assert kept[0][0] != kept[1][0] != kept[2][0]
    left = epochs_of(make_loader(tiny_pairs, batch_size=2, num_workers=workers, seed=4, rays=8,
                                 persistent_workers=True), 3, stop_after=2)  # each epoch left early
    assert [k for k, _ in left] == [k[:4] for k, _ in fresh]


def test_persistent_workers_end_with_an_error_or_close_and_start_anew_after(tiny_pairs, tmp_path):
    samples = first_shard_samples(tiny_pairs)
    bad = write_pair_shard(tmp_path / "nojson.tar", samples, lambda key, name, data: None if name == "json" else data)
    loader = make_loader([bad], batch_size=2, num_workers=2, epoch_pairs=8, persistent_workers=True,
                         sampling="resample")
    with pytest.raises(DatasetError, match="no sample in any of the 1 shards decodes"):
        list(loader)
    assert loader.loader._iterator is None  # were kept, reading on (and warning) after the error was reported
    good = make_loader(tiny_pairs, batch_size=2, num_workers=2, persistent_workers=True)
    first = [k for b in good for k in b["__key__"]]
    workers = list(good.loader._iterator._workers)
    good.close()
    assert good.loader._iterator is None and not any(w.is_alive() for w in workers)
    assert [k for b in good for k in b["__key__"]] == first  # iterated again: new workers, the same epoch


def test_persistent_workers_in_order_give_every_pair_once_each_epoch(tiny_pairs):
    every = sorted(all_records(tiny_pairs))
    loader = make_loader(tiny_pairs, batch_size=3, num_workers=2, shuffle=False, persistent_workers=True)
    for epoch in range(3):
        loader.set_epoch(epoch)
        keys = [k for b in loader for k in b["__key__"]]
        assert sorted(keys) == every and len(keys) == len(every)


def test_shuffling_mixes_and_no_shuffle_reads_in_order(tiny_pairs):
    ordered = [k for b in make_loader(tiny_pairs, batch_size=2, num_workers=0, shuffle=False) for k in b["__key__"]]
    assert ordered == sorted(ordered)
    shuffled = [k for b in make_loader(tiny_pairs, batch_size=2, num_workers=0) for k in b["__key__"]]
    assert shuffled != sorted(shuffled)


def test_a_loop_left_early_lets_the_next_epoch_run(tiny_pairs):
    loader = make_loader(tiny_pairs, batch_size=1, num_workers=2)
    for _ in loader:
        break  # workers may be waiting for a slab the main process holds
    assert sum(1 for _ in loader) == len(loader)


# --- in order: every pair exactly once -------------------------------------------------------

LAYOUTS = {"one shard": [10], "uneven, one empty": [5, 2, 0, 3], "more readers than shards": [6, 4]}


def load_as_rank(monkeypatch, rank, world, shards, **kwargs):
    """The batches rank ``rank`` of ``world`` gets, and its ``len(loader)`` (ranks simulated
    through rank_and_world, which the loader asks in the main process)."""
    monkeypatch.setattr(dataset_module, "rank_and_world", lambda: (rank, world))
    loader = make_loader(shards, shuffle=False, **kwargs)
    return list(loader), len(loader)


@pytest.mark.filterwarnings("ignore:This DataLoader will create 3 worker processes")
@pytest.mark.parametrize("workers", [0, 1, 2, 3])
@pytest.mark.parametrize("layout", LAYOUTS)
def test_in_order_every_pair_comes_exactly_once_for_any_workers_ranks_and_batch_size(tiny_pairs, tmp_path, monkeypatch,
                                                                                    layout, workers):
    samples = first_shard_samples(tiny_pairs)
    shards = write_layout(tmp_path, samples, LAYOUTS[layout])
    keys = [s["__key__"] for s in samples]
    for world in (1, 2, 3):
        for batch_size in (1, 3, 4):
            got, lengths = [], []
            for rank in range(world):
                batches, length = load_as_rank(monkeypatch, rank, world, shards, batch_size=batch_size,
                                               num_workers=workers, maps=("depth",))
                where = (world, rank, batch_size)
                assert len(batches) == length, where  # len(loader): the batches this rank yields
                sizes = [len(b["__key__"]) for b in batches]
                assert all(n == batch_size for n in sizes[:-1]) and all(b["src"].shape[0] == n for b, n in zip(batches, sizes)), where
                got += [k for b in batches for k in b["__key__"]]
                lengths.append(length)
            assert sorted(got) == keys and len(got) == len(keys), (world, batch_size)
            assert sum(lengths) == -(-len(keys) // batch_size) and max(lengths) - min(lengths) <= 1
    # A short last batch holds its own pairs' data, row for row.
    last = load_as_rank(monkeypatch, 0, 1, shards, batch_size=4, num_workers=workers)[0][-1]
    by_key = {s["__key__"]: s for s in samples}
    assert len(last["__key__"]) == 2
    for i, key in enumerate(last["__key__"]):
        depth = cv2.imdecode(np.frombuffer(by_key[key]["src_depth.png"], np.uint8), cv2.IMREAD_UNCHANGED)
        np.testing.assert_allclose(last["src_depth"][i].numpy(), depth * 0.001, atol=1e-6)


def test_in_order_with_one_reader_keeps_the_shards_order(tiny_pairs):
    ordered = [k for b in make_loader(tiny_pairs, batch_size=3, num_workers=0, shuffle=False) for k in b["__key__"]]
    assert ordered == list(all_records(tiny_pairs))


@pytest.mark.parametrize("split", ["train", "val"])
def test_in_order_a_split_of_a_pair_dataset_comes_whole(tiny_pairs, split):
    # The case: a split's shards, two workers, a batch size that leaves a short batch.
    import pyarrow.parquet as pq

    index = pq.read_table(tiny_pairs / "pairs.parquet").to_pylist()
    loader = make_loader(tiny_pairs, split=split, batch_size=4, num_workers=2, shuffle=False)
    keys = [k for b in loader for k in b["__key__"]]
    assert sorted(keys) == sorted(r["key"] for r in index if r["split"] == split)
    assert len(keys) == len(set(keys)) and len(loader) == -(-len(keys) // 4)


def test_in_order_epoch_pairs_takes_the_first_pairs_and_no_more_than_there_are(tiny_pairs, tmp_path):
    samples = first_shard_samples(tiny_pairs)
    shards = write_layout(tmp_path, samples, [4, 6])
    loader = make_loader(shards, batch_size=3, num_workers=2, shuffle=False, epoch_pairs=7)
    assert sorted(k for b in loader for k in b["__key__"]) == [s["__key__"] for s in samples[:7]]
    with pytest.raises(ValueError, match="epoch_pairs 11 is more than the 10 pairs"):
        make_loader(shards, batch_size=3, shuffle=False, epoch_pairs=11)


def test_in_order_remote_shards_need_epoch_pairs_and_then_come_once(tiny_pairs, tmp_path, monkeypatch):
    samples = first_shard_samples(tiny_pairs)
    shards = [f"pipe:cat {s}" for s in write_layout(tmp_path, samples, [3, 0, 7])]
    with pytest.raises(ValueError, match="epoch_pairs is needed"):
        make_loader(shards, batch_size=2, shuffle=False)
    got = []
    for rank in range(2):
        got += [k for b in load_as_rank(monkeypatch, rank, 2, shards, batch_size=3, num_workers=2, epoch_pairs=10)[0]
                for k in b["__key__"]]
    assert sorted(got) == [s["__key__"] for s in samples]


def test_shards_that_hold_no_pair_are_refused(tiny_pairs, tmp_path):
    empty = write_pair_shard(tmp_path / "empty.tar", [])
    with pytest.raises(DatasetError, match="hold no pairs"):
        make_loader([empty, empty], batch_size=2)


# --- exact shuffled epochs: every pair once, one global order, resumable ---------------------

def steps_of(tiny_pairs, monkeypatch, world, workers, epochs=2, global_batch=8, state=None, **kwargs):
    """Per epoch, per step, the global batch's keys and rays as ``world`` ranks (each simulated
    in turn through rank_and_world) with ``workers`` workers see them: each rank's slice, in rank
    order. ``state``: a loader state the loaders resume from."""
    per_rank = []
    for rank in range(world):
        monkeypatch.setattr(dataset_module, "rank_and_world", lambda rank=rank: (rank, world))
        loader = make_loader(tiny_pairs, batch_size=global_batch // world, num_workers=workers, rays=4, **kwargs)
        if state is not None:
            loader.load_state_dict(state)
        epochs_seen = []
        for epoch in range(epochs):
            if epoch or state is None:
                loader.set_epoch(loader.epoch + 1 if epoch else 0)
            epochs_seen.append([(b["__key__"], b["rays_uv"]) for b in loader])
        per_rank.append(epochs_seen)
    merged = []
    for epoch in range(epochs):
        steps = zip(*[per_rank[r][epoch] for r in range(world)])
        merged.append([([k for keys, _ in parts for k in keys], torch.cat([uv for _, uv in parts])) for parts in steps])
    return merged


def same_steps(a, b) -> bool:
    return all(len(x) == len(y) and all(ka == kb and torch.equal(ua, ub) for (ka, ua), (kb, ub) in zip(x, y))
               for x, y in zip(a, b))


def test_an_exact_epoch_holds_every_pair_once_and_epochs_differ(tiny_pairs, monkeypatch):
    every = sorted(all_records(tiny_pairs))  # 30 pairs: 3 global batches of 8, 6 pairs dropped each epoch
    epochs = steps_of(tiny_pairs, monkeypatch, world=1, workers=0, epochs=3)
    for steps in epochs:
        keys = [k for batch, _ in steps for k in batch]
        assert len(steps) == len(every) // 8 and len(keys) == len(set(keys)) == 24 and set(keys) <= set(every)
    assert len({tuple(k for batch, _ in steps for k in batch) for steps in epochs}) == 3
    seen = {k for steps in epochs for batch, _ in steps for k in batch}
    assert len(seen) > 24  # the pairs dropped change from epoch to epoch


@pytest.mark.filterwarnings("ignore:This DataLoader will create")
def test_the_global_batches_are_the_same_for_any_workers_and_world_size(tiny_pairs, monkeypatch):
    # Issue 28: every reader had its own generator, so other workers or ranks gave other pairs.
    reference = steps_of(tiny_pairs, monkeypatch, world=1, workers=0)
    for world, workers in [(1, 1), (1, 2), (2, 0), (2, 2), (4, 1)]:
        assert same_steps(steps_of(tiny_pairs, monkeypatch, world=world, workers=workers), reference), (world, workers)


def test_a_resumed_stream_goes_on_with_the_same_batches_on_any_workers_and_world(tiny_pairs, monkeypatch):
    reference = steps_of(tiny_pairs, monkeypatch, world=1, workers=0, epochs=2)
    monkeypatch.setattr(dataset_module, "rank_and_world", lambda: (0, 1))
    loader = make_loader(tiny_pairs, batch_size=8, num_workers=2, rays=4)
    taken = [b["__key__"] for b in itertools.islice(loader, 2)]  # stopped after step 2 of epoch 0
    assert taken == [keys for keys, _ in reference[0][:2]]
    state = loader.state_dict()
    assert (state["epoch"], state["batches"], state["global_batch"], state["pairs"]) == (0, 2, 8, 30)
    for world, workers in [(1, 0), (2, 2), (4, 0)]:
        resumed = steps_of(tiny_pairs, monkeypatch, world=world, workers=workers, epochs=2, state=state)
        assert same_steps(resumed, [reference[0][2:], reference[1]]), (world, workers)
    at_end = dict(state, batches=3)  # an epoch read to its end resumes at the next one's start
    monkeypatch.setattr(dataset_module, "rank_and_world", lambda: (0, 1))
    loader.load_state_dict(at_end)
    assert list(loader) == [] and len(loader) == 0
    for _ in loader:
        pass
    assert loader.state_dict()["epoch"] == 1 and loader.state_dict()["batches"] == 0


def test_a_resume_of_other_data_or_order_is_refused_in_one_line(tiny_pairs, monkeypatch):
    monkeypatch.setattr(dataset_module, "rank_and_world", lambda: (0, 1))
    state = make_loader(tiny_pairs, batch_size=8, num_workers=0).state_dict()
    for kwargs, message in [(dict(seed=1), "its seed was 0, now 1"),
                            (dict(batch_size=4), "its global_batch was 8, now 4"),
                            (dict(split="val"), "its pairs was 30, now 27"),
                            (dict(shuffle_block=2), "its shuffle_block was None, now 2")]:
        loader = make_loader(tiny_pairs, **{"batch_size": 8, "num_workers": 0, **kwargs})
        with pytest.raises(DatasetError, match=message) as e:
            loader.load_state_dict(state, "ck.pt")
        assert str(e.value).startswith("ck.pt: cannot resume its data stream") and "\n" not in str(e.value)


def test_persistent_workers_take_a_resumed_start_and_then_whole_epochs(tiny_pairs, monkeypatch):
    reference = steps_of(tiny_pairs, monkeypatch, world=1, workers=0, epochs=2)
    monkeypatch.setattr(dataset_module, "rank_and_world", lambda: (0, 1))
    loader = make_loader(tiny_pairs, batch_size=8, num_workers=2, rays=4, persistent_workers=True)
    loader.load_state_dict(dict(loader.state_dict(), batches=1))
    first = [b["__key__"] for b in loader]
    loader.set_epoch(1)
    second = [b["__key__"] for b in loader]
    loader.close()
    assert first == [k for k, _ in reference[0][1:]] and second == [k for k, _ in reference[1]]


def test_exact_epochs_refuse_epoch_pairs_remote_shards_and_fewer_pairs_than_a_global_batch(tiny_pairs, tmp_path):
    with pytest.raises(ValueError, match="epoch_pairs applies to sampling='resample'"):
        make_loader(tiny_pairs, batch_size=2, epoch_pairs=10)
    shard = write_layout(tmp_path, first_shard_samples(tiny_pairs), [10])[0]
    with pytest.raises(ValueError, match="not one"):
        make_loader([f"pipe:cat {shard}"], batch_size=2)
    with pytest.raises(DatasetError, match="10 pairs, fewer than one global batch of 16"):
        make_loader([shard], batch_size=16)


@pytest.mark.parametrize("settings,field,message", [
    ({"batch_size": 0}, "batch_size", "must be at least 1, got 0"),
    ({"epoch_pairs": 0}, "epoch_pairs", "must be at least 1, got 0"),
    ({"shuffle_block": 0}, "shuffle_block", "must be at least 1, got 0"),
    ({"rays": 0}, "rays", "must be at least 1, got 0"),
    ({"batch_size": float("nan")}, "batch_size", "must be a finite number (at least 1), got nan"),
    ({"sampling": "random"}, "sampling", "must be one of exact, resample, got 'random'"),
    ({"maps": ("depth", "normals")}, "maps", ": unknown maps ['normals'] (choose from depth, inst"),  # and any map added
])
def test_a_loader_setting_out_of_its_range_is_an_error_naming_its_field(tiny_pairs, settings, field, message):
    from nrc_data.loading.dataset import LoaderConfig
    from nrc_data.run.errors import ConfigError

    for make in (lambda: LoaderConfig(**{"batch_size": 2, **settings}),
                 lambda: make_loader(tiny_pairs, **{"batch_size": 2, **settings})):
        with pytest.raises(ConfigError) as raised:
            make()
        assert raised.value.field == field and raised.value.message.startswith(message)


def test_make_loader_takes_its_defaults_from_loader_config_and_states_none_itself():
    import ast
    import dataclasses
    import inspect

    from nrc_data.loading.dataset import LoaderConfig

    fields = {f.name: f.default for f in dataclasses.fields(LoaderConfig)}
    parameters = inspect.signature(make_loader).parameters
    shared = [name for name in parameters if name in fields]
    assert set(shared) == set(fields)  # every setting of the loader's config can be given
    assert {name: parameters[name].default for name in shared if name != "batch_size"} == {
        name: default for name, default in fields.items() if name != "batch_size"}
    source = ast.parse(inspect.getsource(make_loader)).body[0].args
    written = dict(zip([a.arg for a in source.args][-len(source.defaults):], source.defaults))
    assert {name: ast.unparse(written[name]) for name in shared if name in written} == {
        name: f"LoaderConfig.{name}" for name in shared if name != "batch_size"}


def _keys_per_step_main(rank, world, init, shards, out):
    # A timeout: a rank left waiting in a collective fails the test instead of hanging it (generous:
    # on a busy machine the other ranks may be slow to come).
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world,
                            timeout=datetime.timedelta(seconds=300))
    loader = make_loader(shards, batch_size=8 // world, num_workers=0)
    steps = []
    for batch in loader:
        parts = [None] * world
        dist.all_gather_object(parts, batch["__key__"])  # a collective every step, as DDP's: a rank run dry hangs
        steps.append([k for part in parts for k in part])
    with open(os.path.join(out, f"rank{rank}.json"), "w") as f:
        json.dump({"steps": steps, "len": len(loader)}, f)
    dist.destroy_process_group()


@pytest.mark.parametrize("world", [2, 4])
def test_ranks_of_a_real_process_group_see_the_global_batches_of_one_process(tiny_pairs, tmp_path, world):
    samples = list(all_records(tiny_pairs).values())
    shards = write_layout(tmp_path, samples, [17, 9, 4])  # uneven shards: no rank may run dry
    reference = [b["__key__"] for b in make_loader(shards, batch_size=8, num_workers=0)]
    torch_mp.spawn(_keys_per_step_main, args=(world, f"file://{tmp_path}/init", shards, str(tmp_path)),
                   nprocs=world, join=True)
    for rank in range(world):
        assert json.loads((tmp_path / f"rank{rank}.json").read_text()) == {"steps": reference, "len": 3}


@pytest.mark.parametrize("compact", [False, True])
def test_maps_asked_for_by_name_deliver_normals_channels_first_as_the_stored_pngs_say(normal_pairs, compact):
    from nrc_data.contract.codecs import decode_png16x3
    from nrc_data.loading import expand_compact

    loader = make_loader(normal_pairs, batch_size=2, num_workers=0, shuffle=False, maps=("depth", "normal"),
                         compact=compact)
    batch = next(iter(loader))
    assert "src_inst" not in batch and tuple(batch["src_depth"].shape) == (2, 64, 64)
    if compact:
        assert batch["tgt_normal"].dtype == torch.uint16
        batch = expand_compact(batch)
    samples = all_records(normal_pairs)
    for side in ("src", "tgt"):
        normal = batch[f"{side}_normal"]
        assert tuple(normal.shape) == (2, 3, 64, 64) and normal.dtype == torch.float32
        for row, key in enumerate(batch["__key__"]):
            stored = decode_png16x3(samples[key][f"{side}_normal.png"]).astype(np.float64)
            np.testing.assert_allclose(normal[row].numpy(), ((stored - 32768) / 32767).transpose(2, 0, 1), atol=1e-6)
    np.testing.assert_allclose(torch.linalg.vector_norm(batch["tgt_normal"], dim=1).numpy(), 1, atol=1e-4)
    assert "src_normal" not in next(iter(make_loader(normal_pairs, batch_size=2, num_workers=0, shuffle=False)))
# --- remote shards: through the cache, the stream of a local copy -----------------------------

@pytest.mark.filterwarnings("ignore:This DataLoader will create")
def test_exact_epochs_from_a_url_are_those_of_a_local_copy_with_its_shuffle_block(served, tmp_path, monkeypatch):
    from nrc_data.loading.dataset import REMOTE_SHUFFLE_BLOCK

    local = steps_of(served.root, monkeypatch, world=1, workers=0, shuffle_block=REMOTE_SHUFFLE_BLOCK)
    for world, workers in [(1, 0), (1, 2), (2, 1)]:
        remote = steps_of(served.url, monkeypatch, world=world, workers=workers, cache_dir=tmp_path / "cache")
        assert same_steps(remote, local), (world, workers)  # keys and rays, step for step
    shards = {k: n for k, n in served.gets.items() if k.endswith(".tar")}
    assert len(shards) == 3 and set(shards.values()) == {1}  # each fetched once, by one reader of the machine
    monkeypatch.setattr(dataset_module, "rank_and_world", lambda: (0, 1))
    batch = next(iter(make_loader(served.url, batch_size=8, num_workers=0, cache_dir=tmp_path / "cache")))
    again = next(iter(make_loader(served.root, batch_size=8, num_workers=0, shuffle_block=REMOTE_SHUFFLE_BLOCK)))
    assert all(torch.equal(batch[k], again[k]) for k in again if k not in ("__key__", "__url__"))
    assert batch["__url__"][0].startswith(f"{served.url}/train/pairs-")


def test_a_stream_from_a_url_resumes_from_its_state_there_or_on_a_local_copy(served, tmp_path, monkeypatch):
    monkeypatch.setattr(dataset_module, "rank_and_world", lambda: (0, 1))
    cache = tmp_path / "cache"
    whole = [b["__key__"] for b in make_loader(served.url, batch_size=4, num_workers=0, cache_dir=cache)]
    loader = make_loader(served.url, batch_size=4, num_workers=2, cache_dir=cache)
    taken = [b["__key__"] for b in itertools.islice(loader, 3)]
    state = loader.state_dict()
    assert taken == whole[:3] and state["shuffle_block"] == 16
    assert state["manifest_sha256"] == hashlib.sha256((served.root / "manifest.json").read_bytes()).hexdigest()
    for shards, kwargs in [(served.url, {"cache_dir": cache}), (served.root, {"shuffle_block": 16})]:
        resumed = make_loader(shards, batch_size=4, num_workers=1, **kwargs)
        resumed.load_state_dict(state)
        assert [b["__key__"] for b in resumed] == whole[3:], shards
    with pytest.raises(DatasetError, match="its shuffle_block was 16, now None"):
        make_loader(served.root, batch_size=4, num_workers=0).load_state_dict(state)


@pytest.fixture(scope="module")
def one_pair_shards(tiny_dataset, tmp_path_factory):
    """The tiny dataset's pairs, one a shard (30 train shards)."""
    from nrc_data.datasets.shard import ShardConfig, shard

    out = tmp_path_factory.mktemp("pairs1") / "pairs"
    shard(tiny_dataset, out, ShardConfig(window=5, pairs_per_window=2, pairs_per_shard=1, seed=3,
                                         split=(("train", 0.34), ("val", 0.33), ("test", 0.33))))
    return out


def cache_files(root) -> dict[str, int]:
    """The files of the cache's shards and downloads, by name, with their sizes; one its reader's
    fetches delete or rename as it is listed is left out."""
    files = {}
    for entry in os.scandir(root):
        if entry.name.endswith((".tar", ".tmp")):
            with contextlib.suppress(FileNotFoundError):
                files[entry.name] = entry.stat().st_size
    return files


def test_a_cache_ten_times_smaller_than_the_data_stays_within_its_limit_and_fetches_a_shard_once_an_epoch(
        one_pair_shards, tmp_path, monkeypatch):
    server = FileServer(one_pair_shards)
    try:
        sizes = [e["bytes"] for e in json.loads((one_pair_shards / "manifest.json").read_text())["shards"]
                 if e["path"].startswith("train/")]
        limit, cache = sum(sizes) // 10, tmp_path / "cache"
        assert limit >= 2 * max(sizes)  # what a reader of blocks of one shard holds at once
        monkeypatch.setattr(dataset_module, "rank_and_world", lambda: (0, 1))
        loader = make_loader(server.url, batch_size=2, num_workers=0, shuffle_block=1, cache_dir=cache,
                             cache_limit=limit)
        most, at_most = 0, {}
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # past its limit would be said
            for epoch in range(2):
                loader.set_epoch(epoch)
                for _ in loader:
                    files = cache_files(cache)
                    if sum(files.values()) > most:
                        most, at_most = sum(files.values()), files
        assert 0 < most <= limit, f"the cache held {most} bytes, past its limit of {limit}: {at_most}"
        fetches = [n for k, n in server.gets.items() if k.startswith("train/")]
        assert len(fetches) == len(sizes) and max(fetches) == 2  # no thrashing: at most once an epoch
        assert sum(fetches) >= 2 * len(sizes) - limit // min(sizes)  # those kept from epoch 0 fetched once
    finally:
        server.stop()


def test_resampled_and_in_order_epochs_read_a_url_through_the_cache_without_epoch_pairs(served, tmp_path):
    every = sorted(all_records(served.root, "val"))
    in_order = make_loader(served.url, split="val", batch_size=4, num_workers=2, shuffle=False, cache_dir=tmp_path)
    assert sorted(k for b in in_order for k in b["__key__"]) == every
    resampled = make_loader(served.url, split="val", batch_size=3, num_workers=1, sampling="resample", cache_dir=tmp_path)
    assert len(resampled) == len(every) // 3 and all(len(b["__key__"]) == 3 for b in resampled)
    assert {k.split("/")[0] for k in served.gets} <= {"manifest.json", "val"}


def test_exact_epochs_from_s3_are_those_of_the_local_copy(s3_env, tiny_pairs, tmp_path, monkeypatch):
    url = s3_env.upload_tree(tiny_pairs, "loader-test/pairs")
    monkeypatch.setattr(dataset_module, "rank_and_world", lambda: (0, 1))
    remote = [b["__key__"] for b in make_loader(url, batch_size=4, num_workers=1, cache_dir=tmp_path)]
    assert remote == [b["__key__"] for b in make_loader(tiny_pairs, batch_size=4, num_workers=0, shuffle_block=16)]


@pytest.mark.parametrize("fault", ["changed", "down"])
def test_a_fault_met_by_a_worker_mid_epoch_is_one_line_naming_the_shard(fault, served, tmp_path, monkeypatch,
                                                                        quick_retries):
    monkeypatch.setattr(dataset_module, "rank_and_world", lambda: (0, 1))
    loader = make_loader(served.url, batch_size=4, num_workers=2, cache_dir=tmp_path)  # its manifest read
    if fault == "changed":  # every shard: whichever a worker fetches first
        for shard in (served.root / "train").glob("*.tar"):
            data = bytearray(shard.read_bytes())
            data[1000] ^= 0xFF
            shard.write_bytes(bytes(data))
        said = "its sha256 differs from its manifest's: the shard changed on the server since its manifest was written"
    else:
        served.stop()
        said = "cannot fetch after 3 tries \\(.*refused"
    with pytest.raises(DatasetError, match=f"^{served.url}/train/pairs-00000[0-2].tar: {said}") as e:
        list(loader)
    assert "\n" not in str(e.value)
    assert [p.name for p in tmp_path.iterdir() if p.suffix == ".tar"] == []  # no copy kept
    ShardCache(tmp_path)  # the next run's: the downloads the stopped workers had in flight are swept
    assert [p.name for p in tmp_path.iterdir() if p.suffix == ".tmp"] == []


def test_remote_shards_are_read_by_their_pair_datasets_index_and_by_their_headers_across_datasets(
        served, tmp_path, monkeypatch):
    from nrc_data.loading.catalog import PairCatalog

    monkeypatch.setattr(dataset_module, "rank_and_world", lambda: (0, 1))
    shutil.copytree(served.root, served.root / "other", ignore=shutil.ignore_patterns("other"))
    a, b = "train/pairs-000000.tar", "other/train/pairs-000001.tar"

    def keys(shards, **kwargs):
        return [b["__key__"] for b in make_loader(shards, batch_size=4, num_workers=0, **kwargs)]

    local = keys(served.root, shuffle_block=16)
    across = keys([str(served.root / a), str(served.root / b)], shuffle_block=16)
    from_tars = PairCatalog.from_tars
    walked = []
    monkeypatch.setattr(PairCatalog, "from_tars", classmethod(lambda cls, urls, members: walked.append(urls) or
                                                              from_tars(urls, members)))
    assert keys(served.url, cache_dir=tmp_path / "cache") == local
    assert walked == [] and served.gets["pairs.parquet"] == 1  # the index, fetched once; no header walked
    assert keys(served.url, cache_dir=tmp_path / "cache") == local  # another loader (train makes two; ranks)
    assert served.gets["pairs.parquet"] == 1  # reads the cache's copy
    assert keys([f"{served.url}/{a}", f"{served.url}/{b}"], cache_dir=tmp_path / "cache") == across
    assert len(walked) == 2  # shards of two datasets: each one's headers
    manifest = json.loads((served.root / "manifest.json").read_text())
    kept = tmp_path / "cache" / f"index-{manifest['index']['sha256']}.parquet"
    kept.write_bytes(b"PAR1 damaged in the cache")
    assert keys(served.url, cache_dir=tmp_path / "cache") == local and served.gets["pairs.parquet"] == 2  # fetched again
    (served.root / "pairs.parquet").write_bytes(b"PAR1 written anew")
    assert keys(served.url, cache_dir=tmp_path / "cache") == local  # the cache's copy is the manifest's index
    with pytest.raises(DatasetError, match=f"^{served.url}/pairs.parquet: sha256 differs from its manifest's: the "
                                           "index changed since its manifest was written$"):
        make_loader(served.url, batch_size=4, num_workers=0, cache_dir=tmp_path / "fresh")
    assert not list((tmp_path / "fresh").glob("index-*.parquet"))  # bytes not the manifest's are not kept
