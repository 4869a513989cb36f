"""Measuring co-visibility: the share of each candidate's target pixels with depth that its
source sees, from the target's depth, on a grid at real resolutions (geometry.pairs.
covisibility_step). Jobs of at most PAIRS_PER_JOB pairs of one scene, each cached once
measured (PAIRS/parts/covisibility/), so that workers split a large scene and a killed run
redoes only the jobs it had not finished."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from nrc_data.contract.fields import DEPTH
from nrc_data.contract.reader import FrameReader
from nrc_data.geometry.pairs import covisibility_step, target_points, visible_share
from nrc_data.run.executor import Executor, tally
from nrc_data.run.fileio import atomic_path

from .index import FrameIndex

Progress = Callable[[str, int, int], None]  # (stage, done, total)

PAIRS_PER_JOB = 512  # ~1 s a job at 640 x 480 on one core here


def _intrinsics(row: dict) -> np.ndarray:
    return np.array([[row["fx"], 0.0, row["cx"]], [0.0, row["fy"], row["cy"]], [0.0, 0.0, 1.0]])


def _pose(row: dict) -> np.ndarray:
    return np.array(row["cam2world"], np.float64).reshape(4, 4)


def measure_pairs(data_root: str, rows: list[dict], pairs: np.ndarray) -> np.ndarray:
    """(P,) co-visibility of (P, 2) (source, target) pairs given as positions into ``rows``
    (frame index rows). Measured target by target: one decoded depth map is held at a time,
    and its grid of points serves every source of that target."""
    out = np.zeros(len(pairs), np.float64)
    if len(pairs) == 0:
        return out
    with FrameReader(Path(data_root)) as reader:
        for members in groups_of(pairs[:, 1]):
            tgt = rows[pairs[members[0], 1]]
            depth = reader.frame(tgt, fields=(DEPTH.name,)).depth
            points = target_points(depth, _intrinsics(tgt), _pose(tgt), covisibility_step(tgt["width"], tgt["height"]))
            for p in members:
                src = rows[pairs[p, 0]]
                out[p] = visible_share(points, _intrinsics(src), _pose(src), (src["width"], src["height"]))
    return out


def groups_of(keys: np.ndarray) -> list[np.ndarray]:
    """The positions of (P,) ``keys`` grouped by value: groups in value order, positions in
    order within each (none for no keys)."""
    if len(keys) == 0:
        return []
    order = np.argsort(keys, kind="stable")
    starts = np.flatnonzero(np.r_[True, keys[order[1:]] != keys[order[:-1]]])
    return np.split(order, starts[1:])


def _measure_job(data_root: str, cache: str, rows: list[dict], pairs: np.ndarray) -> int:
    values = measure_pairs(data_root, rows, pairs)
    with atomic_path(Path(cache)) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, values)
    return len(values)


def job_name(scene: int, job: int) -> str:
    """The cache file of a scene's ``job``-th run of PAIRS_PER_JOB pairs (in plan order): the
    first is named for the scene alone, as when a scene was one job."""
    return f"scene-{scene:06d}.npy" if job == 0 else f"scene-{scene:06d}-{job:04d}.npy"


def measure(data_root: Path, out: Path, index: FrameIndex, plan: dict, run: Executor, progress: Progress) -> np.ndarray:
    """Co-visibility of every candidate of ``plan``: a job per PAIRS_PER_JOB pairs of a scene,
    each cached once measured."""
    cache_dir = out / "parts" / "covisibility"
    jobs = []  # (cache file, the plan's positions of its pairs)
    for members in groups_of(plan["scene"]):
        scene = int(plan["scene"][members[0]])
        jobs += [(cache_dir / job_name(scene, k), members[at:at + PAIRS_PER_JOB])
                 for k, at in enumerate(range(0, len(members), PAIRS_PER_JOB))]
    todo = [(path, members) for path, members in jobs if not path.is_file()]

    def arguments():
        for path, members in todo:
            frames, local = np.unique(np.stack([plan["src"][members], plan["tgt"][members]], 1), return_inverse=True)
            yield str(data_root), str(path), index.rows(frames), local.reshape(-1, 2)

    add = tally(lambda done, total: progress("measure", done, total), sum(len(members) for _, members in todo))
    run.map(_measure_job, arguments(), add)
    values = np.zeros(len(plan["scene"]), np.float64)
    for path, members in jobs:
        values[members] = np.load(path)
    return values
