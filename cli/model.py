"""``nrc-model``: train NRC on pair shards. A thin layer: parse, call the library, print."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import click

from cli.common import ProgressBar, one_line_errors
from nrc_model.configs import PRESETS, resolve_config
from nrc_model.train import RunExists
from nrc_model.train import train as train_model


@click.group()
def main():
    """nrc-model: Neural Radiance Field Codebooks on posed frame-pair shards."""


@main.command()
@click.option("--shards", required=True, help="pair dataset directory (train split), brace pattern, glob or URLs")
@click.option("--out", required=True, help="run directory")
@click.option("--preset", type=click.Choice(sorted(PRESETS)), default=None, help="defaults: tiny (CPU, a minute), small (CPU, the category recipe) or paper (GPU)  [default: tiny]")
@click.option("--steps", type=int, default=None, help="optimizer steps in all (resume goes on to this)")
@click.option("--batch-size", type=int, default=None, help="pairs per step per rank")
@click.option("--rays", type=int, default=None, help="target rays per pair")
@click.option("--samples", type=int, default=None, help="coarse samples per ray")
@click.option("--fine-samples", type=int, default=None, help="importance samples per ray (0: none)")
@click.option("--lr", type=float, default=None, help="Adam learning rate")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None, help="[default: auto]")
@click.option("--amp", is_flag=True, default=None, help="bfloat16 autocast on CUDA")
@click.option("--seed", type=int, default=None)
@click.option("--workers", type=int, default=None, help="loader workers per rank [default: 2]")
@click.option("--checkpoint-every", type=int, default=None, help="steps between numbered checkpoints [default: 1000]")
@click.option("--init-from", default=None, help="start the encoder from this checkpoint")
@click.option("--no-variation", is_flag=True, help="ablation: no intra-code variation module")
@click.option("--fixed-codes", type=int, default=None, help="ablation: a fixed codebook of this size")
@click.option("--resume", is_flag=True, help="continue the run in --out from checkpoints/last.pt")
@click.option("--config", "config_file", default=None, help="JSON file of TrainConfig fields (model overrides under 'model')")
@click.option("--no-progress", is_flag=True, help="no progress bar")
@one_line_errors
def train(shards, out, preset, steps, batch_size, rays, samples, fine_samples, lr, device, amp, seed, workers,
          checkpoint_every, init_from, no_variation, fixed_codes, resume, config_file, no_progress):
    """Train NRC on the pair shards SHARDS; write OUT/config.json, OUT/metrics.jsonl (one row
    per step: step, loss, psnr, active_codes, pairs_per_s) and OUT/checkpoints/*.pt. Run it
    under `torchrun --no-python` for DDP (gloo on CPU, nccl on GPU)."""
    model: dict = {}
    if samples is not None or fine_samples is not None:
        model["render"] = {k: v for k, v in (("coarse", samples), ("fine", fine_samples)) if v is not None}
    if no_variation:
        model["variation"] = {"enabled": False}
    if fixed_codes is not None:
        model["codebook"] = {"learned_size": False, "fixed_codes": fixed_codes}
    cli = {"shards": shards, "out": out, "preset": preset, "steps": steps, "batch_size": batch_size, "rays": rays,
           "lr": lr, "device": device, "amp": amp or None, "seed": seed, "workers": workers,
           "checkpoint_every": checkpoint_every, "init_from": init_from, "model": model or None}
    cfg = resolve_config(cli, config_file, resume=resume)
    if resume and model:
        click.echo("nrc-model train: note: --resume takes the model from the checkpoint; model flags are ignored", err=True)
    master = int(os.environ.get("RANK", "0")) == 0
    bar = ProgressBar("train", "step", enabled=not no_progress and master)

    def progress(row):
        bar(row["step"], cfg.steps, loss=f"{row['loss']:.4f}", psnr=f"{row['psnr']:.2f}", codes=row["active_codes"],
            pairs_s=row["pairs_per_s"])

    try:
        row = train_model(cfg, resume=resume, progress=progress)
    except RunExists as e:
        raise ValueError(f"{e.out}: holds a run already; pass --resume to continue it, or use another --out") from None
    except KeyboardInterrupt:
        bar.close()
        click.echo("nrc-model train: interrupted; checkpoints/last.pt saved, --resume continues", err=True)
        sys.exit(130)
    bar.close()
    if master:
        click.echo(json.dumps(row))


split_options = [
    click.option("--checkpoint", required=True, help="a checkpoint written by nrc-model train"),
    click.option("--frames", required=True, help="the frame dataset to evaluate on"),
    click.option("--split-from", default=None, help="a pair dataset made from FRAMES: evaluate the scenes of its --split"),
    click.option("--split", default="test", show_default=True, help="split of --split-from"),
    click.option("--protocol", type=click.Choice(["paper", "all"]), default="paper", show_default=True,
                 help="paper: the paper's 20 largest categories plus floor and ceiling; all: every pixel with an instance"),
    click.option("--max-frames", type=int, default=None, help="at most this many frames, evenly spaced"),
    click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True),
    click.option("--no-progress", is_flag=True, help="no progress bar"),
]


def with_split_options(fn):
    for option in reversed(split_options):
        fn = option(fn)
    return fn


@main.command()
@with_split_options
@click.option("--out", required=True, help="output directory")
@click.option("--verbose", is_flag=True, help="also print the per-class table (OUT/classes.json)")
@one_line_errors
def segment(checkpoint, frames, split_from, split, protocol, max_frames, device, no_progress, out, verbose):
    """Unsupervised segmentation: each frame's feature cells assigned to the nearest active
    code, scored with the baselines (k-means on colour fitted over all frames, per-frame
    k-means on colour and on colour + position, random). Writes OUT/masks/<key>.png (16-bit
    code per pixel), OUT/vis/<key>.png (image, ground truth, prediction), OUT/metrics.json
    (ARI and FG-ARI against instances and classes, per frame and mean; NMI and purity against
    classes over all frames pooled), OUT/classes.json (per class: its code, the code's share
    of it and purity) and OUT/categories.png (the most used codes' crops, from different
    scenes, with their majority class)."""
    from nrc_model.eval.segment import segment as run

    bar = ProgressBar("segment", "frame", enabled=not no_progress)
    metrics = run(checkpoint, frames, out, split_from=split_from, split=split, protocol=protocol,
                  max_frames=max_frames, device=device, progress=bar)
    bar.close()
    click.echo(segment_table(metrics))
    if verbose:
        path = Path(out) / "classes.json"
        click.echo(f"\nNRC's codes per class, every pixel with an instance of {metrics['frames']} frames ({path}):")
        classes = json.loads(path.read_text())["classes"]
        click.echo(format_table([(c["class_name"], c["share"], c["code"], c["code_share_of_class"], c["code_purity"])
                                 for c in classes], ("class", "share", "its code", "code's share", "code purity")))


def segment_table(metrics: dict, extra: tuple[str, dict] | None = None) -> str:
    """segment's table of NRC and the baselines; ``extra``: (header, value by method name)."""
    from nrc_model.eval.segment import table

    header, rows = table(metrics)
    if extra:
        header, rows = header + (extra[0],), [r + (extra[1].get(r[0].removesuffix(" *")),) for r in rows]
    title = f"{metrics['frames']} frames, protocol {metrics['protocol']}, {metrics['active_codes']} active codes"
    return "\n".join([title, format_table(rows, header),
                      "ARI, FG-ARI: per frame the better of instance and class level; NMI, purity: all frames pooled",
                      "* labels per frame, no identity across frames: NMI and purity pool unrelated labels"])


@main.command("depth-order")
@with_split_options
@click.option("--pairs", type=int, default=2000, show_default=True, help="object pairs to score")
@click.option("--stride", type=int, default=4, show_default=True, help="render depth at every STRIDE-th pixel")
@click.option("--out", required=True, help="output JSON file")
@one_line_errors
def depth_order(checkpoint, frames, split_from, split, protocol, max_frames, device, no_progress, pairs, stride, out):
    """Depth ordering (the paper's protocol): which of two objects is nearer, from NRC's rendered
    depth over the segment that best overlaps each object. Writes OUT with accuracy, n_pairs
    and the same for a k-means baseline."""
    from nrc_model.eval.depth_order import depth_order as run

    bar = ProgressBar("depth-order", "frame", enabled=not no_progress)
    result = run(checkpoint, frames, out, split_from=split_from, split=split, pairs=pairs, protocol=protocol,
                 max_frames=max_frames, stride=stride, device=device, progress=bar)
    bar.close()
    click.echo(format_table([("NRC", result["accuracy"], result["n_pairs"]),
                             (result["baseline"]["name"], result["baseline"]["accuracy"], result["baseline"]["n_pairs"])],
                            ("method", "accuracy", "pairs")))


def format_table(rows, header) -> str:
    def cell(v):
        return "-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)

    cells = [header] + [tuple(cell(v) for v in r) for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in cells)


@main.command()
@with_split_options
@click.option("--out", required=True, help="image to write: .png, .jpg or .jpeg")
@one_line_errors
def codebook(checkpoint, frames, split_from, split, protocol, max_frames, device, no_progress, out):
    """Draw the codebook: one row per active code with crops of the largest regions assigned
    to it, from different frames (the paper's Figure 1)."""
    from nrc_model.eval.figures import codebook_sheet

    max_frames = 64 if max_frames is None else max_frames
    click.echo(f"wrote {codebook_sheet(checkpoint, frames, out, split_from, split, max_frames, device=device)}")


@main.command()
@click.argument("run")
@one_line_errors
def curves(run):
    """Plot RUN/metrics.jsonl (loss, PSNR, active codes over steps) into RUN/curves.png."""
    from nrc_model.eval.figures import curves as draw

    click.echo(f"wrote {draw(run)}")


@main.command("export-features")
@with_split_options
@click.option("--out", required=True, help="output directory")
@click.option("--grid", type=int, default=8, show_default=True, help="instance codes pooled to GRID x GRID")
@one_line_errors
def export_features(checkpoint, frames, split_from, split, protocol, max_frames, device, no_progress, out, grid):
    """Frozen per-frame features for downstream policies: the categorical code of every feature
    cell and pooled instance codes, in OUT/features.parquet (with OUT/meta.json)."""
    from nrc_model.eval.features import export_features as run

    bar = ProgressBar("export-features", "frame", enabled=not no_progress)
    meta = run(checkpoint, frames, out, split_from, split, max_frames, grid, device, progress=bar)
    bar.close()
    click.echo(f"{out}: {meta['frames']} frames, codes {meta['shapes']['codes']}, instance {meta['shapes']['instance']}")


@main.command()
@click.option("--segment", "seg_dir", required=True, help="output directory of nrc-model segment")
@click.option("--depth-order", "do_json", required=True, help="output file of nrc-model depth-order")
@one_line_errors
def report(seg_dir, do_json):
    """One table: segment's scores (ARI, FG-ARI at instance and class level, NMI and purity
    across frames) and depth-order accuracy, for NRC and the baselines."""
    from nrc_data.run.fileio import read_json_object
    from nrc_model.eval.segment import TABLE_KEYS

    seg = read_json_object(Path(seg_dir) / "metrics.json", TABLE_KEYS, "nrc-model segment")
    do = read_json_object(do_json, ("accuracy", "n_pairs", "baseline"), "nrc-model depth-order")
    depth = {"NRC": do["accuracy"], "kmeans_rgb": do["baseline"]["accuracy"]}
    click.echo(f"{do['n_pairs']} object pairs for depth order")
    click.echo(segment_table(seg, ("depth order", depth)))


@main.command()
@click.option("--shards", required=True, help="pair dataset directory (train split), as for train")
@click.option("--frames", required=True, help="the frame dataset the pairs were made from")
@click.option("--split-from", required=True, help="the pair dataset whose --split scenes are evaluated")
@click.option("--split", default="test", show_default=True, help="split of --split-from")
@click.option("--out", required=True, help="ablation directory (rerun the command to resume)")
@click.option("--preset", type=click.Choice(sorted(PRESETS)), default="tiny", show_default=True)
@click.option("--steps", type=int, default=None, help="optimizer steps per row  [default: the preset's]")
@click.option("--minutes", type=float, default=None, help="wall-clock training minutes per row, instead of --steps")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--fixed-codes", type=int, default=25, show_default=True, help="codebook size of the fixed rows")
@click.option("--protocol", type=click.Choice(["paper", "all"]), default="paper", show_default=True)
@click.option("--max-frames", type=int, default=None, help="evaluate at most this many frames, evenly spaced")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--workers", type=int, default=2, show_default=True, help="loader workers of training")
@click.option("--no-progress", is_flag=True, help="no progress bars")
@one_line_errors
def ablate(shards, frames, split_from, split, out, preset, steps, minutes, seed, fixed_codes, protocol, max_frames,
           device, workers, no_progress):
    """The paper's ablation (Table 5): train NRC with a fixed codebook (--fixed-codes) or a
    learned number of codes, each without and with the variation module, on the same data,
    seed and budget; evaluate each with segment. Writes OUT/ablation.json (a row per variant:
    ARI, FG-ARI, NMI, active codes, final PSNR, steps), OUT/<variant>/ (its run) and
    OUT/<variant>/seg/; prints the table. Rerun to resume: finished rows are kept, an
    interrupted one resumes its training."""
    from nrc_model.eval.ablate import TABLE_COLUMNS, AblationConfig, AblationProgress, table_rows
    from nrc_model.eval.ablate import ablate as run

    class Bars(AblationProgress):
        bar = None

        def row(self, index, variant, status):
            self.close()
            click.echo(f"ablate: row {index + 1}/4, {variant.label}: {status}", err=True)
            if status in ("trains", "resumes training"):
                self.bar = ProgressBar(variant.name, "%", enabled=not no_progress)
            elif status == "evaluates":
                self.bar = ProgressBar("segment", "frame", enabled=not no_progress)

        def step(self, row, fraction):
            self.bar(int(100 * fraction), 100, step=row["step"], psnr=f"{row['psnr']:.2f}", codes=row["active_codes"])

        def frames(self, done, total):
            self.bar(done, total)

        def close(self):
            if self.bar is not None:
                self.bar.close()
                self.bar = None

    if steps is not None and minutes is not None:
        raise ValueError("--steps and --minutes: give one budget, not both")
    cfg = AblationConfig(shards=shards, frames=frames, split_from=split_from, out=out, preset=preset, steps=steps,
                         minutes=minutes, seed=seed, fixed_codes=fixed_codes, workers=workers, device=device,
                         split=split, protocol=protocol, max_frames=max_frames)
    bars = Bars()
    try:
        result = run(cfg, bars)
    except KeyboardInterrupt:
        bars.close()
        click.echo("nrc-model ablate: interrupted; rerun the same command to resume", err=True)
        sys.exit(130)
    bars.close()
    click.echo(format_table(table_rows(result), ("variant",) + tuple(h for h, _ in TABLE_COLUMNS)))
