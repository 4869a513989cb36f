"""One reader per capture format, each listing a video's views from its camera files; ``FORMATS``
names them as ``nrc-data ingest --format`` does, and ``ingest`` runs one: the scenes under the
root found (``discover``), planned and written one job per scene (``plan``), each frame's
pixels decoded and checked (``pixels``). ai2thor is collected live instead (``sources.thor``)."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from types import ModuleType
from typing import Callable

from nrc_data.run.errors import ConfigError
from nrc_data.run.executor import ExecutorConfig
from nrc_data.sources import thor
from nrc_data.sources.imports import ImportReport, IngestOptions

from . import colmap, idr, llff, nyu, rgbd_folder, scannet, transforms_json
from .plan import COMMON_OPTIONS, generator_of, plan_import, run_import

THOR_OPTIONS = ("videos_per_scene", "actions", "resolution", "fov", "seed")


@dataclass(frozen=True)
class Importer:
    """A format: ``reader`` (a module with ``videos_of``, ``list_video``, ``CAPTURE``,
    ``OPTIONS``), or ``whole`` (a module with ``OPTIONS`` and ``ingest(src, out, options,
    executor, progress)`` returning the manifest and report: one file holding every frame,
    nyu), or ``live`` (``live(src, out, options, executor, progress)`` returns the manifest:
    ai2thor)."""

    help: str
    reader: ModuleType | None = None
    live: Callable | None = None
    whole: ModuleType | None = None

    @property
    def options(self) -> tuple[str, ...]:
        """The IngestOptions fields it reads."""
        if self.whole:
            return self.whole.OPTIONS
        return COMMON_OPTIONS + self.reader.OPTIONS if self.reader else THOR_OPTIONS


FORMATS = {
    "transforms-json": Importer("nerfstudio / instant-ngp / NeRF-synthetic transforms.json", transforms_json),
    "rgbd-folder": Importer("7-Scenes / ScanNet-export style frame-NNNNNN.color|depth|pose files", rgbd_folder),
    "colmap": Importer("COLMAP images/ and sparse/N (text or binary)", colmap),
    "llff": Importer("LLFF poses_bounds.npy and images/", llff),
    "idr": Importer("IDR / NeuS cameras_sphere.npz and image/ (DTU, BlendedMVS)", idr),
    "scannet": Importer("ScanNet SensReader export: color/ depth/ pose/ intrinsic/", scannet),
    "nyu": Importer("NYU Depth v2 labelled: SRC is nyu_depth_v2_labeled.mat (frames without a pose)", whole=nyu),
    "ai2thor": Importer("SRC is a comma-separated list of THOR scenes, collected live by the planner", live=thor.ingest),
}


def ingest(fmt: str, src: Path, out: Path, options: IngestOptions = IngestOptions(),
           executor: ExecutorConfig = ExecutorConfig(),
           progress: Callable[[int, int], None] | None = None) -> tuple[dict, ImportReport | None]:
    """Import the captures under ``src`` of format ``fmt`` into the frame dataset ``out``, one
    job per scene on ``executor`` (resumable); return its manifest and, for a format read from
    files, the report of what was skipped, dropped, repaired or transformed."""
    if fmt not in FORMATS:
        raise ConfigError("format", f"{fmt!r} is not a format (choose from {', '.join(FORMATS)})")
    importer = FORMATS[fmt]
    _check_options(fmt, importer, options)
    if importer.whole:
        return importer.whole.ingest(Path(src), out, options, executor, progress)
    if importer.live:
        return importer.live(src, out, options, executor, progress), None
    reader = importer.reader
    plan = plan_import(reader.videos_of, reader.list_video, reader.CAPTURE, Path(src), options)
    generator = generator_of(fmt, Path(src), plan, options, reader.OPTIONS)
    return run_import(out, generator, plan, options, executor, progress)


def _check_options(fmt: str, importer: Importer, options: IngestOptions) -> None:
    """ConfigError for an option set that the format does not read (it would be ignored)."""
    default = IngestOptions()
    for f in fields(IngestOptions):
        if f.name not in importer.options and getattr(options, f.name) != getattr(default, f.name):
            readers = [name for name, i in FORMATS.items() if f.name in i.options]
            raise ConfigError(f.name, f"applies to `format` {' or '.join(readers)} only, not {fmt}")
