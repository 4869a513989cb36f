"""The paper's ablation (Table 5): a fixed codebook of 25 codes or a learned number of codes,
without and with the variation module; four runs on the same data, seed and budget, each
scored by ``segment`` on the test split.

``OUT/ablation.json`` holds the arguments (the datasets by their content: their manifests'
sha256, whatever the paths that name them) and a row per finished variant, written after
each, so that a rerun skips finished rows; a row interrupted in training resumes it (train's
``--resume``), one that finished training but not its evaluation is only evaluated. Each row
trains in ``OUT/<variant>/`` (a run directory of ``nrc-model train``) and is evaluated into
``OUT/<variant>/seg/``.
"""

from __future__ import annotations

import dataclasses
import re
import time
from pathlib import Path

import torch

from nrc_data.contract.manifest import MANIFEST
from nrc_data.run.errors import ConfigError, DatasetError
from nrc_data.run.fileio import sha256_file, write_json_atomic
from nrc_data.run.lock import output_lock
from nrc_model.checkpoint import load_checkpoint
from nrc_model.configs import TrainConfig, resolve_config
from nrc_model.eval.configs import VARIANTS, AblationConfig, SegmentConfig, Variant
from nrc_model.eval.frames import select_frames
from nrc_model.eval.results import ABLATION, METRICS, NUMBER, OBJECT, TRAINED, read_result
from nrc_model.eval.segment import segment
from nrc_model.run_dir import last_checkpoint, read_metrics
from nrc_model.train import train

UNLIMITED_STEPS = 10**9  # a --minutes budget ends training, not a step count
PSNR_WINDOW = 50  # final PSNR: the mean over the last steps (a single batch's PSNR is noisy)
DATASETS = ("shards", "frames", "split_from")  # arguments compared by what they name, not how it is written
BUDGET = {"seconds_at_step?": {"*": NUMBER}, "seconds?": NUMBER}  # ROW/budget.json
WRITER = "nrc-model ablate"
STEP_KEY = re.compile(r"[0-9]{1,18}")  # a step number, as budget.json's keys write it


class AblationProgress:
    """What an ablation reports as it goes; the methods do nothing here (override them)."""

    def row(self, index: int, variant: Variant, status: str) -> None:
        """Row ``index`` (0-based) of ``variant`` enters a stage: trains, resumes, evaluates, done."""

    def step(self, row: dict, fraction: float) -> None:
        """A training step's metrics row; ``fraction`` of the row's budget spent."""

    def frames(self, done: int, total: int) -> None:
        """Evaluation progress in frames."""


class TimeBudget:
    """A row's training time, counted over its interrupted and resumed runs; as train's
    ``stop``, it ends training once ``minutes`` are spent (never, without minutes).

    ROW/budget.json maps each step at which train writes last.pt to the seconds spent by then
    (saved as train is about to write it, and when a run ends otherwise). A run resuming from
    last.pt at step s goes on from the seconds of step s, and a run starting from scratch from
    none: time spent on steps that a kill or a failure threw away is never counted."""

    def __init__(self, path: Path, minutes: float | None, checkpoint_every: int, steps: int,
                 resumed_step: int | None):
        self.path, self.minutes, self.checkpoint_every, self.steps = path, minutes, checkpoint_every, steps
        self.at_step: dict[int, float] = {}
        if resumed_step is not None and path.exists():
            saved = read_result(path, BUDGET, WRITER)
            for k in saved.get("seconds_at_step", {}):  # str.isdigit alone passes "²", which int() refuses
                if not STEP_KEY.fullmatch(k):
                    raise ValueError(f"{path}: seconds_at_step must map steps to seconds, got a key {k!r:.40}")
            self.at_step = {int(k): v for k, v in saved.get("seconds_at_step", {}).items() if int(k) <= resumed_step}
            if not self.at_step and "seconds" in saved:  # written before steps were recorded
                self.at_step = {resumed_step: saved["seconds"]}
        self.step = resumed_step or 0
        self.before = self.at_step[max(self.at_step)] if self.at_step else 0.0
        self.started = time.monotonic()

    def seconds(self) -> float:
        return self.before + time.monotonic() - self.started

    def spent(self) -> bool:
        return self.minutes is not None and self.seconds() >= self.minutes * 60

    def save(self) -> None:
        """Record the seconds spent by the last step seen."""
        self.at_step[self.step] = round(self.seconds(), 3)
        write_json_atomic(self.path, {"seconds_at_step": {str(k): v for k, v in sorted(self.at_step.items())}})

    def __call__(self, row: dict) -> bool:
        self.step = row["step"]
        spent = self.spent()
        if spent or row["step"] % self.checkpoint_every == 0 or row["step"] == self.steps:  # as train writes last.pt
            self.save()
        return spent


def final_psnr(run: Path) -> float:
    """The mean PSNR of a run's last ``PSNR_WINDOW`` logged steps."""
    psnr = [r["psnr"] for r in read_metrics(run, ("psnr",))[-PSNR_WINDOW:]]
    return sum(psnr) / len(psnr)


def train_config(cfg: AblationConfig, variant: Variant) -> TrainConfig:
    """The training configuration of a variant's row: the same for every row but the model."""
    model = {"variation": {"enabled": variant.variation}}
    if not variant.learned_size:
        model["codebook"] = {"learned_size": False, "fixed_codes": cfg.fixed_codes}
    steps = UNLIMITED_STEPS if cfg.minutes is not None else cfg.steps
    return resolve_config({"shards": cfg.shards, "out": str(Path(cfg.out) / variant.name), "preset": cfg.preset,
                           "steps": steps, "seed": cfg.seed, "workers": cfg.workers, "device": cfg.device,
                           "model": model}, None)


def _train_row(cfg: AblationConfig, variant: Variant, index: int, progress: AblationProgress) -> dict:
    """Train (or resume) a variant's run to its budget; ROW/trained.json says it is done."""
    run = Path(cfg.out) / variant.name
    done_file, last = run / "trained.json", last_checkpoint(run)
    if done_file.exists():
        return _read_trained(done_file, last)
    tcfg = train_config(cfg, variant)
    resume = last.exists()
    step = load_checkpoint(last)["step"] if resume else None
    budget = TimeBudget(run / "budget.json", cfg.minutes, tcfg.checkpoint_every, tcfg.steps, step)
    finished = resume and (budget.spent() or step >= tcfg.steps)  # killed before trained.json
    if not finished:
        progress.row(index, variant, "resumes training" if resume else "trains")

        def step(row):
            fraction = budget.seconds() / (cfg.minutes * 60) if cfg.minutes else row["step"] / tcfg.steps
            progress.step(row, min(1.0, fraction))

        try:
            train(tcfg, resume=resume, progress=step, stop=budget)
        finally:  # an interrupted row resumes with the time it has left
            budget.save()
    seconds = budget.before if finished else budget.seconds()
    trained = {"step": load_checkpoint(last)["step"], "train_seconds": round(seconds, 3)}
    write_json_atomic(done_file, trained)
    return trained


def _read_trained(done_file: Path, last: Path) -> dict:
    """ROW/trained.json, its step checked against the checkpoint the row is scored on (where it
    came from); DatasetError naming the file where they differ."""
    trained = read_result(done_file, TRAINED, WRITER)
    step = load_checkpoint(last)["step"]
    if trained["step"] != step:
        raise DatasetError(f"{done_file}: says step {trained['step']}, but the row's {last} is at step {step}; "
                           f"remove {done_file.name}, and a rerun writes it again from the checkpoint")
    return trained


def _evaluate_row(cfg: AblationConfig, variant: Variant, device: str, progress: AblationProgress) -> dict:
    """A trained row scored by segment on the evaluation split (into ROW/seg/)."""
    run = Path(cfg.out) / variant.name
    seg = segment(SegmentConfig(str(last_checkpoint(run)), cfg.frames, str(run / "seg"), split_from=cfg.split_from,
                                split=cfg.split, protocol=cfg.protocol, max_frames=cfg.max_frames, seed=cfg.seed,
                                device=device), progress=progress.frames)
    return {"label": variant.label, "learned_size": variant.learned_size, "variation": variant.variation,
            "fixed_codes": None if variant.learned_size else cfg.fixed_codes, "final_psnr": final_psnr(run),
            "active_codes": seg["active_codes"], "frames": seg["frames"],
            **{m.name: seg[m.name] for m in METRICS if m.in_ablation}}


def _trained_some(run: Path) -> bool:
    """Has a row's run directory kept any training (a checkpoint)?"""
    return (run / "trained.json").exists() or last_checkpoint(run).exists()


def dataset_identity(spec: str) -> str:
    """What a dataset argument names, by content: its manifest's sha256 for a dataset directory;
    anything else (a shard pattern, a URL) as written."""
    manifest = Path(spec) / MANIFEST
    return f"manifest sha256 {sha256_file(manifest)}" if manifest.is_file() else spec


def changed_settings(have: dict, settings: dict, identity: dict) -> list[str]:
    """The arguments of an ablation.json's content ``have`` that differ from these (``identity``:
    the datasets' by ``dataset_identity``); a file from before identities compares the paths."""
    if "identity" not in have:
        return sorted(k for k in settings if have["config"].get(k) != settings[k])
    what = {k: v for k, v in settings.items() if k not in DATASETS}
    return sorted([k for k in what if have["config"].get(k) != what[k]] +
                  [k for k in DATASETS if have["identity"].get(k) != identity[k]])


def ablate(cfg: AblationConfig, progress: AblationProgress | None = None) -> dict:
    """Train and evaluate the four variants that are not done yet; return ablation.json's content."""
    progress = progress or AblationProgress()
    out = Path(cfg.out)
    settings = dataclasses.asdict(cfg)
    del settings["out"], settings["workers"], settings["device"]  # how, not what: free to change on resume
    for variant in VARIANTS:  # bad arguments refused now, not after hours of training
        train_config(cfg, variant)
    select_frames(Path(cfg.frames), Path(cfg.split_from), cfg.split, cfg.max_frames)
    identity = {name: dataset_identity(settings[name]) for name in DATASETS}
    with output_lock(out, WRITER):
        path = out / "ablation.json"
        fresh = {"config": settings, "identity": identity, "rows": {}}
        result = read_result(path, {**ABLATION, "identity?": OBJECT}, WRITER) if path.exists() else fresh
        changed = changed_settings(result, settings, identity)
        if changed:
            if result["rows"] or any(_trained_some(out / v.name) for v in VARIANTS):
                raise ConfigError("out", f"{out} holds an ablation made with other arguments ({', '.join(changed)}); "
                                         "use another")
            result = fresh  # a run that failed before making anything binds nothing
        result.update(config=settings, identity=identity)  # the paths as given this time, the same content
        write_json_atomic(path, result)
        device = cfg.device if cfg.device != "auto" else "cuda" if torch.cuda.is_available() else "cpu"  # segment's
        for index, variant in enumerate(VARIANTS):
            if variant.name in result["rows"]:
                progress.row(index, variant, "done")
                continue
            trained = _train_row(cfg, variant, index, progress)
            progress.row(index, variant, "evaluates")
            result["rows"][variant.name] = {**_evaluate_row(cfg, variant, device, progress), **trained}
            write_json_atomic(path, result)
            progress.row(index, variant, "done")
    return result
