"""Batch buffers (loading/slabs.py): slabs converted into the documented batch types, compact
batches expanded to the same, rows refused when a pair does not fit its batch, and a worker's
shared slabs that deliver what one process does, batches held past the ring's reuse intact."""

import numpy as np
import pytest
import torch

from nrc_data.loading import expand_compact, make_loader
from nrc_data.loading.slabs import SlabRing, convert_slab, store_row
from nrc_data.run.errors import DatasetError


def a_slab(rows=3, h=5, w=4, seed=0):
    """A slab as a worker decodes into it: images, maps, cameras and rays of ``rows`` pairs."""
    rng = np.random.default_rng(seed)
    slab = {side: rng.integers(0, 256, (rows, h, w, 3), dtype=np.uint8) for side in ("src", "tgt")}
    for name in ("src_depth", "tgt_depth", "src_inst", "tgt_inst"):
        slab[name] = rng.integers(0, 65536, (rows, h, w), dtype=np.uint16)
    slab["src_depth"][0, 0, 0], slab["src_depth"][0, 0, 1] = 0, 65535  # no depth, and the farthest
    slab["src"][0, 0, 0] = (0, 128, 255)
    slab["K_src"] = rng.normal(size=(rows, 3, 3)).astype(np.float32)
    slab["rays_uv"] = rng.integers(0, 4, (rows, 8, 2), dtype=np.int64)
    return slab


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


def test_a_slab_converts_to_the_documented_types_and_values():
    slab = a_slab()
    batch = convert_slab(slab)
    for side in ("src", "tgt"):  # (B, 3, H, W) float32 in [0, 1]
        assert batch[side].dtype == torch.float32 and tuple(batch[side].shape) == (3, 3, 5, 4)
        np.testing.assert_allclose(batch[side].numpy(), slab[side].transpose(0, 3, 1, 2) / 255.0, rtol=1e-6)
    assert batch["src"][0, :, 0, 0].tolist() == pytest.approx([0.0, 128 / 255, 1.0], rel=1e-6)
    for name in ("src_depth", "tgt_depth"):  # millimetres to float32 metres
        assert batch[name].dtype == torch.float32
        np.testing.assert_allclose(batch[name].numpy(), slab[name] * 0.001, rtol=1e-6)
    assert batch["src_depth"][0, 0, :2].tolist() == pytest.approx([0.0, 65.535], rel=1e-6)
    for name in ("src_inst", "tgt_inst"):
        assert batch[name].dtype == torch.int64
        np.testing.assert_array_equal(batch[name].numpy(), slab[name])
    assert batch["K_src"].dtype == torch.float32 and batch["rays_uv"].dtype == torch.int64
    np.testing.assert_array_equal(batch["K_src"].numpy(), slab["K_src"])
    np.testing.assert_array_equal(batch["rays_uv"].numpy(), slab["rays_uv"])
    short = convert_slab(slab, rows=2)  # a short batch: the slab's first rows
    assert {name: len(t) for name, t in short.items()} == {name: 2 for name in slab}
    np.testing.assert_array_equal(short["src_inst"].numpy(), slab["src_inst"][:2])


def test_a_compact_batch_keeps_the_stored_bytes_and_expands_to_the_full_batch():
    slab = a_slab()
    compact = convert_slab(slab, compact=True)
    assert compact["src"].dtype == torch.uint8 and tuple(compact["src"].shape) == (3, 3, 5, 4)
    np.testing.assert_array_equal(compact["tgt"].numpy(), slab["tgt"].transpose(0, 3, 1, 2))
    for name in ("src_depth", "tgt_depth", "src_inst", "tgt_inst"):
        assert compact[name].dtype == torch.uint16
        np.testing.assert_array_equal(compact[name].numpy(), slab[name])
    full, expanded = convert_slab(slab), expand_compact(compact)
    assert expanded.keys() == full.keys()
    for name in full:
        assert expanded[name].dtype == full[name].dtype, name
        torch.testing.assert_close(expanded[name], full[name], rtol=1e-6, atol=0, msg=name)
    assert expanded["src_depth"].max().item() == pytest.approx(65.535, rel=1e-6)  # uint16 read unsigned


def decoded_pair(key, h=5, w=4, seed=1, url="shard-0.tar"):
    """A pair as decode_pair gives it (with its rays' pixels)."""
    pair = {name: a[0] for name, a in a_slab(1, h, w, seed).items()}
    return {"__key__": key, "__url__": url, **pair}


def test_store_row_copies_a_pair_that_fits_and_refuses_one_that_does_not_naming_both_keys():
    ring = SlabRing(2)
    first = decoded_pair("p000000001")
    _, slab = ring.acquire(first, 3)
    store_row(first, slab, 0, "p000000001", slab)
    good = decoded_pair("p000000002", seed=2)
    store_row(good, slab, 1, "p000000001", slab)
    for name in slab:
        np.testing.assert_array_equal(slab[name][1], good[name])
    with pytest.raises(DatasetError) as e:
        store_row(decoded_pair("p000000007", h=6), slab, 2, "p000000001", ["src"])
    assert str(e.value) == ("shard-0.tar: sample p000000007: src is (6, 4, 3) uint8, in the batch's first sample "
                            "p000000001 (5, 4, 3) uint8")
    missing = decoded_pair("p000000008")
    del missing["tgt_depth"]
    with pytest.raises(DatasetError, match=r"sample p000000008: tgt_depth is missing, in the batch's first sample "
                                           r"p000000001 \(5, 4\) uint16"):
        store_row(missing, slab, 2, "p000000001", slab)
    extra = {**decoded_pair("p000000009"), "rays_depth": np.zeros(8, np.float32)}
    with pytest.raises(DatasetError, match="sample p000000009 has rays_depth, the batch's first sample p000000001 not"):
        store_row(extra, slab, 2, "p000000001", slab)


def test_a_ring_reuses_a_slab_of_the_same_fields_and_remakes_one_for_others():
    ring = SlabRing(2)
    slot0, a = ring.acquire(decoded_pair("p1"), 3)
    slot1, b = ring.acquire(decoded_pair("p2"), 3)
    slot2, c = ring.acquire(decoded_pair("p3"), 3)
    assert (slot0, slot1, slot2) == (0, 1, 0) and c is a and c is not b  # round robin, reused
    _, d = ring.acquire(decoded_pair("p4", h=6), 3)  # another image size: slot 1 made anew
    assert d is not b and d["src"].shape == (3, 6, 4, 3) and ring.hand_over(1) is None  # not shared: nothing to send
