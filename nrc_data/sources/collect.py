"""``nrc-data collect``: the planner walks through procedural scenes and the renderer records.

One scene is one shard, made from (seed, scene index) alone, so the output bytes never depend
on ``--workers``, scene ranges collected apart combine, and a killed run resumes by redoing
only the scenes whose shard is missing.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from nrc_data.contract.codecs import JPEG_QUALITY
from nrc_data.contract.fields import DEFAULT_FIELDS, FIELDS, MAX_FRAMES_PER_VIDEO, MAX_VIDEOS, RGB
from nrc_data.contract.records import Frame, frame_record
from nrc_data.contract.writer import FrameStore
from nrc_data.geometry.camera import intrinsics_from_fov, pose_from_heading
from nrc_data.run.errors import MAX_SEED, ConfigError
from nrc_data.run.executor import ExecutorConfig
from nrc_data.run.typed import check_ranges
from nrc_data.sim.objects import CLASS_NAMES
from nrc_data.sim.planner import FreeSpace, PlannerConfig, plan_video, start_states
from nrc_data.sim.render import RENDERED, BoxRenderer
from nrc_data.sim.scene import make_scene, scene_rng
from nrc_data.sources.driver import SceneJob, write_scenes

MAX_SCENES = 1_000_000  # scene ids in keys (s000000) and shard names hold 6 digits
SIM_VERSION = 2  # bump whenever the same arguments would render or encode different frames


@dataclass(frozen=True)
class CollectConfig:
    """What ``collect`` renders. Each number's docstring states its range (after the help, which
    the command line shows); ``__post_init__`` checks them."""

    scenes: int = 500
    """scenes in the dataset

    The paper: 500; in [1, MAX_SCENES] (keys and shard names hold 6 digits)."""
    videos_per_scene: int = 10
    """videos per scene, each from its own start

    Its start pose; in [1, MAX_VIDEOS] (keys hold 2 digits)."""
    actions: int = 300
    """actions (= frames) per video

    A video holds one frame per action; in [1, MAX_FRAMES_PER_VIDEO] (frames per video)."""
    seed: int = 0
    """dataset seed; scene s depends on (seed, s) only

    in [0, MAX_SEED]"""
    resolution: int = 128
    """image width and height in pixels

    in [8, 4096]"""
    fov: float = 90.0
    """vertical field of view, degrees

    Its range is intrinsics_from_fov's: (0, 180)."""
    jpeg_quality: int = JPEG_QUALITY
    """JPEG quality of rgb.jpg; in [1, 100]"""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    fields: tuple[str, ...] = DEFAULT_FIELDS
    """frame fields to render

    Of sim.render's RENDERED; rgb is always one."""

    def __post_init__(self):
        check_ranges(self)  # the ranges the docstrings state
        intrinsics_from_fov(self.resolution, self.resolution, self.fov)  # validates the fov
        unknown = [name for name in self.fields if name not in RENDERED]
        if unknown:
            raise ConfigError("fields", f": {unknown[0]!r} is not rendered (choose from {', '.join(RENDERED)})")
        if RGB.name not in self.fields:
            raise ConfigError("fields", "must include rgb")
        object.__setattr__(self, "fields", tuple(name for name in FIELDS if name in self.fields))  # in sample order

    def generator(self) -> dict:
        """What the manifest records: everything the frames' bytes depend on. The fields only
        where they are not the default (collections made before they could be chosen keep their
        bytes, and resume)."""
        generator = {"backend": "procedural", "sim_version": SIM_VERSION, **asdict(self)}
        if self.fields == DEFAULT_FIELDS:
            del generator["fields"]
        else:
            generator["fields"] = list(self.fields)  # as JSON reads it back (the claim compares)
        return generator


def parse_scene_range(text: str | None, scenes: int) -> range:
    """``"A:B"`` (half-open; either side may be empty) within [0, scenes)."""
    if text is None:
        return range(scenes)
    start_s, sep, stop_s = text.partition(":")
    try:
        start = int(start_s) if start_s else 0
        stop = int(stop_s) if stop_s else scenes
    except ValueError:
        raise ConfigError("scene_range", f"must look like A:B with integers, got {text!r}") from None
    if not sep or not 0 <= start < stop <= scenes:
        raise ConfigError("scene_range", f"{text!r} must satisfy 0 <= A < B <= `scenes` ({scenes})")
    return range(start, stop)


def render_scene(cfg: CollectConfig, index: int) -> Iterator[Frame]:
    """Every frame of every video of scene ``index``, videos in order, frames in order."""
    scene = make_scene(cfg.seed, index)
    free = FreeSpace(scene, cfg.planner.agent_radius)
    res = cfg.resolution
    K = intrinsics_from_fov(res, res, cfg.fov)
    renderer = BoxRenderer(scene, K, res, res, cfg.fields)
    starts = start_states(free, cfg.videos_per_scene, cfg.planner.rotate_step, scene_rng(cfg.seed, index, 1))
    for video, start in enumerate(starts):
        states, actions = plan_video(free, start, cfg.actions, cfg.planner, scene_rng(cfg.seed, index, 2 + video))
        for t, (state, action) in enumerate(zip(states, actions)):
            pose = pose_from_heading((state.x, cfg.planner.camera_height, state.z), state.yaw, state.pitch)
            out = renderer.render(pose)
            ids = np.unique(out.instance)
            instances = {
                str(int(i)): {"class_id": int(renderer.class_of_instance[i]), "class_name": scene.instance_class[int(i)]}
                for i in ids if i
            }
            record = frame_record(index, video, t, action, K, pose, res, res, instances)
            yield Frame(record, out.fields(cfg.fields))


def class_table() -> dict[str, str]:
    return {str(i + 1): name for i, name in enumerate(CLASS_NAMES)}


def _collect_scene(root: str, cfg: CollectConfig, index: int) -> dict:
    return FrameStore(Path(root)).write_shard(index, render_scene(cfg, index), cfg.jpeg_quality)


def collect(root: Path, cfg: CollectConfig, scene_range: range | None = None,
            executor: ExecutorConfig = ExecutorConfig(), progress: Callable[[int, int], None] | None = None) -> dict:
    """Collect the scenes of ``scene_range`` (default: all) into ``root``; return the manifest.

    Scenes already complete in ``root`` are skipped; one job per scene runs on ``executor``.
    ``progress(done_frames, total_frames)`` is called as scenes are written. ``root`` is locked
    for the run (lock.DirectoryBusy if another run holds it).
    """
    scenes = range(cfg.scenes) if scene_range is None else scene_range
    jobs = [SceneJob(index, (cfg, index), cfg.videos_per_scene * cfg.actions) for index in scenes]
    return write_scenes(root, "nrc-data collect", cfg.generator(), _collect_scene, jobs, class_table(), executor,
                        progress)
