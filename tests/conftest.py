"""Shared fixtures: tiny datasets the tests make themselves (no downloads)."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
import webdataset as wds

from nrc_data.contract.tar import TarShardWriter
from nrc_data.sources.collect import CollectConfig, collect

TINY = dict(scenes=3, videos_per_scene=2, actions=12, seed=7, resolution=48)


def tiny_config(**overrides) -> CollectConfig:
    return CollectConfig(**{**TINY, **overrides})


@functools.cache
def generated_scenes() -> list:
    """Scenes 0..23 of seed 11, made once for the sim tests (layout, objects, furnish)."""
    from nrc_data.sim.scene import make_scene

    return [make_scene(11, i) for i in range(24)]


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """A 3-scene, 72-frame frame dataset at 48 px (read-only: copy it before changing it)."""
    root = tmp_path_factory.mktemp("frames") / "data"
    collect(root, tiny_config())
    return root


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (relative path -> bytes), to compare datasets byte for byte."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def resign_shard(root: Path, rel: str) -> None:
    """Make the manifest of the frame dataset ``root`` list the sha256 of shard ``rel`` as it
    now is: damage that gets past shard's check of the frame shards (to test what comes after)."""
    import hashlib
    import json

    manifest = json.loads((root / "manifest.json").read_text())
    for entry in manifest["shards"]:
        if entry["path"] == rel:
            entry["sha256"] = hashlib.sha256((root / rel).read_bytes()).hexdigest()
    (root / "manifest.json").write_text(json.dumps(manifest))


def write_frames(root: Path, poses, depth=True, size=(32, 24), fov=60.0, K=None) -> Path:
    """A hand-made frame dataset of one video: a frame per cam2world in ``poses``, a flat wall
    of depth 2 m (or no depth), random colours, intrinsics ``K`` or those of ``fov``; for tests
    with known answers."""
    import numpy as np

    from nrc_data.contract.records import Frame, frame_record
    from nrc_data.contract.writer import FrameStore
    from nrc_data.geometry.camera import intrinsics_from_fov

    w, h = size
    K = np.asarray(intrinsics_from_fov(w, h, fov) if K is None else K, float)
    rng = np.random.default_rng(0)
    store = FrameStore(root)
    store.claim({"backend": "test", "seed": 0, "frames": len(poses), "depth": depth})
    frames = []
    for t, pose in enumerate(poses):
        record = frame_record(0, 0, t, "Test", K, pose, w, h, {"1": {"class_id": 1, "class_name": "Wall"}})
        frames.append(Frame(rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
                            np.full((h, w), 2.0, np.float32) if depth else None,
                            np.ones((h, w), np.uint16), record))
    store.write_shard(0, frames, jpeg_quality=90)
    store.finalize({"1": "Wall"})
    return root


@pytest.fixture(scope="session")
def tiny_pairs(tiny_dataset, tmp_path_factory) -> Path:
    """Pairs of the tiny dataset: window 5, 2 pairs per window, 10 pairs per shard."""
    from nrc_data.datasets.shard import ShardConfig, shard

    out = tmp_path_factory.mktemp("pairs") / "pairs"
    shard(tiny_dataset, out, ShardConfig(window=5, pairs_per_window=2, pairs_per_shard=10, seed=3,
                                         split=(("train", 0.34), ("val", 0.33), ("test", 0.33))))
    return out


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_pairs, tmp_path_factory) -> Path:
    """A tiny-preset checkpoint after a few steps on the tiny pairs."""
    from nrc_model.train import resolve_config, train

    run = tmp_path_factory.mktemp("run") / "run"
    train(resolve_config({"shards": str(tiny_pairs), "out": str(run), "steps": 3, "workers": 0}, None))
    return run / "checkpoints" / "last.pt"


# --- pair shards made by hand, for the loader's tests ------------------------------------------

def all_records(pairs_root, split="train"):
    """Every sample of the pair dataset's ``split``, by key."""
    out = {}
    for tar in sorted((pairs_root / split).glob("*.tar")):
        for s in wds.WebDataset(str(tar), shardshuffle=False):
            out[s["__key__"]] = s
    return out


def write_pair_shard(path, samples, edit=lambda key, name, data: data):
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
    """The samples of the pair dataset's first train shard, in order."""
    return list(wds.WebDataset(str(sorted((pairs_root / "train").glob("*.tar"))[0]), shardshuffle=False))


def write_layout(tmp_path, samples, sizes):
    """Consecutive runs of ``samples`` as shards of ``sizes`` (plain tars, no manifest)."""
    bounds = np.cumsum([0, *sizes])
    return [write_pair_shard(tmp_path / f"part-{i}.tar", samples[a:b]) for i, (a, b) in enumerate(zip(bounds, bounds[1:]))]


def zero_tail(data):  # a JPEG that no longer decodes
    return data[:40] + b"\x00" * (len(data) - 40)


# A CLI run, in a process of its own, that waits at ``module.name`` until a gate file exists:
# a run caught mid-way (holding its --out) at a known point, for tests of two runs at once.
_PAUSED_RUN = """
import importlib, pathlib, sys, time
module, name, gate = sys.argv[1:4]
mod = importlib.import_module(module)
original = getattr(mod, name)
def paused(*args, **kwargs):
    pathlib.Path(gate + ".reached").touch()
    while not pathlib.Path(gate).exists():
        time.sleep(0.01)
    return original(*args, **kwargs)
setattr(mod, name, paused)
from cli.data import main
main(sys.argv[4:], prog_name="nrc-data")
"""


def start_paused_run(pause_at: str, gate: Path, *args):
    """Start ``nrc-data ARGS`` in a subprocess that waits at ``pause_at`` ("module:function")
    until the file ``gate`` exists; return it once it waits there."""
    import os
    import subprocess
    import sys
    import time

    module, name = pause_at.split(":")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    proc = subprocess.Popen([sys.executable, "-c", _PAUSED_RUN, module, name, str(gate), *map(str, args)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    reached = Path(f"{gate}.reached")
    deadline = time.time() + 120
    while not reached.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None and reached.exists(), proc.communicate()
    return proc


def refused_while_another_runs(run, pause_at: str, gate: Path, first: list, second: list) -> str:
    """Start ``nrc-data FIRST`` paused at ``pause_at`` (holding its --out), run ``SECOND`` with
    ``run`` meanwhile, then let the first finish; return the second's output line. The second
    must fail with one line and exit status 2, the first succeed."""
    proc = start_paused_run(pause_at, gate, *first)
    try:
        result = run(*second)
        lines = result.output.strip().splitlines()
        assert result.exit_code == 2 and len(lines) == 1, result.output
    finally:
        gate.touch()
        _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    return lines[0]


@pytest.fixture(scope="session")
def ray_cluster() -> str:
    """A local Ray of 2 CPUs for the whole session (the library's Ray runs in this process reuse
    it); its address, for a test's own CLI process to connect to as another driver."""
    import logging
    import os

    ray = pytest.importorskip("ray")
    # Workers import the job functions the tests define (pickled by reference) from tests/.
    saved = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(Path(__file__).parent), saved]))
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
    finally:
        if saved is None:
            del os.environ["PYTHONPATH"]
        else:
            os.environ["PYTHONPATH"] = saved
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()
