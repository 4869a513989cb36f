"""Measuring co-visibility (datasets/shard/measure.py): jobs of pairs inside a scene, each cached,
so that workers split a scene and a killed run measures only what it had not; the values
those of a pair-by-pair reference whatever the job size."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import read_field, tree_bytes

from nrc_data.contract.codecs import decode_png16
from nrc_data.contract.manifest import load_manifest
from nrc_data.datasets.shard import ShardConfig, measure as measure_module, shard
from nrc_data.datasets.shard.index import FrameIndex
from nrc_data.datasets.shard.measure import measure
from nrc_data.datasets.shard.plan import plan_candidates
from nrc_data.geometry.pairs import covisibility
from nrc_data.run.executor import LocalExecutor


class Recording(LocalExecutor):
    """This process, counting the jobs it runs."""

    def __init__(self):
        super().__init__(1)
        self.jobs = []

    def map(self, fn, jobs, on_result):
        def counted():
            for job in jobs:
                self.jobs.append(job[1])  # the job's cache file
                yield job
        super().map(fn, counted(), on_result)


def plan_of(data):
    index = FrameIndex.load(data, load_manifest(data))
    return index, plan_candidates(index, ShardConfig(window=5, pairs_per_window=3, seed=1))[0]


def test_a_scene_is_measured_in_jobs_each_cached_and_a_killed_run_redoes_only_its_own(tiny_dataset, tmp_path,
                                                                                       monkeypatch):
    index, plan = plan_of(tiny_dataset)
    monkeypatch.setattr(measure_module, "PAIRS_PER_JOB", 7)
    run = Recording()
    values = measure(tiny_dataset, tmp_path / "p", index, plan, run, lambda *_: None)
    per_scene = np.bincount(plan["scene"])
    assert len(run.jobs) == sum(-(-n // 7) for n in per_scene) > 3 * 2
    names = sorted(p.name for p in (tmp_path / "p/parts/covisibility").iterdir())
    assert names[:3] == ["scene-000000-0001.npy", "scene-000000-0002.npy", "scene-000000-0003.npy"]
    assert "scene-000000.npy" in names  # a scene's first job keeps the scene's name
    # Killed mid-way: a job's cache never written. Only that job runs again, to the same values.
    (tmp_path / "p/parts/covisibility/scene-000001-0002.npy").unlink()
    again = Recording()
    np.testing.assert_array_equal(measure(tiny_dataset, tmp_path / "p", index, plan, again, lambda *_: None), values)
    assert [p.rsplit("/", 1)[1] for p in again.jobs] == ["scene-000001-0002.npy"]
    # Against covisibility() pair by pair, each target's depth decoded from its frame.
    rows = pq.read_table(tiny_dataset / "frames.parquet").to_pylist()
    for p in range(0, len(values), 9):
        src, tgt = (json.loads(read_field(tiny_dataset, rows[plan[side][p]], "json")) for side in ("src", "tgt"))
        depth = decode_png16(read_field(tiny_dataset, rows[plan["tgt"][p]], "depth")) * tgt["depth_scale"]
        expected = covisibility(depth, np.array(tgt["K"]), np.array(tgt["cam2world"]), np.array(src["K"]),
                                np.array(src["cam2world"]), (src["width"], src["height"]))
        assert values[p] == pytest.approx(expected, abs=1e-12)


def test_the_pairs_do_not_depend_on_the_job_size(tiny_dataset, tiny_pairs, tmp_path, monkeypatch):
    from nrc_data.run.executor import ExecutorConfig

    monkeypatch.setattr(measure_module, "PAIRS_PER_JOB", 4)
    shard(tiny_dataset, tmp_path / "p", ShardConfig(window=5, pairs_per_window=2, pairs_per_shard=10, seed=3,
                                                    split=(("train", 0.34), ("val", 0.33), ("test", 0.33))),
          executor=ExecutorConfig(workers=2))
    made, expected = tree_bytes(tmp_path / "p"), tree_bytes(tiny_pairs)
    caches = {name for name in made if "covisibility/" in name}
    assert len(caches) > 3 and {name for name in expected if "covisibility/" in name} < caches
    assert {k: v for k, v in made.items() if k not in caches} == {k: v for k, v in expected.items() if k not in caches}


def test_groups_of_keys_keep_value_order_and_the_order_within_each():
    import numpy as np

    from nrc_data.datasets.shard.measure import groups_of

    groups = groups_of(np.array([7, 3, 7, 3, 9, 7]))
    assert [g.tolist() for g in groups] == [[1, 3], [0, 2, 5], [4]]
    assert groups_of(np.array([], np.int64)) == []
