"""``nrc-data``: build frame datasets. A thin layer: parse, call the library, print."""

from __future__ import annotations

from cli.startup import exit_on_ctrl_c_while_starting

exit_on_ctrl_c_while_starting("nrc-data")  # first: the imports below take a second

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import click
from click.core import ParameterSource

from cli.common import ProgressBar, config_from, executor_options, field_option, in_cli_terms, on_ctrl_c, one_line_errors
from nrc_data.contract.codecs import check_image_name
from nrc_data.contract.fields import DEFAULT_FIELDS, FIELDS, MAX_VIDEOS, RECORD, SIDES, parse_field_names
from nrc_data.contract.manifest import load_manifest
from nrc_data.datasets.cameras import draw_cameras
from nrc_data.datasets.fit import fit_hints, measure_fit
from nrc_data.datasets.merge import merge as merge_datasets
from nrc_data.datasets.poses import PoseCheckConfig, check_poses, draw_worst
from nrc_data.datasets.preview import preview as draw_preview
from nrc_data.datasets.shard import ShardConfig
from nrc_data.datasets.shard import shard as shard_pairs
from nrc_data.datasets.shard.config import PAIRINGS
from nrc_data.datasets.stats import format_pair_stats, format_stats, frame_stats, pair_stats
from nrc_data.datasets.verify import verify as verify_dataset
from nrc_data.geometry.pairs import format_split, parse_split
from nrc_data.run.errors import MAX_COUNT, ConfigError
from nrc_data.run.executor import check_workers
from nrc_data.run.fileio import write_json_atomic
from nrc_data.run.typed import check_ranges
from nrc_data.sim.planner import PlannerConfig
from nrc_data.sim.render import RENDERED
from nrc_data.sources.collect import MAX_SCENES, CollectConfig, parse_scene_range
from nrc_data.sources.collect import collect as collect_frames
from nrc_data.sources.formats import FORMATS
from nrc_data.sources.formats import ingest as import_source
from nrc_data.sources.imports import FRAME_ORDERS, IngestOptions, parse_size, parse_values
from nrc_model.configs import RenderConfig

RESUMABLE = "finished {} are kept, run the same command to resume"  # what Ctrl-C leaves
SCENE = click.IntRange(0, MAX_SCENES - 1)  # a scene id: keys hold 6 digits


@click.group()
def main():
    """nrc-data: posed multi-view frame datasets for Neural Radiance Field Codebooks."""


# The members of a frame sample and of a pair sample, as nrc writes them (the contract's field table)
FRAME_MEMBERS = ", ".join([FIELDS[name].members()[0] for name in DEFAULT_FIELDS] + [RECORD])
PAIR_MEMBERS = ", ".join([FIELDS[name].pair_members(side)[0] for name in DEFAULT_FIELDS for side in SIDES] + [RECORD])

COLLECT_HELP = f"""Walk a heuristic planner through procedural indoor scenes and record its videos.

    Writes OUT/frames/frames-<scene>.tar (WebDataset: {FRAME_MEMBERS} per frame),
    OUT/frames.parquet and OUT/manifest.json. Run the same command again after an interruption
    to resume; it redoes only unfinished scenes. One job per scene, in local processes or
    (--executor ray) on a Ray cluster, whose nodes must all see OUT."""


@main.command(help=COLLECT_HELP)
@click.option("--out", required=True, type=click.Path(path_type=Path), help="dataset directory to write (or resume)")
@field_option(CollectConfig, "scenes")
@field_option(CollectConfig, "videos_per_scene")
@field_option(CollectConfig, "actions")
@field_option(CollectConfig, "seed")
@field_option(CollectConfig, "resolution")
@field_option(CollectConfig, "fov")
@field_option(CollectConfig, "fields", as_text=",".join, from_text=parse_field_names,
              help=f"frame fields to render, of {', '.join(RENDERED)} (rgb always)")
@click.option("--scene-range", default=None, metavar="A:B", help="collect only scenes A..B-1 (to split across machines)")
@field_option(PlannerConfig, "look_updown")
@click.option("--no-progress", is_flag=True, help="no progress bar")
@one_line_errors
@executor_options()
def collect(out, scene_range, no_progress, executor, **values):
    """The command; its help is COLLECT_HELP, which names the members as the contract does."""
    cfg = config_from(CollectConfig, values)
    scene_range = parse_scene_range(scene_range, cfg.scenes)

    with on_ctrl_c(RESUMABLE.format("scenes")), ProgressBar("collect", "frame", enabled=not no_progress) as bar:
        manifest = collect_frames(out, cfg, scene_range, executor=executor, progress=bar)
    c = manifest["counts"]
    click.echo(f"{out}: {c['scenes']} scenes, {c['videos']} videos, {c['frames']} frames, scene ranges {manifest['scene_ranges']}")


POSES = PoseCheckConfig()
VERIFY_HELP = f"""Check every shard of DATASET against its manifest (sha256, samples), its index and the
    record schema. Exits 1, naming each file and problem, if anything is wrong.

    With --poses (a frame dataset), also checks each frame's camera against the images: each
    frame is paired with its video's previous and next frame and its {POSES.views} nearest views by
    camera centre (optical axes within {POSES.max_angle:g} degrees). A pair's figures: the median distance
    (px) of its SIFT inliers (ratio test {POSES.ratio:g}, mutual matches, RANSAC's fundamental matrix:
    none of it from the stored cameras) from the epipolar lines of the stored K and cam2world,
    where it has {POSES.min_inliers} inliers or more; and, where both frames have depth, the colour error
    of each frame warped into the other by its depth over the error without motion. A frame's
    figure is the lower median of its pairs'. A frame is named, and verify exits 1, where its
    figure exceeds its scene's median by more than max({POSES.floor_px:g} px, {POSES.mads:g} x 1.4826 MAD) (warp:
    max({POSES.floor_warp:g}, {POSES.mads:g} x 1.4826 MAD)); frames with the most pairs past that are named
    first, and a named frame's pairs then no longer count for its partners. A scene whose
    other frames' median still exceeds {POSES.floor_px:g} px (warp: {POSES.scene_warp:g}) is named as a whole. Pairs
    with too few inliers and no depth are unmeasured, neither passed nor named."""


@main.command(help=VERIFY_HELP)
@click.argument("dataset", type=click.Path(path_type=Path))
@field_option(verify_dataset, "workers", help="processes checking shards (and with --poses, pairs) in parallel")
@click.option("--decode", is_flag=True, help="also decode every image and map and check its size and channels, "
              "the instance ids and the normals' unit length")
@click.option("--poses", is_flag=True, help="also check every frame's camera against its images (a frame dataset): "
              "SIFT inliers against the stored epipolar lines, and the depth warp where frames have depth; "
              "names the frames whose figure is far above their scene's")
@click.option("--report", type=click.Path(path_type=Path), default=None, metavar="FILE",
              help="--poses: write the figures of every scene, frame and pair as JSON to FILE")
@click.option("--preview", "sheet", type=click.Path(path_type=Path), default=None, metavar="FILE",
              help="--poses: draw the worst pairs in FILE (.png, .jpg or .jpeg), as nrc-data preview does")
@click.option("--no-progress", is_flag=True, help="no progress bar (--poses)")
@one_line_errors
def verify(dataset, workers, decode, poses, report, sheet, no_progress):
    """The command; its help is VERIFY_HELP, whose figures are PoseCheckConfig's defaults."""
    if (report or sheet) and not poses:
        raise ConfigError("report" if report else "preview", "needs --poses")
    if poses and load_manifest(dataset)["kind"] != "frames":
        raise ConfigError("poses", f"checks a frame dataset's cameras; {dataset} is a pair dataset (check the frames "
                                   "it was made from)")
    if sheet is not None:
        try:
            check_image_name(sheet)
        except ConfigError as e:
            raise ConfigError("preview", e.message) from None
    result = verify_dataset(dataset, workers=workers, decode=decode)
    if not result.ok:
        for problem in result.problems:
            click.echo(problem, err=True)
        click.echo(f"nrc-data verify: {len(result.problems)} problem(s) in {dataset}"
                   f"{'; the pose check waits until they are fixed' if poses else ''}", err=True)
        sys.exit(1)
    click.echo(f"{dataset}: ok ({result.kind}: {result.shards} shards, {result.samples} samples"
               f"{', images decoded' if decode else ''})")
    if poses:
        _verify_poses(dataset, workers, report, sheet, no_progress)


def _verify_poses(dataset: Path, workers: int, report: Path | None, sheet: Path | None, no_progress: bool) -> None:
    """The pose check of ``verify --poses``: a line per scene, the report and sheet where asked,
    a line per named frame or scene and exit 1 where any is."""
    with ProgressBar("verify: poses", "pair", enabled=not no_progress) as bar:
        checked = check_poses(dataset, POSES, workers=workers, progress=bar)
    for line in checked.lines():
        click.echo(line)
    if report is not None:
        write_json_atomic(report, checked.to_dict())
        click.echo(f"wrote {report}")
    if sheet is not None:
        drawn = draw_worst(dataset, checked, sheet)
        click.echo(f"wrote {drawn}" if drawn else f"no pair was measured: {sheet} not written")
    if not checked.ok:
        problems = checked.problems(dataset)
        for problem in problems:
            click.echo(problem, err=True)
        click.echo(f"nrc-data verify: {len(problems)} pose problem(s) in {dataset}", err=True)
        sys.exit(1)
    click.echo(f"{dataset}: poses ok")


@main.command()
@click.argument("sources", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="merged dataset directory")
@one_line_errors
def merge(sources, out):
    """Merge frame datasets collected apart (disjoint --scene-range runs of one collection)."""
    manifest = merge_datasets(list(sources), out)
    c = manifest["counts"]
    click.echo(f"{out}: {c['scenes']} scenes, {c['frames']} frames, scene ranges {manifest['scene_ranges']}")


SHARD_HELP = f"""Turn the frame dataset DATA into posed frame-pair shards.

    Writes OUT/{{train,val,test}}/pairs-*.tar (WebDataset: {PAIR_MEMBERS} per pair),
    OUT/pairs.parquet and OUT/manifest.json. Splits are disjoint by scene. Run the same command
    again after an interruption to resume. Co-visibility is measured in jobs of pairs of one
    scene and shards are written one job per shard, in local processes or (--executor ray) on a
    Ray cluster, whose nodes must all see DATA and OUT."""


def split_items(text: str) -> tuple[tuple[str, float], ...]:
    """``"train=0.9,val=0.1"`` as ShardConfig.split holds it: (name, fraction) per split."""
    return tuple(parse_split(text).items())


@main.command(help=SHARD_HELP)
@click.argument("data", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="pair dataset directory to write (or resume)")
@field_option(ShardConfig, "pairing", metavar="|".join(PAIRINGS))
@field_option(ShardConfig, "window")
@field_option(ShardConfig, "stride")
@field_option(ShardConfig, "pairs_per_window")
@field_option(ShardConfig, "pairs_per_frame")
@field_option(ShardConfig, "frame_step")
@field_option(ShardConfig, "max_angle")
@field_option(ShardConfig, "min_baseline", metavar="M")
@field_option(ShardConfig, "min_covisibility")
@field_option(ShardConfig, "split", as_text=format_split, from_text=split_items)
@field_option(ShardConfig, "pairs_per_shard")
@field_option(ShardConfig, "fields", from_text=parse_field_names,
              help=f"frame fields to copy, of {', '.join(FIELDS)} (rgb always; default: all the frames have)")
@field_option(ShardConfig, "seed")
@click.option("--no-progress", is_flag=True, help="no progress bar")
@one_line_errors
@executor_options()
def shard(data, out, executor, no_progress, **values):
    """The command; its help is SHARD_HELP, which names the members as the contract does."""
    ctx = click.get_current_context()
    given = ctx.get_parameter_source("split") is ParameterSource.COMMANDLINE
    cfg = config_from(ShardConfig, values, every_split=given)

    bars: dict[str, ProgressBar] = {}

    def progress(stage, done, total):
        if stage not in bars:
            for bar in bars.values():
                bar.close()
            unit = "frame shard" if stage == "check" else "pair"  # check reads the frame shards, the rest pairs
            bars[stage] = ProgressBar(f"shard: {stage}", unit, enabled=not no_progress)
        bars[stage](done, total)

    with on_ctrl_c(RESUMABLE.format("shards")):
        try:
            manifest = shard_pairs(data, out, cfg, executor=executor, progress=progress,
                                   warn=lambda line: click.echo(f"nrc-data shard: warning: {in_cli_terms(line, ctx)}",
                                                                err=True))
        finally:
            for bar in bars.values():
                bar.close()
    c = manifest["counts"]
    per_split = ", ".join(f"{name} {c[name]}" for name in manifest["splits"])
    click.echo(f"{out}: {c['pairs']} pairs ({per_split}) in {len(manifest['shards'])} shards, "
               f"from {c['candidates']} candidates")


@main.command()
@click.argument("dataset", type=click.Path(path_type=Path))
@field_option(frame_stats, "sample",
              help="frames decoded for class and depth statistics (frame datasets; 0: counts only)")
@one_line_errors
def stats(dataset, sample):
    """Print what a dataset holds. Frames: counts, actions, class pixel shares, depth range.
    Pairs: counts per split and histograms of angle, baseline and co-visibility."""
    if load_manifest(dataset)["kind"] == "pairs":
        click.echo(format_pair_stats(pair_stats(dataset)))
    else:
        click.echo(format_stats(frame_stats(dataset, sample=sample)))


@main.command()
@click.argument("data", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="image to write: .png, .jpg or .jpeg")
@field_option(draw_preview, "n", help="pairs to draw")
@field_option(draw_preview, "split", help="split to draw from")
@click.option("--cameras", is_flag=True,
              help="draw where the cameras of one scene are and look, and its pairs, instead")
@field_option(draw_cameras, "scene", type=SCENE, help="--cameras: the scene to draw (default: the lowest)")
@one_line_errors
def preview(data, out, n, split, cameras, scene):
    """Draw a contact sheet of the pairs of DATA (a pair dataset): source, target, and the
    source warped into the target through the target's depth (black where there is no depth
    or the source does not see); frames without depth show the epipolar lines of marked target
    points in the source instead. Sheets are at most 2000 px wide.

    With --cameras, DATA may also be a frame dataset: every camera of one scene as its centre
    and viewing direction, in a plan and a side view along the centres' principal axes, with
    the pairs (of a pair dataset) as lines."""
    ctx = click.get_current_context()
    for name in ("n", "split") if cameras else ("scene",):  # the other picture's options would be ignored
        if ctx.get_parameter_source(name) is ParameterSource.COMMANDLINE:
            raise ConfigError(name, "applies to the contact sheet only, not `cameras`" if cameras
                              else "applies to `cameras` only, not the contact sheet")
    written = draw_cameras(data, out, scene=scene) if cameras else draw_preview(data, out, n=n, split=split)
    click.echo(f"wrote {written}")


def worker_counts(text: str) -> tuple[int, ...]:
    """``"0,1,2"`` to (0, 1, 2)."""
    try:
        return tuple(int(w) for w in text.split(","))
    except ValueError:
        raise ValueError(f"--workers must be worker counts separated by commas, like 0,1,2; got {text!r}") from None


@dataclass(frozen=True)
class BenchLoaderSettings:
    """What bench-loader measures unless told otherwise. The command owns these settings (the
    library's bench_loader takes each one), so that they are known, and their ranges checked,
    without importing torch."""

    batches: int = 50
    """batches timed per measurement

    in [1, MAX_COUNT]"""
    batch_size: int = 16
    """pairs per batch

    in [1, MAX_COUNT]"""
    workers: tuple[int, ...] = (0, 1, 2)
    """worker counts to measure"""
    rounds: int = 3
    """interleaved runs; each figure is the best

    in [1, MAX_COUNT]"""

    def __post_init__(self):
        check_ranges(self)  # the ranges the docstrings state; workers' as a function's parameter's
        for count in self.workers:
            check_workers(count, low=0)


@main.command("bench-loader")
@click.argument("pairs", type=click.Path(path_type=Path))
@field_option(BenchLoaderSettings, "batches")
@field_option(BenchLoaderSettings, "batch_size")
@field_option(BenchLoaderSettings, "workers", as_text=lambda counts: ",".join(map(str, counts)), from_text=worker_counts)
@field_option(BenchLoaderSettings, "rounds")
@click.option("--no-progress", is_flag=True, help="no progress bar")
@one_line_errors
def bench_loader(pairs, no_progress, **values):
    """Measure the streaming loader on the pair shards of PAIRS (the train split): pairs/s for
    each worker count, and for one worker the ratio to decoding the same images in a tight
    loop. Prints one JSON line."""
    s = config_from(BenchLoaderSettings, values)  # their ranges, before torch is imported
    from nrc_data.loading.bench import bench_loader as run_loader_bench  # torch: only here
    from nrc_data.loading.bench import loader_runs_per_round

    loader_runs = loader_runs_per_round(s.workers) * s.rounds
    bar, done = ProgressBar("bench-loader", "batch", enabled=not no_progress), [0]

    def on_batch():
        done[0] += 1
        bar(done[0], loader_runs * s.batches)

    figures = run_loader_bench(pairs, s.batches, s.batch_size, s.workers, s.rounds, on_batch=on_batch)
    bar.close()
    click.echo(json.dumps({"pairs": str(pairs), **figures}))


@main.command()
@click.argument("src", type=click.Path(path_type=Path))
@click.option("--format", "fmt", type=click.Choice(list(FORMATS)), required=True,
              help="; ".join(f"{name}: {importer.help}" for name, importer in FORMATS.items()))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="frame dataset directory to write (or resume)")
@field_option(IngestOptions, "resize", metavar="WxH", from_text=parse_size)
@field_option(IngestOptions, "skip_missing")
@field_option(IngestOptions, "skip_bad")
@field_option(IngestOptions, "depth_scale", metavar="M")
@field_option(IngestOptions, "depth_invalid", metavar="V[,V...]", as_text=lambda values: ",".join(map(str, values)) or "none",
              from_text=parse_values)
@field_option(IngestOptions, "scale", metavar="S")
@field_option(IngestOptions, "intrinsics", type=click.Path(path_type=Path))
@field_option(IngestOptions, "fx", help=None)  # the four without help of their own, as --intrinsics's alternative
@field_option(IngestOptions, "fy", help=None)
@field_option(IngestOptions, "cx", help=None)
@field_option(IngestOptions, "cy", help=None)
@field_option(IngestOptions, "colmap_model", metavar="N")
@field_option(IngestOptions, "image_dir", metavar="DIR")
@field_option(IngestOptions, "frame_order", type=click.Choice(FRAME_ORDERS))
@field_option(IngestOptions, "undistort", "--no-undistort", "undistort", flag_value=False, show_default=False,
              help="llff: keep the images as they are, with poses_bounds.npy's pinhole camera (by default the "
              "camera of the capture's sparse/0/cameras.bin or .txt is taken and its distortion undone)")  # a negation's
@field_option(IngestOptions, "splits", type=click.Path(path_type=Path), metavar="SPLITS.MAT")
@field_option(IngestOptions, "class_map", type=click.Path(path_type=Path), metavar="FILE")
@field_option(IngestOptions, "videos_per_scene")
@field_option(IngestOptions, "actions")
@field_option(IngestOptions, "resolution")
@field_option(IngestOptions, "fov")
@field_option(IngestOptions, "seed")
@click.option("--no-progress", is_flag=True, help="no progress bar")
@one_line_errors
@executor_options(gpus=True)
def ingest(src, fmt, out, no_progress, executor, **values):
    """Import the captures under SRC as a frame dataset: SRC is one capture (one scene), a
    folder of captures (SRC/<scene>/: a scene each) or of scene folders of captures
    (SRC/<scene>/<sequence>/: a video each), in sorted name order. Writes
    OUT/frames/frames-<scene>.tar, OUT/frames.parquet and OUT/manifest.json (each scene's
    source name and videos in its sources). One job per scene in local processes or
    (--executor ray) on a Ray cluster; run the same command again to resume. With --format
    ai2thor, SRC names THOR scenes, each collected live with its own THOR controller; with
    --format nyu, SRC is NYU Depth v2's nyu_depth_v2_labeled.mat, its images frames without a
    pose (evaluated by nrc-model segment, depth-order and codebook; never paired)."""
    options = config_from(IngestOptions, values)
    with on_ctrl_c(RESUMABLE.format("scenes")), ProgressBar("ingest", "frame", enabled=not no_progress) as bar:
        manifest, report = import_source(fmt, src, out, options, executor, bar)
    ctx = click.get_current_context()
    for line in report.lines() if report else []:
        click.echo(in_cli_terms(line, ctx), err=True)
    hints = () if manifest["counts"].get("unposed") else fit_hints(measure_fit(out), RenderConfig.near, RenderConfig.far)
    for line in hints:  # training's near and far: frames without a pose are never trained on
        click.echo(f"nrc-data ingest: hint: {in_cli_terms(line, ctx)}", err=True)
    c = manifest["counts"]
    click.echo(f"{out}: {c['scenes']} scene(s), {c['videos']} video(s), {c['frames']} frames")


@main.command()
@click.argument("data", type=click.Path(path_type=Path))
@click.option("--format", "fmt", type=click.Choice(["transforms-json", "colmap"]), required=True)
@click.option("--out", required=True, type=click.Path(path_type=Path), help="directory to write")
@click.option("--scene", type=SCENE, default=None, help="the scene to export (needed when DATA holds several videos)")
@click.option("--video", type=click.IntRange(0, MAX_VIDEOS - 1), default=None, help="the video of --scene to export")
@one_line_errors
def export(data, fmt, out, scene, video):
    """Export the frame dataset DATA for other NeRF tools. transforms-json: one video (one
    transforms.json is one scene) as OUT/transforms.json (OpenGL camera-to-world, per-frame
    intrinsics), OUT/images/, OUT/depth/ (16-bit mm). colmap: one scene with all its videos (or
    --video alone) as a COLMAP model, OUT/sparse/0/ (cameras, images, points3D from the depth;
    text and binary), OUT/images/, OUT/depth/."""
    from nrc_data.sources.export import export_as

    click.echo(f"wrote {export_as(fmt, data, out, scene, video)}")
