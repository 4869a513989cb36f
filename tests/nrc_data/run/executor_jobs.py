"""Job functions for tests/nrc_data/run/test_executor.py, in a module of their own: worker processes (local
or Ray) import them by name, and this module imports little, so that they start fast."""

import os
import time
from pathlib import Path

from nrc_data.contract.writer import FrameStore
from nrc_data.run.errors import DatasetError
from nrc_data.run.executor import read_on_node
from nrc_data.sources.collect import render_scene


def square(x):
    return x * x


def refuse_three(x):
    if x == 3:
        raise DatasetError(f"/data/frames-{x:06d}.tar: frame 7: bad record")
    return x


def exit_at_once(i):
    os._exit(1)


def sleep_recording_pid(folder, i):
    Path(folder, f"started-{i}").write_text(str(os.getpid()))
    time.sleep(60)
    Path(folder, f"finished-{i}").touch()


def dies_once_mid_scene(marker, job, root, cfg, index):
    """collect's ``job``, except that the first time scene 1 is tried its worker process dies
    with the scene's shard half written."""
    if index == 1 and not Path(marker).exists():
        Path(marker).touch()

        def frames():
            for t, frame in enumerate(render_scene(cfg, index)):
                if t == 5:
                    os._exit(1)
                yield frame

        FrameStore(Path(root)).write_shard(index, frames(), cfg.jpeg_quality)
    return job(root, cfg, index)


def blind(hidden: str):
    """A node probe for a node that does not see the paths containing ``hidden``: the real probe,
    looking for them under a folder that does not exist."""
    def probe(expected):
        moved = {("/nonexistent" + p if hidden in p else p): sha for p, sha in expected.items()}
        return [p.removeprefix("/nonexistent") for p in read_on_node(moved)]
    return probe
