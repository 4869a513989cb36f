"""The frame store (contract/writer.py): an imported scene's source kept in its part, listed in
the manifest's sources; a collected scene's part and manifest without one."""

import json

import numpy as np
import pyarrow.parquet as pq

from nrc_data.contract.records import Frame, frame_record
from nrc_data.contract.writer import FrameStore


def frames(scene: int, videos: int = 2):
    K = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    for video in range(videos):
        for t in range(2):
            yield Frame(frame_record(scene, video, t, "Imported", K, np.eye(4), 16, 12, source=f"{t}.png"),
                        {"rgb": np.full((12, 16, 3), 10 * t, np.uint8)})


def test_an_imported_scenes_source_is_kept_in_its_part_and_listed_by_the_manifest(tmp_path):
    store = FrameStore(tmp_path / "d")
    store.claim({"backend": "test", "seed": 0})
    for scene, name in ((0, "chess"), (1, "fire")):
        seen = []

        def counted():  # the report grows as the frames are written
            for frame in frames(scene):
                seen.append(frame.key)
                yield frame

        def source(name=name):  # called once the frames are written: the report is complete
            return {"name": name, "videos": [f"{name}/seq-01", f"{name}/seq-02"], "dropped": {"skipped": len(seen)},
                    "report": {"first_skipped": ["x"]}}

        store.write_shard(scene, counted(), 90, source)
    manifest = store.finalize({})
    assert manifest["sources"] == {"0": {"name": "chess", "videos": ["chess/seq-01", "chess/seq-02"],
                                         "dropped": {"skipped": 4}},
                                   "1": {"name": "fire", "videos": ["fire/seq-01", "fire/seq-02"],
                                         "dropped": {"skipped": 4}}}
    assert store.read_source(1)["report"] == {"first_skipped": ["x"]}  # the part alone keeps the rest


def test_a_collected_scene_has_no_source(tiny_dataset):
    store = FrameStore(tiny_dataset)
    assert store.read_source(0) is None
    assert set(pq.read_schema(store.part_path(0)).metadata) == {b"nrc_shard"}
    assert "sources" not in json.loads((tiny_dataset / "manifest.json").read_text())


def test_frames_past_t_9999_are_keyed_with_more_digits_verify_and_shard(tmp_path):
    from nrc_data.datasets.shard import ShardConfig, shard
    from nrc_data.datasets.verify import verify
    from nrc_data.geometry.camera import pose_from_heading

    K = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    store = FrameStore(tmp_path / "d")
    store.claim({"backend": "test", "seed": 0})
    video = [Frame(frame_record(0, 0, t, "Imported", K, pose_from_heading([0.01 * t, 1.5, 0.0], 0.1 * t), 16, 12,
                                near_far=(0.5, 4.0) if t % 2 else None),
                   {"rgb": np.full((12, 16, 3), t % 200, np.uint8), "depth": np.full((12, 16), 2.0, np.float32)})
             for t in range(9998, 10003)]
    store.write_shard(0, video, 90)
    store.finalize({})
    keys = pq.read_table(tmp_path / "d/frames.parquet").column("key").to_pylist()
    assert keys == ["s000000_v00_t9998", "s000000_v00_t9999", "s000000_v00_t10000", "s000000_v00_t10001",
                    "s000000_v00_t10002"]
    assert verify(tmp_path / "d", decode=True).ok
    manifest = shard(tmp_path / "d", tmp_path / "p", ShardConfig(window=2, split=(("train", 1.0),)))
    assert manifest["counts"]["pairs"] == 4 and verify(tmp_path / "p").ok
    pairs = pq.read_table(tmp_path / "p/pairs.parquet").to_pylist()
    assert sorted(tuple(sorted((p["src_t"], p["tgt_t"]))) for p in pairs) == [(9998, 9999), (9999, 10000),
                                                                           (10000, 10001), (10001, 10002)]
