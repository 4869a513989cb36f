"""One importer per capture format, each reading a source into checked frames; ``FORMATS``
names them as ``nrc-data ingest --format`` does, and ``ingest`` runs one."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from nrc_data.run.errors import ConfigError
from nrc_data.run.executor import ExecutorConfig
from nrc_data.sources import thor
from nrc_data.sources.imports import ImportReport, IngestOptions

from . import rgbd_folder, transforms_json


@dataclass(frozen=True)
class Importer:
    """A format's importer: ``run(src, out, options)`` returns (manifest, ImportReport); one
    that runs a job per scene (``jobs``) also takes an executor and a progress callback and
    returns the manifest alone."""

    run: Callable
    help: str
    jobs: bool = False


FORMATS = {
    "transforms-json": Importer(transforms_json.ingest, "nerfstudio / instant-ngp"),
    "rgbd-folder": Importer(rgbd_folder.ingest, "7-Scenes / ScanNet-export style"),
    "ai2thor": Importer(thor.ingest, "SRC is a comma-separated list of THOR scenes, collected live by the planner",
                        jobs=True),
}


def ingest(fmt: str, src: Path, out: Path, options: IngestOptions = IngestOptions(),
           executor: ExecutorConfig = ExecutorConfig(),
           progress: Callable[[int, int], None] | None = None) -> tuple[dict, ImportReport | None]:
    """Import ``src`` of format ``fmt`` into the frame dataset ``out``; return its manifest and,
    for a format read from files, the report of what was skipped, dropped or repaired."""
    if fmt not in FORMATS:
        raise ConfigError("format", f"{fmt!r} is not a format (choose from {', '.join(FORMATS)})")
    importer = FORMATS[fmt]
    if importer.jobs:
        return importer.run(src, out, options, executor, progress), None
    if executor != ExecutorConfig():
        jobs = " or ".join(name for name, i in FORMATS.items() if i.jobs)
        raise ValueError(f"`executor`, `workers` and the ray options apply to `format` {jobs} only")
    return importer.run(src, out, options)
