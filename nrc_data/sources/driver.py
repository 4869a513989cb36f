"""One collection driver: how every source writes a frame dataset.

A source is a list of scene jobs, each writing one scene's shard (and its index part) with
``FrameStore.write_shard`` from what it alone needs (the seed and the scene's index, a THOR
scene's name, a capture's files). The driver locks OUT, claims it for the source's generator,
clears what an interrupted run left, skips the scenes already complete, runs the others on an
executor with progress, and derives the index and the manifest from the shards. So collect,
THOR, every importer and merge resume, refuse another's directory, report and finish alike, and
their bytes never depend on how many workers or machines ran the jobs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from nrc_data.contract.writer import FrameStore
from nrc_data.run.executor import ExecutorConfig, open_executor, tally
from nrc_data.run.lock import output_lock

Progress = Callable[[int, int], None]  # (frames done, frames in all)


@dataclass(frozen=True)
class SceneJob:
    """One scene to write: ``job(root, *args)`` writes it and returns its shard entry."""

    scene: int
    args: tuple
    frames: int = 0
    """the frames it writes, for progress (0: not known beforehand)"""


def write_scenes(out: Path, command: str, generator: dict, job: Callable[..., dict], jobs: Iterable[SceneJob],
                 classes: dict[str, str] | Callable[[FrameStore], dict[str, str]],
                 executor: ExecutorConfig = ExecutorConfig(), progress: Progress | None = None) -> dict:
    """Write the scene ``jobs`` not yet complete in ``out`` on ``executor``, then its index and
    manifest (``classes``: the manifest's class table, or a function of the finished store that
    makes it); return the manifest. ``out`` is locked meanwhile for ``command`` (lock.DirectoryBusy
    if another run holds it); a directory made by another generator is refused (DatasetError)."""
    with output_lock(Path(out), command):
        store = FrameStore(Path(out))
        store.claim(generator)
        store.shards.remove_stale_temps("frames")
        done = set(store.completed_scenes())
        todo = [j for j in jobs if j.scene not in done]
        add = tally(progress or (lambda done_frames, total_frames: None), sum(j.frames for j in todo))
        with open_executor(executor, store.root) as run:
            run.map(job, ((str(store.root), *j.args) for j in todo), lambda entry: add(entry["samples"]))
        return store.finalize(classes(store) if callable(classes) else classes)
