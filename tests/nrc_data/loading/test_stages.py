"""The loader's reading stages (loading/stages.py): URLs webdataset opens stream, and a resampled
stream of shards none of which can deliver a pair ends in an error."""

import signal
import warnings

import pytest
from conftest import first_shard_samples, write_pair_shard, zero_tail

from nrc_data.loading import make_loader
from nrc_data.loading.shards import resolve_shards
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
