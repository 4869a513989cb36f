"""Batch buffers (loading/slabs.py): a worker's shared slabs deliver what one process does, and
batches held past the ring's reuse stay intact."""

import pytest
import torch

from nrc_data.loading import make_loader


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
