"""The collection driver (sources/driver.py): the scenes an interrupted run finished are kept,
what it left half written is redone, and the same call resumes to the bytes of one run."""

import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_config, tree_bytes

from nrc_data.contract.records import Frame, frame_record
from nrc_data.contract.writer import FrameStore
from nrc_data.geometry.camera import intrinsics_from_fov, pose_from_heading
from nrc_data.run.lock import LOCK_NAME
from nrc_data.sources.collect import collect
from nrc_data.sources.driver import SceneJob, write_scenes

GENERATOR = {"backend": "test", "seed": 0, "scenes": 4}


def scene_frames(scene: int, fail_at: int | None = None):
    """Three small frames of ``scene`` (RuntimeError at frame ``fail_at``)."""
    rng = np.random.default_rng(scene)
    K = intrinsics_from_fov(16, 12, 60.0)
    for t in range(3):
        if t == fail_at:
            raise RuntimeError(f"scene {scene}: render failed")
        record = frame_record(scene, 0, t, "MoveAhead", K, pose_from_heading([0.25 * t, 1.5, scene], 30.0 * t), 16, 12,
                              {"1": {"class_id": 1, "class_name": "Wall"}})
        yield Frame(record, {"rgb": rng.integers(0, 255, (12, 16, 3), dtype=np.uint8),
                             "depth": np.full((12, 16), 2.0, np.float32), "inst": np.ones((12, 16), np.uint16)})


def test_a_half_written_scene_is_redone(tiny_dataset, tmp_path):
    root = shutil.copytree(tiny_dataset, tmp_path / "d")
    # Killed between the part's rename and the tar's: a part without its tar, and a temp file.
    tar = root / "frames/frames-000001.tar"
    tar.rename(root / "frames/.frames-000001.tar.tmp")
    (root / "manifest.json").unlink()
    collect(root, tiny_config())
    assert tree_bytes(root) == tree_bytes(tiny_dataset)


def test_a_job_failing_mid_run_leaves_the_finished_scenes_and_the_same_call_resumes_to_the_same_bytes(tmp_path):
    out, ran, progress = tmp_path / "d", [], []

    def job(root, scene):  # scene 2 fails half way through its shard the first time
        ran.append(scene)
        failing = scene == 2 and not (tmp_path / "failed").exists()
        if failing:
            (tmp_path / "failed").touch()
        return FrameStore(Path(root)).write_shard(scene, scene_frames(scene, fail_at=1 if failing else None), 90)

    def call():
        return write_scenes(out, "nrc-data test", GENERATOR, job, [SceneJob(s, (s,), 3) for s in range(4)],
                            lambda store: {"1": f"Wall of {len(store.completed_scenes())} scenes"},
                            progress=lambda done, total: progress.append((done, total)))

    with pytest.raises(RuntimeError, match="scene 2: render failed"):
        call()
    assert ran == [0, 1, 2] and FrameStore(out).completed_scenes() == [0, 1]
    assert sorted(p.name for p in out.rglob("*") if p.is_file()) == [
        LOCK_NAME, "frames-000000.parquet", "frames-000000.tar", "frames-000001.parquet", "frames-000001.tar",
        "generator.json"]  # no manifest, no index, nothing of scene 2
    ran.clear()
    progress.clear()
    manifest = call()
    assert ran == [2, 3] and progress == [(0, 6), (3, 6), (6, 6)]  # only what was left, counted from it
    assert manifest["counts"] == {"scenes": 4, "videos": 4, "frames": 12} and manifest["generator"] == GENERATOR
    assert manifest["classes"] == {"1": "Wall of 4 scenes"}  # made from the finished store
    out = tmp_path / "uninterrupted"
    call()
    assert tree_bytes(tmp_path / "d") == tree_bytes(out)
