"""``nrc-model``: train NRC on pair shards. A thin layer: parse, call the library, print.

Options take their defaults and help from the config dataclasses' fields (``field_option``);
the modules that import torch are imported inside the commands, so ``--help`` loads no torch.
"""

from __future__ import annotations

from cli.startup import exit_on_ctrl_c_while_starting

exit_on_ctrl_c_while_starting("nrc-model")  # first: the imports below take half a second

import json
import os
import typing

import click

from cli.common import ProgressBar, bound_values, config_from, field_option, in_cli_terms, on_ctrl_c, one_line_errors
from nrc_data.loading.order import SAMPLINGS
from nrc_model.configs import (
    DEVICES,
    INPUT_NORMS,
    PRESETS,
    CodebookConfig,
    EncoderConfig,
    ModelConfig,
    RenderConfig,
    TrainConfig,
    VariationConfig,
    read_config_file,
    resolve_config,
)
from nrc_model.eval.configs import (
    EVAL_DEVICES,
    PROTOCOLS,
    AblationConfig,
    DepthOrderConfig,
    FeaturesConfig,
    SegmentConfig,
    SheetConfig,
)
from nrc_model.run_dir import last_checkpoint

RESUMED = "or with --resume the run's"
NOT_WRITTEN = "{} not written; rerunning the same command starts over"  # a result written at the end, on Ctrl-C


@click.group()
def main():
    """nrc-model: Neural Radiance Field Codebooks on posed frame-pair shards."""


@main.command()
@field_option(TrainConfig, "shards", required=True)
@field_option(TrainConfig, "out", required=True)
@field_option(TrainConfig, "preset", type=click.Choice(sorted(PRESETS)), fallback=f"{TrainConfig.preset}, {RESUMED}")
@field_option(TrainConfig, "steps", fallback=f"the preset's, {RESUMED}")
@field_option(TrainConfig, "batch_size", fallback=f"the preset's, {RESUMED}")
@field_option(TrainConfig, "rays", fallback=f"the preset's, {RESUMED}")
@field_option(RenderConfig, "coarse", "--samples", fallback="the preset's")
@field_option(RenderConfig, "fine", "--fine-samples", fallback="the preset's")
@field_option(TrainConfig, "lr", fallback=f"the preset's, {RESUMED}")
@field_option(TrainConfig, "device", type=click.Choice(DEVICES), fallback=f"{TrainConfig.device}, {RESUMED}")
@field_option(TrainConfig, "amp", fallback=f"off, {RESUMED}")
@field_option(TrainConfig, "seed", fallback=f"{TrainConfig.seed}, {RESUMED}")
@field_option(TrainConfig, "workers", fallback=f"{TrainConfig.workers}, {RESUMED}")
@field_option(TrainConfig, "sampling", type=click.Choice(SAMPLINGS), fallback=f"{TrainConfig.sampling}, {RESUMED}")
@field_option(TrainConfig, "persistent_workers", "--persistent-workers/--restart-workers",
              fallback=f"persistent, {RESUMED}")
@field_option(TrainConfig, "checkpoint_every", fallback=f"{TrainConfig.checkpoint_every}, {RESUMED}")
@field_option(TrainConfig, "cache_dir")
@field_option(TrainConfig, "cache_limit")
@field_option(TrainConfig, "init_from")
@field_option(EncoderConfig, "input_norm", type=click.Choice(INPUT_NORMS), fallback=EncoderConfig.input_norm)
@field_option(TrainConfig, "freeze_encoder_steps", fallback=f"{TrainConfig.freeze_encoder_steps}, {RESUMED}")
@field_option(VariationConfig, "enabled", "--no-variation", "no_variation", flag_value=False, default=None,
              help="ablation: no intra-code variation module")  # a negation's help
@field_option(CodebookConfig, "fixed_codes", help="ablation: a fixed codebook of this size",
              fallback="the preset's (a learned size)")
@click.option("--resume", is_flag=True, help="continue the run in --out from checkpoints/last.pt")
@click.option("--config", "config_file", default=None, help="JSON file of TrainConfig fields (model overrides under 'model')")
@click.option("--no-progress", is_flag=True, help="no progress bar")
@one_line_errors
def train(resume, config_file, no_progress, **values):
    """Train NRC on the pair shards SHARDS; write OUT/config.json, OUT/metrics.jsonl (one row
    per step: step, loss, psnr, active_codes, score, pairs_per_s, data_s, and on a GPU
    gpu_mem_mb) and OUT/checkpoints/*.pt. Run it under `torchrun --no-python` for DDP (gloo on
    CPU, nccl on GPU)."""
    from nrc_model.train import RunExists
    from nrc_model.train import train as train_model

    model = model_overrides(values)
    resumed = None
    if resume:
        from nrc_model.checkpoint import run_settings  # torch: only a resume reads a checkpoint

        resumed = run_settings(last_checkpoint(values["out"]))
    cfg = resolve_config({**bound_values(TrainConfig, values), "model": model or None}, config_file, resumed)
    ignored = [what for what, given in (("the model flags", model),
                                        ("--config's model section", config_file and "model" in read_config_file(config_file)))
               if given]
    if resume and ignored:
        click.echo(f"nrc-model train: note: --resume takes the model from the checkpoint and ignores "
                   f"{' and '.join(ignored)}", err=True)
    master = int(os.environ.get("RANK", "0")) == 0
    bar = ProgressBar("train", "step", enabled=not no_progress and master)

    def progress(row):
        bar(row["step"], cfg.steps, loss=f"{row['loss']:.4f}", psnr=f"{row['psnr']:.2f}", codes=row["active_codes"],
            pairs_s=row["pairs_per_s"])

    def kept() -> str:  # train saved checkpoints/last.pt if a step was done
        return ("checkpoints/last.pt saved, --resume continues" if last_checkpoint(cfg.out).is_file()
                else "nothing saved (no step was done): run the same command again, without --resume")

    with on_ctrl_c(kept), bar:
        try:
            row = train_model(cfg, resume=resume, progress=progress,
                              note=lambda line: click.echo(f"nrc-model train: {line}", err=True))
        except RunExists as e:
            raise ValueError(f"{e.out}: holds a run already; pass --resume to continue it, or use another --out") from None
    if master:
        click.echo(json.dumps(row))


def model_overrides(values: dict) -> dict:
    """The model config sections (TrainConfig.model) that train's options bound to their fields
    set: each given option's field in its section; a fixed codebook's size makes it fixed, too."""
    model: dict = {}
    for section, kind in typing.get_type_hints(ModelConfig).items():
        given = {k: v for k, v in bound_values(kind, values).items() if v is not None}
        if given:
            model[section] = given
    if "fixed_codes" in model.get("codebook", {}):
        model["codebook"] = {"learned_size": False, **model["codebook"]}
    return model


def eval_options(cls: type):
    """The options of an evaluation command that name what it reads (fields of EvalConfig, as
    ``cls`` sets them), and --no-progress."""
    options = [
        field_option(cls, "checkpoint"),
        field_option(cls, "frames"),
        field_option(cls, "split_from"),
        field_option(cls, "split"),
        field_option(cls, "protocol", type=click.Choice(PROTOCOLS)),
        field_option(cls, "max_frames"),
        field_option(cls, "device", type=click.Choice(EVAL_DEVICES)),
        click.option("--no-progress", is_flag=True, help="no progress bar"),
    ]

    def decorate(fn):
        for option in reversed(options):
            fn = option(fn)
        return fn

    return decorate


@main.command()
@eval_options(SegmentConfig)
@field_option(SegmentConfig, "out", help="output directory")
@click.option("--verbose", is_flag=True, help="also print the per-class table (OUT/classes.json)")
@one_line_errors
def segment(no_progress, verbose, **values):
    """Unsupervised segmentation: each frame's feature cells assigned to the nearest active
    code, scored with the baselines (k-means on colour fitted over all frames, per-frame
    k-means on colour and on colour + position, random). Writes OUT/masks/<key>.png (16-bit
    code per pixel), OUT/vis/<key>.png (image, ground truth, prediction), OUT/metrics.json
    (ARI and FG-ARI against instances and classes, per frame and mean; NMI and purity against
    classes over all frames pooled), OUT/classes.json (per class: its code, the code's share
    of it and purity) and OUT/categories.png (the most used codes' crops, from different
    scenes, with their majority class). Frames without instance maps are drawn, not scored;
    mask-only frames (one foreground instance each) are scored foreground against background
    (each method's best IoU with the foreground), and a protocol that keeps none of the frames'
    pixels says why in one line.
    OUT holds one run: an older segment output there is replaced, a folder holding anything
    else refused."""
    from nrc_model.eval.report import classes_table, segment_table, segment_title
    from nrc_model.eval.segment import segment as run

    cfg = config_from(SegmentConfig, values)
    with on_ctrl_c(f"{cfg.out} holds no metrics.json, no finished segment run; rerunning the same command starts "
                   "over"), ProgressBar("segment", "frame", enabled=not no_progress) as bar:
        metrics = run(cfg, progress=bar)
    if metrics["scored_frames"] == 0 or "nothing_scored" in metrics:
        click.echo(in_cli_terms(f"{segment_title(metrics)}; wrote {cfg.out}/masks/, vis/ and categories.png, unscored",
                                click.get_current_context()))
        return
    click.echo(segment_table(metrics))
    if verbose:
        click.echo("\n" + classes_table(cfg.out, metrics["frames"]))


@main.command("depth-order")
@eval_options(DepthOrderConfig)
@field_option(DepthOrderConfig, "pairs")
@field_option(DepthOrderConfig, "stride")
@field_option(DepthOrderConfig, "out", help="output JSON file")
@one_line_errors
def depth_order(no_progress, **values):
    """Depth ordering (the paper's protocol): which of two objects is nearer, from NRC's rendered
    depth over the segment that best overlaps each object. Writes OUT with accuracy, n_pairs
    and the same for a k-means baseline; frames without depth or instance maps are not scored."""
    from nrc_model.eval.depth_order import depth_order as run
    from nrc_model.eval.report import depth_order_table, depth_order_title

    cfg = config_from(DepthOrderConfig, values)
    with on_ctrl_c(NOT_WRITTEN.format(cfg.out)), ProgressBar("depth-order", "frame", enabled=not no_progress) as bar:
        result = run(cfg, progress=bar)
    click.echo(in_cli_terms(depth_order_title(result), click.get_current_context()))
    if result["scored_frames"] and "nothing_scored" not in result:
        click.echo(depth_order_table(result))


@main.command()
@eval_options(SheetConfig)
@field_option(SheetConfig, "out", help="image to write: .png, .jpg or .jpeg")
@one_line_errors
def codebook(no_progress, **values):
    """Draw the codebook: one row per active code with crops of the largest regions assigned
    to it, from different frames (the paper's Figure 1)."""
    from nrc_model.eval.figures import codebook_sheet

    cfg = config_from(SheetConfig, values)
    with on_ctrl_c(NOT_WRITTEN.format(cfg.out)):
        click.echo(f"wrote {codebook_sheet(cfg)}")


@main.command()
@click.argument("run")
@one_line_errors
def curves(run):
    """Plot RUN/metrics.jsonl (loss, PSNR, active codes and the score s over steps) into RUN/curves.png."""
    from nrc_model.eval.figures import curves as draw

    click.echo(f"wrote {draw(run)}")


@main.command("export-features")
@eval_options(FeaturesConfig)
@field_option(FeaturesConfig, "out", help="output directory")
@field_option(FeaturesConfig, "grid")
@one_line_errors
def export_features(no_progress, **values):
    """Frozen per-frame features for downstream policies: the categorical code of every feature
    cell and pooled instance codes, in OUT/features.parquet (with OUT/meta.json)."""
    from nrc_model.eval.features import export_features as run

    cfg = config_from(FeaturesConfig, values)
    with on_ctrl_c(f"nothing new written in {cfg.out}; rerunning the same command starts over"), \
            ProgressBar("export-features", "frame", enabled=not no_progress) as bar:
        meta = run(cfg, progress=bar)
    click.echo(f"{cfg.out}: {meta['frames']} frames, codes {meta['shapes']['codes']}, "
               f"instance {meta['shapes']['instance']}")


@main.command()
@click.option("--segment", "seg_dir", required=True, help="output directory of nrc-model segment")
@click.option("--depth-order", "do_json", required=True, help="output file of nrc-model depth-order")
@one_line_errors
def report(seg_dir, do_json):
    """One table: segment's scores (ARI, FG-ARI at instance and class level, NMI and purity
    across frames) and depth-order accuracy, for NRC and the baselines. Refuses results of
    different checkpoints or frame datasets; warns about files that do not say theirs."""
    from nrc_model.eval.report import report as table

    text, notes = table(seg_dir, do_json)
    for note in notes:
        click.echo(f"nrc-model report: warning: {note}", err=True)
    click.echo(in_cli_terms(text, click.get_current_context()))  # a result's reason names settings


@main.command()
@field_option(AblationConfig, "shards")
@field_option(AblationConfig, "frames")
@field_option(AblationConfig, "split_from")
@field_option(AblationConfig, "split")
@field_option(AblationConfig, "out")
@field_option(AblationConfig, "preset", type=click.Choice(sorted(PRESETS)))
@field_option(AblationConfig, "steps")
@field_option(AblationConfig, "minutes")
@field_option(AblationConfig, "seed")
@field_option(AblationConfig, "fixed_codes")
@field_option(AblationConfig, "protocol", type=click.Choice(PROTOCOLS))
@field_option(AblationConfig, "max_frames")
@field_option(AblationConfig, "device", type=click.Choice(DEVICES))
@field_option(AblationConfig, "workers")
@click.option("--no-progress", is_flag=True, help="no progress bars")
@one_line_errors
def ablate(no_progress, **values):
    """The paper's ablation (Table 5): train NRC with a fixed codebook (--fixed-codes) or a
    learned number of codes, each without and with the variation module, on the same data,
    seed and budget; evaluate each with segment. Writes OUT/ablation.json (a row per variant:
    ARI, FG-ARI, NMI, active codes, final PSNR, steps), OUT/<variant>/ (its run) and
    OUT/<variant>/seg/; prints the table. Rerun to resume: finished rows are kept, an
    interrupted one resumes its training."""
    from nrc_model.eval.ablate import ablate as run
    from nrc_model.eval.report import ablation_table

    if values["steps"] is not None and values["minutes"] is not None:
        raise ValueError("--steps and --minutes: give one budget, not both")
    with on_ctrl_c("rerun the same command to resume"), AblationBars(enabled=not no_progress) as bars:
        result = run(config_from(AblationConfig, values), bars)
    click.echo(ablation_table(result))


class AblationBars:
    """An ablation's progress (nrc_model.eval.ablate.AblationProgress): a line per row's stage
    on stderr and a bar for its training and its evaluation."""

    def __init__(self, enabled: bool):
        self.enabled, self.bar = enabled, None

    def row(self, index, variant, status):
        self.close()
        click.echo(f"ablate: row {index + 1}/4, {variant.label}: {status}", err=True)
        if status in ("trains", "resumes training"):
            self.bar = ProgressBar(variant.name, "%", enabled=self.enabled)
        elif status == "evaluates":
            self.bar = ProgressBar("segment", "frame", enabled=self.enabled)

    def step(self, row, fraction):
        self.bar(int(100 * fraction), 100, step=row["step"], psnr=f"{row['psnr']:.2f}", codes=row["active_codes"])

    def frames(self, done, total):
        self.bar(done, total)

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self) -> "AblationBars":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
