"""``nrc-data``: build frame datasets. A thin layer: parse, call the library, print."""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import click
from tqdm import tqdm

from nrc_data.collect import CollectConfig, parse_scene_range
from nrc_data.collect import collect as collect_frames
from nrc_data.frames import DatasetError
from nrc_data.merge import merge as merge_datasets
from nrc_data.planner import PlannerConfig
from nrc_data.stats import format_stats, frame_stats
from nrc_data.tar import TarFormatError
from nrc_data.verify import verify as verify_dataset


def one_line_errors(fn):
    """Bad input ends the command with one line on stderr and exit status 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (ValueError, DatasetError, TarFormatError, OSError) as e:
            click.echo(f"nrc-data {click.get_current_context().info_name}: error: {e}", err=True)
            sys.exit(2)

    return wrapper


class ProgressBar:
    """A tqdm bar fed with (done, total) counts."""

    def __init__(self, desc: str, unit: str, enabled: bool = True):
        self.bar = None
        self.desc, self.unit, self.enabled = desc, unit, enabled

    def __call__(self, done: int, total: int) -> None:
        if self.bar is None:
            self.bar = tqdm(total=total, desc=self.desc, unit=self.unit, disable=not self.enabled, smoothing=0.1)
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


@click.group()
def main():
    """nrc-data: posed multi-view frame datasets for Neural Radiance Field Codebooks."""


@main.command()
@click.option("--out", required=True, type=click.Path(path_type=Path), help="dataset directory to write (or resume)")
@click.option("--scenes", default=500, show_default=True, help="scenes in the dataset")
@click.option("--videos-per-scene", default=10, show_default=True, help="videos per scene, each from its own start")
@click.option("--actions", default=300, show_default=True, help="actions (= frames) per video")
@click.option("--seed", default=0, show_default=True, help="dataset seed; scene s depends on (seed, s) only")
@click.option("--workers", default=1, show_default=True, help="processes; the output does not depend on it")
@click.option("--resolution", default=128, show_default=True, help="image width and height in pixels")
@click.option("--fov", default=90.0, show_default=True, help="vertical field of view, degrees")
@click.option("--scene-range", default=None, metavar="A:B", help="collect only scenes A..B-1 (to split across machines)")
@click.option("--look-updown", is_flag=True, help="let the planner tilt the camera too (LookUp / LookDown)")
@click.option("--no-progress", is_flag=True, help="no progress bar")
@one_line_errors
def collect(out, scenes, videos_per_scene, actions, seed, workers, resolution, fov, scene_range, look_updown, no_progress):
    """Walk a heuristic planner through procedural indoor scenes and record its videos.

    Writes OUT/frames/frames-<scene>.tar (WebDataset: rgb.jpg, depth.png, inst.png, json per
    frame), OUT/frames.parquet and OUT/manifest.json. Run the same command again after an
    interruption to resume; it redoes only unfinished scenes.
    """
    cfg = CollectConfig(scenes=scenes, videos_per_scene=videos_per_scene, actions=actions, seed=seed,
                        resolution=resolution, fov=fov, planner=PlannerConfig(look_updown=look_updown))
    scene_range = parse_scene_range(scene_range, scenes)
    bar = ProgressBar("collect", "frame", enabled=not no_progress)
    try:
        manifest = collect_frames(out, cfg, scene_range, workers=workers, progress=bar)
    except KeyboardInterrupt:
        bar.close()
        click.echo(f"nrc-data collect: interrupted; finished scenes are kept, run the same command to resume", err=True)
        sys.exit(130)
    bar.close()
    c = manifest["counts"]
    click.echo(f"{out}: {c['scenes']} scenes, {c['videos']} videos, {c['frames']} frames, scene ranges {manifest['scene_ranges']}")


@main.command()
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--workers", default=1, show_default=True, help="processes checking shards in parallel")
@click.option("--decode", is_flag=True, help="also decode every image and check its size and instance ids")
@one_line_errors
def verify(dataset, workers, decode):
    """Check every shard of DATASET against its manifest (sha256, samples), its index and the
    record schema. Exits non-zero, naming each file and problem, if anything is wrong."""
    report = verify_dataset(dataset, workers=workers, decode=decode)
    if not report.ok:
        for problem in report.problems:
            click.echo(problem, err=True)
        click.echo(f"nrc-data verify: {len(report.problems)} problem(s) in {dataset}", err=True)
        sys.exit(1)
    click.echo(f"{dataset}: ok ({report.kind}: {report.shards} shards, {report.samples} samples"
               f"{', images decoded' if decode else ''})")


@main.command()
@click.argument("sources", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="merged dataset directory")
@one_line_errors
def merge(sources, out):
    """Merge frame datasets collected apart (disjoint --scene-range runs of one collection)."""
    manifest = merge_datasets(list(sources), out)
    c = manifest["counts"]
    click.echo(f"{out}: {c['scenes']} scenes, {c['frames']} frames, scene ranges {manifest['scene_ranges']}")


@main.command()
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--sample", default=64, show_default=True, help="frames decoded for class and depth statistics")
@one_line_errors
def stats(dataset, sample):
    """Print what a frame dataset holds: counts, actions, class pixel shares, depth range."""
    click.echo(format_stats(frame_stats(dataset, sample=sample)))
