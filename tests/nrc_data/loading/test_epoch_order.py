"""The order of a shuffled epoch (loading/order.py; this file is named apart from the test of
sources/formats/order.py): a permutation that is a pure function of (seed, epoch),
block-shuffled for shards read whole, sliced per rank; the per-pair generator; the stream's
state and what a resume checks."""

import numpy as np
import pytest

from nrc_data.loading.order import PairGenerator, StreamState, epoch_order, rank_slice
from nrc_data.run.errors import DatasetError

COUNTS = [5, 0, 7, 3, 9]


def test_an_epoch_is_a_permutation_that_depends_on_seed_and_epoch_alone():
    n = sum(COUNTS)
    first = epoch_order(3, 0, COUNTS)
    assert sorted(first.tolist()) == list(range(n))
    assert np.array_equal(first, epoch_order(3, 0, COUNTS))  # a pure function: again the same
    assert not np.array_equal(first, epoch_order(3, 1, COUNTS))
    assert not np.array_equal(first, epoch_order(4, 0, COUNTS))


@pytest.mark.parametrize("block", [1, 2, 4])
def test_a_block_shuffled_epoch_reads_whole_shards_block_after_block(block):
    counts = [5, 7, 3, 9, 4]
    shard_of = np.repeat(np.arange(len(counts)), counts)
    order = epoch_order(3, 2, counts, block=block)
    assert sorted(order.tolist()) == list(range(sum(counts)))
    # Cut the order where a block ends: `block` whole shards (fewer in the last), no pair of
    # another shard between, and each shard in one block only.
    done, current, seen = set(), set(), 0
    for i in order.tolist():
        s = int(shard_of[i])
        assert s not in done, "a shard's pairs in two blocks"
        current.add(s)
        seen += 1
        assert len(current) <= block, "pairs of more shards than a block holds before the block ends"
        if seen == sum(counts[t] for t in current) and (len(current) == block or len(done | current) == len(counts)):
            done |= current
            current, seen = set(), 0
    assert not current and done == set(range(len(counts)))
    if block > 1:  # pairs are shuffled within the block, not read shard by shard (4 switches)
        assert np.count_nonzero(shard_of[order[1:]] != shard_of[order[:-1]]) > len(counts)
    assert not np.array_equal(order, epoch_order(3, 3, counts, block=block))


def test_empty_shards_are_no_trouble_to_either_order():
    for block in (None, 2):
        assert sorted(epoch_order(1, 0, COUNTS, block=block).tolist()) == list(range(sum(COUNTS)))


def test_rank_slices_of_a_global_batch_make_it_whole_in_order():
    order = epoch_order(0, 0, [40])
    for world in (1, 2, 4):
        per_rank = 8 // world
        for batch in range(5):
            parts = [rank_slice(order, batch, rank, per_rank, world) for rank in range(world)]
            assert np.array_equal(np.concatenate(parts), order[batch * 8:(batch + 1) * 8])


def test_a_pairs_generator_depends_on_its_key_alone():
    gen = PairGenerator(seed=1, epoch=2)
    first = gen(7).choice(1000, 16, replace=False)
    gen(8).random(100)  # whatever was drawn in between
    assert np.array_equal(gen(7).choice(1000, 16, replace=False), first)
    assert np.array_equal(PairGenerator(1, 2)(7).choice(1000, 16, replace=False), first)  # another reader
    assert not np.array_equal(gen(9).choice(1000, 16, replace=False), first)
    assert not np.array_equal(PairGenerator(1, 3)(7).choice(1000, 16, replace=False), first)


def state(**changes) -> StreamState:
    fields = dict(seed=0, epoch=1, batches=5, global_batch=16, sampling="exact", shuffle_block=None, pairs=1000,
                  manifest_sha256="ab" * 32)
    return StreamState(**{**fields, **changes})


def test_a_state_round_trips_and_a_resume_on_other_data_or_settings_is_refused():
    saved = state()
    assert StreamState.from_dict(saved.to_dict(), "ck.pt") == saved
    saved.check_resumes(state(epoch=9, batches=0), "ck.pt")  # the position may differ
    for change, message in [({"pairs": 999}, "its pairs was 1000, now 999"),
                            ({"seed": 1}, "its seed was 0, now 1"),
                            ({"global_batch": 8}, "global batch is the batch size per rank x the world size"),
                            ({"sampling": "resample"}, "its sampling was exact"),
                            ({"shuffle_block": 4}, "its shuffle_block was None, now 4"),
                            ({"manifest_sha256": "cd" * 32}, "other shards")]:
        with pytest.raises(DatasetError, match=message):
            saved.check_resumes(state(**change), "ck.pt")
    with pytest.raises(DatasetError, match="ck.pt: not a loader state"):
        StreamState.from_dict({"epoch": 1}, "ck.pt")
