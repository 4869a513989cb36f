"""An import as a plan and its jobs: what every file format's import does around its reader.

The plan reads the camera files of every video of every scene under the root (no image yet),
so that what would fail late fails first, before anything is written: every missing file is
counted and the first few named (an error unless `skip_missing`), the images must be of one
size (unless `resize`), labels name their classes; each video's frames are put in natural
order of their files' names (``order``: 2.png before 10.png, the time order of a video's
numbered frames, which window pairing follows). Then one job per scene (on any executor,
resumable through the collection driver) decodes its frames whole (``pixels``), writes its
shard and keeps in its part where the scene came from and what was dropped or repaired; the
import's report merges the scenes'.
"""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from nrc_data.contract.codecs import SOURCE_JPEG_QUALITY
from nrc_data.contract.writer import FrameStore
from nrc_data.run.executor import ExecutorConfig
from nrc_data.sources.driver import SceneJob, write_scenes
from nrc_data.sources.imports import (
    FIRST_FEW,
    ImportReport,
    IngestError,
    IngestOptions,
    to_frames,
)

from .discover import find_scenes
from .order import in_video_order
from .pixels import read_view
from .views import CameraView, VideoListing

# The options every file format reads; each format adds its own (Importer.options).
COMMON_OPTIONS = ("resize", "skip_missing", "skip_bad", "depth_scale", "depth_invalid", "scale")
# Options the manifest records only where not their default: an import that leaves them so
# keeps the manifest (and claim) it had before they were options.
RECORDED_WHERE_GIVEN = ("frame_order", "undistort")


@dataclass
class VideoPlan:
    name: str
    views: list[CameraView]
    instances: dict[int, dict] | None  # its labels' ids: {"class_id", "class_name"} as records hold them


@dataclass
class ScenePlan:
    name: str
    videos: list[VideoPlan]
    to_source: list[list[float]]  # (4, 4): the dataset's world points to the source's
    report: ImportReport  # what the listing already left out (missing files, lost poses) and notes


@dataclass
class ImportPlan:
    scenes: list[ScenePlan]
    classes: dict[str, str]  # class id -> name, the manifest's
    frames: int

    def cameras_sha256(self) -> str:
        """A digest of every view's camera and files: a source changed since a run began is
        another import (its claim differs), never resumed into a mix of both."""
        digest = hashlib.sha256()
        for scene in self.scenes:
            for video in scene.videos:
                for v in video.views:
                    digest.update(repr((scene.name, video.name, v.name, str(v.image), v.K.tolist(),
                                        v.cam2world.tolist(), v.width, v.height, v.depth_scale, v.near_far,
                                        None if v.distortion is None else v.distortion.coeffs.tolist(),
                                        [str(p) for p in v.files()])).encode())
        return digest.hexdigest()


def plan_import(videos_of: Callable, list_video: Callable, capture: str, root: Path,
                options: IngestOptions) -> ImportPlan:
    """Find the scenes under ``root`` and list every video's views; IngestError before any
    image is read for what the camera files already show is wrong."""
    scenes = find_scenes(root, videos_of, capture)
    listed = [[(video.name, list_video(video.path, scene.path, options)) for video in scene.videos]
              for scene in scenes]
    _check_missing(root, [m for scene in listed for _, listing in scene for m in listing.missing], options)
    names = sorted({name for scene in listed for _, listing in scene for name in (listing.classes or {}).values()})
    class_ids = {name: i + 1 for i, name in enumerate(names)}
    plans = [_scene_plan(scene, videos, class_ids, options) for scene, videos in zip(scenes, listed)]
    if options.resize is None:
        _check_one_size(root, [v for p in plans for video in p.videos for v in video.views])
    return ImportPlan(plans, {str(i): name for name, i in class_ids.items()},
                      sum(len(video.views) for p in plans for video in p.videos))


def _check_missing(root: Path, missing: list[str], options: IngestOptions) -> None:
    if missing and not options.skip_missing:
        raise IngestError(f"{root}: {len(missing)} frame(s) lack a file (pass `skip_missing` to skip them); first: "
                          + "; ".join(missing[:FIRST_FEW]))


def _scene_plan(scene, videos: list[tuple[str, VideoListing]], class_ids: dict[str, int],
                options: IngestOptions) -> ScenePlan:
    report = ImportReport()
    for _, listing in videos:
        for line in listing.missing:
            report.missing.add(line)
        for line in listing.lost:
            report.lost.add(line)
        for line in listing.notes:
            report.note(line)
    if options.scale != 1.0:
        report.note(f"world scaled by {options.scale:g} (camera centres, depth, near/far); the manifest's "
                    "sources.<scene>.to_source maps it back")
    if not any(listing.views for _, listing in videos):
        raise IngestError(f"{scene.path}: no frame to import in scene {scene.name} (every frame lacks a file or "
                          "a valid pose)")
    plans = [VideoPlan(name, in_video_order(listing.views), _instances(listing, class_ids))
             for name, listing in videos if listing.views]
    return ScenePlan(scene.name, plans, _to_source(scene, videos, options.scale).tolist(), report)


def _instances(listing: VideoListing, class_ids: dict[str, int]) -> dict[int, dict] | None:
    if listing.classes is None:
        return None
    return {i: {"class_id": class_ids[name], "class_name": name} for i, name in listing.classes.items()}


def _to_source(scene, videos: list[tuple[str, VideoListing]], scale: float) -> np.ndarray:
    """The scene's dataset world to its source's: the videos' own normalisation (all one, else
    refused) after undoing the world scale."""
    own = [listing.to_source for _, listing in videos if listing.to_source is not None]
    if any(np.abs(m - own[0]).max() > 1e-9 * max(1.0, np.abs(own[0]).max()) for m in own):
        raise IngestError(f"{scene.path}: its videos are normalised into different worlds (to_source differs)")
    unscale = np.diag([1.0 / scale, 1.0 / scale, 1.0 / scale, 1.0])
    return (own[0] if own else np.eye(4)) @ unscale


def _check_one_size(root: Path, views: list[CameraView]) -> None:
    first: dict[tuple[int, int], CameraView] = {}
    for v in views:
        first.setdefault((v.width, v.height), v)
    if len(first) > 1:
        shown = "; ".join(f"{w}x{h}: {v.where}" for (w, h), v in list(first.items())[:2])
        raise IngestError(f"{root}: images of {len(first)} sizes ({shown}); pass `resize` to import them at one size")


def generator_of(fmt: str, root: Path, plan: ImportPlan, options: IngestOptions, read: tuple[str, ...]) -> dict:
    """What the manifest records: the format, the root, the scenes, a digest of their cameras,
    and every option the format reads (each a JSON value; RECORDED_WHERE_GIVEN's where not their
    default)."""
    default = asdict(IngestOptions())
    settings = {name: value for name, value in asdict(options).items() if name in COMMON_OPTIONS + read
                and not (name in RECORDED_WHERE_GIVEN and value == default[name])}
    settings = {name: str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v
                for name, v in settings.items()}
    return {"backend": fmt, "seed": 0, "source": str(root), "scenes": [s.name for s in plan.scenes],
            "frames": plan.frames, "cameras_sha256": plan.cameras_sha256(), **settings}


def run_import(out: Path, generator: dict, plan: ImportPlan, options: IngestOptions,
               executor: ExecutorConfig = ExecutorConfig(),
               progress: Callable[[int, int], None] | None = None) -> tuple[dict, ImportReport]:
    """Write ``plan`` as the frame dataset ``out``, one job per scene; return its manifest and
    the report of every scene (those a resumed run finished before included)."""
    jobs = [SceneJob(i, (i, scene, options), sum(len(v.views) for v in scene.videos))
            for i, scene in enumerate(plan.scenes)]
    manifest = write_scenes(out, "nrc-data ingest", generator, write_scene, jobs, plan.classes, executor, progress)
    return manifest, merged_report(Path(out))


def merged_report(out: Path) -> ImportReport:
    """The report of every scene of the import ``out`` (those a resumed run finished before
    included), merged in scene order."""
    store, report = FrameStore(out), ImportReport()
    for scene in store.completed_scenes():
        report.merge(ImportReport.from_dict(store.read_source(scene)["report"]))
    return report


def write_scene(root: str, scene: int, plan: ScenePlan, options: IngestOptions) -> dict:
    """One scene's job: its videos' frames decoded, checked and written as its shard; videos
    whose every frame was skipped are left out (the others keep consecutive ids)."""
    report, written = copy.deepcopy(plan.report), []

    def frames():
        for video in plan.videos:
            sources = (read_view(v, options, report, video.instances) for v in video.views)
            n = 0
            for frame in to_frames((s for s in sources if s is not None), scene, len(written), options.resize, report):
                n += 1
                yield frame
            if n:
                written.append(video.name)

    def source() -> dict:
        return {"name": plan.name, "videos": written, "dropped": report.dropped(), "to_source": plan.to_source,
                "report": json.loads(json.dumps(report.to_dict()))}

    store = FrameStore(Path(root))
    entry = store.write_shard(scene, frames(), SOURCE_JPEG_QUALITY, source)
    if entry["samples"] == 0:
        store.part_path(scene).unlink()
        store.shard_path(scene).unlink()
        raise IngestError(f"{root}: no frame of scene {plan.name} was imported (all skipped); nothing written for it")
    return entry
