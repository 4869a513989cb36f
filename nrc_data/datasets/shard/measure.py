"""Measuring co-visibility: the share of each candidate's target pixels with depth that its
source sees, from the target's depth; one job per scene, each scene cached once measured."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from nrc_data.contract.fields import DEPTH
from nrc_data.contract.reader import FrameReader
from nrc_data.geometry.pairs import covisibility
from nrc_data.run.executor import Executor, tally
from nrc_data.run.fileio import atomic_path

from .index import FrameIndex

Progress = Callable[[str, int, int], None]  # (stage, done, total)


def _intrinsics(row: dict) -> np.ndarray:
    return np.array([[row["fx"], 0.0, row["cx"]], [0.0, row["fy"], row["cy"]], [0.0, 0.0, 1.0]])


def measure_scene(data_root: str, rows: list[dict], pairs: np.ndarray) -> np.ndarray:
    """(P,) co-visibility of (P, 2) pairs given as positions into ``rows`` (frame index rows)."""
    depth_cache: dict[int, np.ndarray] = {}
    out = np.zeros(len(pairs), np.float64)
    with FrameReader(Path(data_root)) as reader:
        for p, (s, t) in enumerate(pairs):
            if t not in depth_cache:
                depth_cache[t] = reader.frame(rows[t], fields=(DEPTH.name,)).depth
            src, tgt = rows[s], rows[t]
            out[p] = covisibility(depth_cache[t], _intrinsics(tgt), _pose(tgt), _intrinsics(src), _pose(src),
                                  (src["width"], src["height"]))
    return out


def _pose(row: dict) -> np.ndarray:
    return np.array(row["cam2world"], np.float64).reshape(4, 4)


def _measure_job(data_root: str, cache: str, rows: list[dict], pairs: np.ndarray) -> int:
    values = measure_scene(data_root, rows, pairs)
    with atomic_path(Path(cache)) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, values)
    return len(values)


def measure(data_root: Path, out: Path, index: FrameIndex, plan: dict, run: Executor, progress: Progress) -> np.ndarray:
    """Co-visibility of every candidate, one job per scene, each scene cached once measured."""
    cache_dir = out / "parts" / "covisibility"
    scenes = np.unique(plan["scene"])
    todo = [int(s) for s in scenes if not (cache_dir / f"scene-{int(s):06d}.npy").is_file()]

    def jobs():
        for scene in todo:
            members = np.flatnonzero(plan["scene"] == scene)
            frames, local = np.unique(np.stack([plan["src"][members], plan["tgt"][members]], 1), return_inverse=True)
            yield str(data_root), str(cache_dir / f"scene-{scene:06d}.npy"), index.rows(frames), local.reshape(-1, 2)

    add = tally(lambda done, total: progress("measure", done, total), int(np.isin(plan["scene"], todo).sum()))
    run.map(_measure_job, jobs(), add)
    values = np.zeros(len(plan["scene"]), np.float64)
    for scene in scenes:
        members = np.flatnonzero(plan["scene"] == scene)
        values[members] = np.load(cache_dir / f"scene-{int(scene):06d}.npy")
    return values
