"""Writing pair shards (datasets/shard/write.py): bytes and poses copied from the frames exactly,
each job carrying only its own pairs."""

import json
import pickle

import pyarrow.parquet as pq
from conftest import pair_samples, read_field

from nrc_data.contract.manifest import load_manifest
from nrc_data.datasets.shard.index import FrameIndex
from nrc_data.datasets.shard.write import write_shards


def test_image_bytes_and_poses_are_copied_from_the_frames_exactly(tiny_dataset, tiny_pairs):
    frames = {r["key"]: r for r in pq.read_table(tiny_dataset / "frames.parquet").to_pylist()}
    for s in pair_samples(tiny_pairs, "train")[:15]:
        record = json.loads(s["json"])
        for side in ("src", "tgt"):
            row = frames[record[f"{side}_key"]]
            assert s[f"{side}.jpg"] == read_field(tiny_dataset, row, "rgb")
            assert s[f"{side}_depth.png"] == read_field(tiny_dataset, row, "depth")
            assert s[f"{side}_inst.png"] == read_field(tiny_dataset, row, "inst")
            frame_record = json.loads(read_field(tiny_dataset, row, "json"))
            assert record[f"{side}_cam2world"] == frame_record["cam2world"]
            assert record[f"K_{side}"] == frame_record["K"]


def test_a_write_job_carries_its_own_pairs_not_the_whole_plan(tiny_dataset, tiny_pairs, tmp_path):
    # A job's arguments are pickled to its worker: a slice of the plan would take all its buffers
    # along, so that every job grew with the dataset.
    ordered = pq.read_table(tiny_pairs / "parts/plan.parquet")
    index = FrameIndex.load(tiny_dataset, load_manifest(tiny_dataset))
    sizes = []

    class Recording:
        def map(self, fn, jobs, on_result):
            for job in jobs:
                sizes.append(len(pickle.dumps(job[3])))
                on_result(fn(*job))

    write_shards(tiny_dataset, tmp_path / "p", ordered, index, ["rgb"], Recording())
    assert len(sizes) == len(set(ordered.column("shard").to_pylist())) > 3
    assert max(sizes) < len(pickle.dumps(ordered)) / 2
