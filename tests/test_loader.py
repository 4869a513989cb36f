"""The streaming loader: batches as documented, exact epochs on every rank, corrupt samples
skipped and counted."""

import datetime
import json
import os
import shutil
import signal
import warnings
import zlib

import cv2
import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as torch_mp
import webdataset as wds

import nrc_data.loading.dataset as dataset_module
from nrc_data.contract.tar import TarShardWriter
from nrc_data.loading import make_loader
from nrc_data.loading.shards import resolve_shards
from nrc_data.run.errors import DatasetError


def all_records(pairs_root, split="train"):
    out = {}
    for tar in sorted((pairs_root / split).glob("*.tar")):
        for s in wds.WebDataset(str(tar), shardshuffle=False):
            out[s["__key__"]] = s
    return out


def write_shard(path, samples, edit=lambda key, name, data: data):
    """A pair shard of ``samples`` (webdataset dicts), each member's bytes through ``edit``;
    members ``edit`` returns None for are left out."""
    with open(path, "wb") as f:
        writer = TarShardWriter(f)
        for s in samples:
            for name in sorted(k for k in s if not k.startswith("__")):
                data = edit(s["__key__"], name, s[name])
                if data is not None:
                    writer.add(f"{s['__key__']}.{name}", data)
        writer.close()
    return str(path)


def first_shard_samples(pairs_root):
    return list(wds.WebDataset(str(sorted((pairs_root / "train").glob("*.tar"))[0]), shardshuffle=False))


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


def test_poses_depth_and_rays_equal_the_pair_records(tiny_pairs):
    records = all_records(tiny_pairs)
    batch = next(iter(make_loader(tiny_pairs, batch_size=4, num_workers=0, rays=32)))
    for i, key in enumerate(batch["__key__"]):
        sample = records[key]
        record = json.loads(sample["json"])
        np.testing.assert_allclose(batch["src_cam2world"][i].numpy(), record["src_cam2world"], atol=1e-6)
        np.testing.assert_allclose(batch["K_tgt"][i].numpy(), record["K_tgt"], atol=1e-5)
        depth_mm = cv2.imdecode(np.frombuffer(sample["tgt_depth.png"], np.uint8), cv2.IMREAD_UNCHANGED)
        assert depth_mm.max() > 255  # 16-bit values, which an 8-bit decoder would have lost
        np.testing.assert_allclose(batch["tgt_depth"][i].numpy(), depth_mm * 0.001, atol=1e-6)
        # Images and ids too, in every row (all but a batch's first are decoded in place).
        ids = cv2.imdecode(np.frombuffer(sample["src_inst.png"], np.uint8), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(batch["src_inst"][i].numpy(), ids)
        rgb = cv2.imdecode(np.frombuffer(sample["tgt.jpg"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        assert np.abs(batch["tgt"][i].permute(1, 2, 0).numpy() * 255 - rgb).max() < 2.01
        # Each ray starts at the target camera, its colour is the target pixel, and its
        # point at the pixel's depth projects back onto that pixel.
        u, v = batch["rays_uv"][i, :, 0], batch["rays_uv"][i, :, 1]
        np.testing.assert_allclose(batch["rays_rgb"][i].numpy(), batch["tgt"][i][:, v, u].T.numpy())
        np.testing.assert_allclose(batch["rays_o"][i].numpy(), np.tile(np.array(record["tgt_cam2world"])[:3, 3], (32, 1)), atol=1e-5)
        T = np.array(record["tgt_cam2world"])
        z = batch["rays_depth"][i].numpy()
        d = batch["rays_d"][i].numpy()
        cam_z = d @ T[:3, 2]  # cosine to the optical axis
        points = batch["rays_o"][i].numpy() + d * (z / cam_z)[:, None]
        pc = (points - T[:3, 3]) @ T[:3, :3]
        K = np.array(record["K_tgt"])
        np.testing.assert_allclose(K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2], u.numpy() + 0.5, atol=1e-3)
        np.testing.assert_allclose(K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2], v.numpy() + 0.5, atol=1e-3)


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


def test_shuffling_mixes_and_no_shuffle_reads_in_order(tiny_pairs):
    ordered = [k for b in make_loader(tiny_pairs, batch_size=2, num_workers=0, shuffle=False) for k in b["__key__"]]
    assert ordered == sorted(ordered)
    shuffled = [k for b in make_loader(tiny_pairs, batch_size=2, num_workers=0) for k in b["__key__"]]
    assert shuffled != sorted(shuffled)


def zero_tail(data):  # a JPEG that no longer decodes
    return data[:40] + b"\x00" * (len(data) - 40)


def taller_in_header(data):  # one flipped bit of the JPEG frame header: 48 rows read as 8240
    d = bytearray(data)
    d[d.index(b"\xff\xc0") + 5] ^= 0x20
    return bytes(d)


def png_claiming(width, height):
    """A 16-bit grey PNG, CRCs valid, whose header claims ``width`` x ``height`` for 4 pixels."""
    def chunk(kind, body):
        return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")
    header = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([16, 0, 0, 0, 0])
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(bytes(10)))
            + chunk(b"IEND", b""))


@pytest.mark.parametrize("workers, batch_size", [(0, 1), (0, 3), (1, 3)])
@pytest.mark.parametrize("member, spoil", [("tgt.jpg", zero_tail), ("tgt.jpg", taller_in_header),
                                           ("src_depth.png", lambda data: png_claiming(2**31 - 1, 2**31 - 1)),
                                           ("src_depth.png", lambda data: png_claiming(0, 5)),
                                           ("tgt_inst.png", lambda data: b""),
                                           ("json", lambda data: json.dumps({**json.loads(data), "K_tgt": [[1, 2, 3]]}).encode()),
                                           ("json", lambda data: json.dumps({**json.loads(data), "src_cam2world": 5}).encode())])
def test_a_corrupt_image_is_skipped_counted_and_named(tiny_pairs, tmp_path, workers, batch_size, member, spoil):
    # batch_size 3 puts the corrupt sample in a batch's third row, decoded in place: the next
    # sample must take the row whole, and damage must not pass for another image size.
    samples = first_shard_samples(tiny_pairs)
    bad = samples[2]["__key__"]
    path = write_shard(tmp_path / "bad.tar", samples, lambda key, name, data: spoil(data) if key == bad and name == member else data)
    loader = make_loader(path, batch_size=batch_size, num_workers=workers, shuffle=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        batches = list(loader)
    good = [s for s in samples if s["__key__"] != bad]
    assert [k for b in batches for k in b["__key__"]] == [s["__key__"] for s in good]
    assert len(batches) == -(-len(good) // batch_size)  # batches filled past the corrupt sample
    assert loader.skipped == 1
    if workers == 0:  # a worker's warning goes to its own stderr
        assert any(bad in str(w.message) and "bad.tar" in str(w.message) for w in caught)
    rows = [(b, i) for b in batches for i in range(len(b["__key__"]))]
    for (batch, i), sample in zip(rows, good):  # every row its own sample's, none stale
        depth = cv2.imdecode(np.frombuffer(sample["src_depth.png"], np.uint8), cv2.IMREAD_UNCHANGED)
        np.testing.assert_allclose(batch["src_depth"][i].numpy(), depth * 0.001, atol=1e-6)
        np.testing.assert_allclose(batch["K_src"][i].numpy(), json.loads(sample["json"])["K_src"], atol=1e-5)


def test_a_missing_required_field_is_a_clear_error_with_workers_or_without(tiny_pairs, tmp_path):
    shard = write_shard(tmp_path / "nojson.tar", first_shard_samples(tiny_pairs),
                        lambda key, name, data: None if name == "json" else data)
    messages = []
    for workers in (0, 1):
        with pytest.raises(DatasetError, match="lacks its json field") as e:
            next(iter(make_loader(shard, batch_size=1, num_workers=workers, epoch_pairs=4, shuffle=False)))
        messages.append(str(e.value))
    assert messages[0] == messages[1] and "\n" not in messages[1]  # not torch's traceback of the worker


def test_a_batch_of_mixed_sizes_is_a_clear_error(tiny_pairs, tmp_path):
    samples = first_shard_samples(tiny_pairs)
    first, odd = samples[0]["__key__"], samples[1]["__key__"]

    def shrink(key, name, data):  # the second sample's source image at half size
        if key != odd or name != "src.jpg":
            return data
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        return cv2.imencode(".jpg", cv2.resize(image, (24, 24)))[1].tobytes()

    loader = make_loader(write_shard(tmp_path / "mixed.tar", samples, shrink), batch_size=2, num_workers=0,
                         shuffle=False, epoch_pairs=4)
    with pytest.raises(DatasetError, match=f"mixed.tar: sample {odd}: src is \\(24, 24, 3\\) uint8, in the batch's first sample {first} \\(48, 48, 3\\)"):
        next(iter(loader))
    # Larger, a depth map larger, and a depth map missing: each named, none a stale row.
    for edit, member, says in [(lambda data: cv2.imencode(".jpg", np.zeros((64, 64, 3), np.uint8))[1].tobytes(), "src.jpg", "src is \\(64, 64, 3\\) uint8"),
                       (lambda data: cv2.imencode(".png", np.ones((64, 64), np.uint16))[1].tobytes(), "tgt_depth.png", "tgt_depth is \\(64, 64\\) uint16"),
                       (lambda data: None, "tgt_depth.png", "tgt_depth is missing")]:
        def change(key, name, data, edit=edit, member=member):
            return edit(data) if key == odd and name == member else data
        path = write_shard(tmp_path / "mixed.tar", samples, change)
        with pytest.raises(DatasetError, match=f"sample {odd}: {says}, in the batch's first sample {first}"):
            next(iter(make_loader(path, batch_size=2, num_workers=0, shuffle=False, epoch_pairs=4)))


@pytest.mark.parametrize("compact", [False, True])
def test_a_worker_delivers_what_one_process_does_and_held_batches_stay_intact(tiny_pairs, compact):
    # One worker draws with the same generators as the main process alone. Holding every
    # batch of an epoch longer than the worker's ring of shared slabs checks that the main
    # process hands out its own copies: a reused slab would overwrite earlier batches.
    kwargs = dict(batch_size=2, rays=8, seed=3, compact=compact)
    alone = list(make_loader(tiny_pairs, num_workers=0, **kwargs))
    loader = make_loader(tiny_pairs, num_workers=1, **kwargs)
    with_worker = list(loader)
    assert len(alone) == len(with_worker) == len(loader) > 3 * loader.stream.slabs_per_worker
    for a, b in zip(alone, with_worker):
        assert a.keys() == b.keys() and a["__key__"] == b["__key__"]
        for name in a.keys() - {"__key__", "__url__"}:
            assert a[name].dtype == b[name].dtype and torch.equal(a[name], b[name]), name


def test_a_loop_left_early_lets_the_next_epoch_run(tiny_pairs):
    loader = make_loader(tiny_pairs, batch_size=1, num_workers=2)
    for _ in loader:
        break  # workers may be waiting for a slab the main process holds
    assert sum(1 for _ in loader) == len(loader)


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
    with pytest.raises(DatasetError, match="no shards in split"):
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


def test_pipe_urls_stream(tiny_pairs):
    urls, counts = resolve_shards(tiny_pairs, "val")
    loader = make_loader([f"pipe:cat {u}" for u in urls], batch_size=2, num_workers=0, epoch_pairs=sum(counts), shuffle=False)
    assert sum(len(b["__key__"]) for b in loader) == sum(counts)


def _rank_main(rank, world, init, shards, out, epoch_pairs):
    # A short timeout: a rank left waiting in a collective fails the test instead of hanging it.
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world, timeout=datetime.timedelta(seconds=60))
    loader = make_loader(shards, batch_size=2, num_workers=1, epoch_pairs=epoch_pairs)
    n = 0
    for batch in loader:
        total = torch.tensor([batch["src"].shape[0]])
        dist.all_reduce(total)  # what DDP does every step: a rank that ran dry would hang here
        n += 1
    with open(os.path.join(out, f"rank{rank}.json"), "w") as f:
        json.dump({"batches": n, "len": len(loader)}, f)
    dist.destroy_process_group()


def test_two_ranks_over_three_uneven_shards_yield_equal_batch_counts(tiny_pairs, tmp_path):
    samples = first_shard_samples(tiny_pairs)
    shards = [write_shard(tmp_path / f"uneven-{i}.tar", samples[a:b]) for i, (a, b) in enumerate([(0, 5), (5, 7), (7, 8)])]  # 5, 2, 1 pairs
    torch_mp.spawn(_rank_main, args=(2, f"file://{tmp_path}/init", shards, str(tmp_path), 8), nprocs=2, join=True)
    counts = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    assert counts[0] == counts[1] == {"batches": 2, "len": 2}


# --- in order: every pair exactly once -------------------------------------------------------

LAYOUTS = {"one shard": [10], "uneven, one empty": [5, 2, 0, 3], "more readers than shards": [6, 4]}


def write_layout(tmp_path, samples, sizes):
    """Consecutive runs of ``samples`` as shards of ``sizes`` (plain tars, no manifest)."""
    bounds = np.cumsum([0, *sizes])
    return [write_shard(tmp_path / f"part-{i}.tar", samples[a:b]) for i, (a, b) in enumerate(zip(bounds, bounds[1:]))]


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


# --- plain WebDataset tars: counted from their headers ---------------------------------------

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


def test_shards_that_hold_no_pair_are_refused(tiny_pairs, tmp_path):
    empty = write_shard(tmp_path / "empty.tar", [])
    with pytest.raises(DatasetError, match="hold no pairs"):
        make_loader([empty, empty], batch_size=2)


@pytest.mark.parametrize("workers", [0, 1])
def test_shuffled_shards_none_of_whose_samples_decodes_end_in_an_error_not_an_endless_stream(tiny_pairs, tmp_path,
                                                                                            workers):
    # The tars are intact (counted, read), but every sample is corrupt: the resampled stream
    # would skip them for ever. A good sample among them keeps the stream going.
    samples = first_shard_samples(tiny_pairs)
    corrupt = [write_shard(tmp_path / f"corrupt{i}.tar", samples, lambda key, name, data: zero_tail(data)
                           if name == "tgt.jpg" else data) for i in range(2)]
    empty = write_shard(tmp_path / "empty.tar", [])
    one_good = write_shard(tmp_path / "one_good.tar", samples, lambda key, name, data: zero_tail(data)
                           if name == "tgt.jpg" and key != samples[-1]["__key__"] else data)

    def on_alarm(*_):
        raise AssertionError("the loader is still skipping corrupt samples after 60 s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(60)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with pytest.raises(DatasetError, match="no sample in any of the 3 shards decodes") as e:
                list(make_loader(corrupt + [empty], batch_size=2, num_workers=workers, epoch_pairs=8))
            assert "\n" not in str(e.value)
            keys = [k for b in make_loader(corrupt + [one_good], batch_size=2, num_workers=workers, epoch_pairs=8)
                    for k in b["__key__"]]
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert keys == [samples[-1]["__key__"]] * 8
