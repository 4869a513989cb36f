"""The files the evaluation commands write, read back checked, and what each was made from; and
the table of segment's metrics (METRICS), which segment, the report, the ablation and the
checks of their files all read.

``segment``'s metrics.json, ``depth-order``'s JSON and the ablation's ablation.json and
trained.json are read by other commands (report, ablate's resume); whatever their structure,
a file that is not what its command writes is one line naming the file, the key and what is
wrong, never a traceback. Each evaluation result records its identity: the sha256 of the
checkpoint and of the frame dataset's manifest (the content, whatever the paths), the split
evaluated (and its pair dataset's manifest sha256), the frame limit; results are joined only
where those and the protocol agree. Imports no torch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from nrc_data.contract.manifest import MANIFEST
from nrc_data.run.fileio import read_json_object, sha256_file

# A kind of value: (what it must be, as said in an error; the test it passes).
Kind = tuple[str, Callable[[object], bool]]


def _real(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def score_in(lo: float, hi: float) -> Kind:
    """A score in [lo, hi], or null where nothing was scored."""
    return f"a number in [{lo:g}, {hi:g}] or null (unscored)", lambda v: v is None or (_real(v) and lo <= v <= hi)


COUNT: Kind = ("an integer >= 0", lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0)
NUMBER: Kind = ("a finite number", _real)
ARI: Kind = score_in(-1, 1)  # scikit-learn's adjusted_rand_score: at least -0.5, at most 1
FRACTION: Kind = score_in(0, 1)  # an accuracy, NMI, purity
TEXT: Kind = ("a string", lambda v: isinstance(v, str))
FLAG: Kind = ("true or false", lambda v: isinstance(v, bool))
OBJECT: Kind = ("an object", lambda v: isinstance(v, dict))


def each(spec: dict) -> dict:
    """A spec of an object whose every value (by any name) is an object of ``spec``."""
    return {"*": spec}


def check_structure(doc: dict, spec: dict, path: Path, writer: str, at: str = "") -> None:
    """ValueError naming ``path`` and the key unless ``doc`` holds every key of ``spec`` with a
    value of its kind (a Kind, or a nested spec of an object; ``each`` for a mapping; a key
    ending in "?" may be left out, as older files do). ``writer``: the command that writes the
    file, for the message."""
    missing = [f"{at}{key}" for key in spec if not key.endswith("?") and key != "*" and key not in doc]
    if missing:
        raise ValueError(f"{path}: no {', '.join(missing)} (written by an older {writer}, or not by it)")
    for key, kind in spec.items():
        if key == "*":
            for name, value in doc.items():
                _check_value(value, kind, path, writer, f"{at}{name}")
        elif key.removesuffix("?") in doc:
            _check_value(doc[key.removesuffix("?")], kind, path, writer, f"{at}{key.removesuffix('?')}")


def _check_value(value, kind, path: Path, writer: str, at: str) -> None:
    if isinstance(kind, dict):
        if not isinstance(value, dict):
            raise ValueError(f"{path}: {at} must be an object, got {_shown(value)}")
        check_structure(value, kind, path, writer, at + ".")
    elif not kind[1](value):
        raise ValueError(f"{path}: {at} must be {kind[0]}, got {_shown(value)}")


def _shown(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def check_at_most(doc: dict, path: Path, part: str, whole: str, at: str = "") -> None:
    """ValueError naming ``path`` if the count ``part`` of ``doc`` (where it has one) exceeds
    the count ``whole`` it is a part of."""
    if doc.get(part, 0) > doc[whole]:
        raise ValueError(f"{path}: {at}{part} must be at most {at}{whole} ({doc[whole]}), got {doc[part]}")


def read_result(path: Path, spec: dict, writer: str) -> dict:
    """The JSON object in ``path`` that ``writer`` wrote, its structure checked against ``spec``."""
    doc = read_json_object(Path(path), (), writer)
    check_structure(doc, spec, Path(path), writer)
    return doc


# --- the metrics: one table ---------------------------------------------------------------------

@dataclass(frozen=True)
class Metric:
    """One of segment's scores of a method (NRC, each baseline): how it is measured, the range it
    lies in, and where the results and tables hold it."""

    name: str
    """its key in metrics.json (a method's, a frame's row) and in ablation.json's rows"""
    measure: str
    """how it is measured, a key of segment's MEASURES: ARI or IoU (per frame), NMI or purity (pooled)"""
    truth: str
    """the labels the prediction is compared with: "instances", "classes", or "either": per frame,
    the better of the two (the paper: correct at the class or at the instance level); for an
    IoU, the region a segment is to cover: "foreground" or "background"."""
    pixels: str
    """the pixels measured, a Truth mask: "scored" (the protocol's) or "foreground" (those less
    Wall, Floor and Ceiling)"""
    pooled: bool
    """False: a frame's score, and a method's the mean over its scored frames; True: over the
    pixels of all frames pooled (categories across scenes)"""
    kind: Kind
    """its range, as a result file is checked against it"""
    column: str | None
    """its header in segment's and report's tables of frames with instance maps; None: measured
    on mask-only frames alone (a result of other frames does not hold it)"""
    in_ablation: bool
    """kept in ablation.json's rows"""
    ablation_column: str | None = None
    """its header in the ablation's table (Table 5); None: not shown there"""
    mask_column: str | None = None
    """its header in the tables of mask-only frames (one foreground instance each, scored
    foreground against background); None: not measured there (the result holds it as null)"""


METRICS = (
    Metric("ari", "ARI", "either", "scored", False, ARI, "ARI", True, "ARI"),
    Metric("fg_ari", "ARI", "either", "foreground", False, ARI, "FG-ARI", True),
    Metric("ari_instance", "ARI", "instances", "scored", False, ARI, "ARI inst", False),
    Metric("ari_class", "ARI", "classes", "scored", False, ARI, "ARI class", True),
    Metric("fg_ari_instance", "ARI", "instances", "foreground", False, ARI, "FG inst", False),
    Metric("fg_ari_class", "ARI", "classes", "foreground", False, ARI, "FG class", True, "FG-ARI class"),
    Metric("category_nmi", "NMI", "classes", "scored", True, FRACTION, "NMI", True, mask_column="NMI fg/bg"),
    Metric("category_nmi_fg", "NMI", "classes", "foreground", True, FRACTION, "NMI fg", True, "NMI fg"),
    Metric("code_purity_fg", "purity", "classes", "foreground", True, FRACTION, "purity fg", True),
    Metric("fg_iou", "IoU", "foreground", "scored", False, FRACTION, None, False, mask_column="FG IoU"),
    Metric("bg_iou", "IoU", "background", "scored", False, FRACTION, None, False, mask_column="BG IoU"),
    Metric("ari_fg_bg", "ARI", "instances", "scored", False, ARI, None, False, mask_column="ARI fg/bg"),
)
# The ablation table's columns after the metrics: what each row's run gives (header, key, kind).
ABLATION_RUN_COLUMNS = (("codes", "active_codes", COUNT), ("PSNR", "final_psnr", NUMBER), ("steps", "step", COUNT))


def segment_metrics(mask: bool) -> tuple[Metric, ...]:
    """The metrics segment measures on frames with instance maps, or (``mask``) on mask-only
    frames, in the order of their tables (per-frame ones first)."""
    return tuple(sorted((m for m in METRICS if (m.mask_column if mask else m.column)), key=lambda m: m.pooled))


def segment_columns(mask: bool) -> list[tuple[str, str]]:
    """(header, key) of segment's table of frames with instance maps, or of mask-only frames."""
    return [(m.mask_column if mask else m.column, m.name) for m in segment_metrics(mask)]


def ablation_columns() -> list[tuple[str, str]]:
    """(header, key) of the ablation table's columns after the variant: the metrics it shows,
    then ABLATION_RUN_COLUMNS."""
    return ([(m.ablation_column, m.name) for m in METRICS if m.ablation_column]
            + [(header, key) for header, key, _ in ABLATION_RUN_COLUMNS])


# --- what the commands write ----------------------------------------------------------------

SCORES = {m.name if m.column else m.name + "?": m.kind for m in METRICS}  # mask-only ones: in their results alone
SEGMENT_RESULT = {"frames": COUNT, "scored_frames?": COUNT, "protocol": TEXT, "active_codes": COUNT,
                  "truth?": TEXT, "nothing_scored?": TEXT, **SCORES, "baselines": each({"shared_labels": FLAG, **SCORES})}
DEPTH_ORDER_SCORE = {"accuracy": FRACTION, "n_pairs": COUNT, "ties?": COUNT}
DEPTH_ORDER_RESULT = {**DEPTH_ORDER_SCORE, "baseline": {"name": TEXT, **DEPTH_ORDER_SCORE},
                      "frames": COUNT, "scored_frames?": COUNT, "protocol?": TEXT, "nothing_scored?": TEXT}
ABLATION_ROW = {"label": TEXT, **{m.name: m.kind for m in METRICS if m.ablation_column},
                **{key: kind for _, key, kind in ABLATION_RUN_COLUMNS}}  # what its table reads
ABLATION = {"config": OBJECT, "rows": each(ABLATION_ROW)}
TRAINED = {"step": COUNT, "train_seconds": NUMBER}
MAYBE_TEXT: Kind = ("a string or null", lambda v: v is None or isinstance(v, str))
IDENTITY = {"checkpoint_sha256": TEXT, "frames_sha256": TEXT, "split?": MAYBE_TEXT, "split_from_sha256?": MAYBE_TEXT,
            "max_frames?": ("an integer >= 1 or null", lambda v: v is None or COUNT[1](v) and v >= 1)}


MARKER = ".nrc-segment"  # written first: a segment output, finished or interrupted, that may be replaced


def read_segment(seg_dir: Path) -> dict:
    """SEG/metrics.json, checked; ValueError naming SEG where it holds no finished segment run."""
    seg_dir = Path(seg_dir)
    path = seg_dir / "metrics.json"
    if seg_dir.is_dir() and not path.exists():  # metrics.json is written last
        why = ("an interrupted nrc-model segment: rerun it" if (seg_dir / MARKER).exists() else
               "is it an output folder of nrc-model segment?")
        raise ValueError(f"{seg_dir}: holds no finished segment run (no metrics.json; {why})")
    doc = read_result(path, SEGMENT_RESULT, "nrc-model segment")
    check_at_most(doc, path, "scored_frames", "frames")
    return doc


def read_depth_order(path: Path) -> dict:
    doc = read_result(path, DEPTH_ORDER_RESULT, "nrc-model depth-order")
    check_at_most(doc, path, "scored_frames", "frames")
    check_at_most(doc, path, "ties", "n_pairs")
    check_at_most(doc["baseline"], path, "ties", "n_pairs", "baseline.")
    return doc


# --- identity ----------------------------------------------------------------------------------

def result_identity(cfg) -> dict:
    """What an evaluation result of ``cfg`` (an EvalConfig) was computed on, by content: the
    checkpoint's sha256 and the frame dataset's manifest's; the split (null: every scene) and the
    manifest sha256 of the pair dataset it is of (or the sha256 of NYU's splits.mat); the frame
    limit."""
    split_from = None if cfg.split_from is None else Path(cfg.split_from)
    split_from = None if split_from is None else sha256_file(split_from if split_from.is_file() else split_from / MANIFEST)
    return {"checkpoint_sha256": sha256_file(Path(cfg.checkpoint)),
            "frames_sha256": sha256_file(Path(cfg.frames) / MANIFEST),
            "split": None if cfg.split_from is None else cfg.split, "split_from_sha256": split_from,
            "max_frames": cfg.max_frames}


def _evaluated_on(result: dict) -> dict[str, str]:
    """What must agree for results to be joined, as far as ``result`` records it (older files
    lack some): its checkpoint, frame dataset, split and protocol, as said in an error."""
    identity, on = result.get("identity"), {}
    if identity is not None:
        on["checkpoint"] = f"sha256 {identity['checkpoint_sha256'][:12]}"
        on["frame dataset"] = f"sha256 {identity['frames_sha256'][:12]}"
        if "split" in identity:
            on["split"] = ("every scene" if identity["split"] is None else
                           f"{identity['split']!r} of pairs sha256 {(identity.get('split_from_sha256') or '')[:12]}")
    if "protocol" in result:
        on["protocol"] = result["protocol"]
    return on


JOINED = ("checkpoint", "frame dataset", "split", "protocol")  # what results joined must share


def joined_identity(results: dict[Path, dict]) -> list[str]:
    """Check that ``results`` (by file) were computed by one checkpoint on one frame dataset's
    split, scored by one protocol: ValueError naming two files and what differs; a note for each
    file that records not all of it."""
    notes, known = [], {}
    for path, result in results.items():
        if "identity" in result:
            _check_value(result["identity"], IDENTITY, path, "evaluation command", "identity")
        known[path] = _evaluated_on(result)
        missing = [what for what in JOINED if what not in known[path]]
        if missing:
            notes.append(f"{path}: records no {', '.join(missing)} (an older command wrote it); whether it "
                         "belongs with the others there is not checked")
    (first, theirs), *others = known.items()
    for path, on in others:
        for what in JOINED:
            if what in on and what in theirs and on[what] != theirs[what]:
                raise ValueError(f"{path}: made with another {what} than {first} ({on[what]} against {theirs[what]}); "
                                 "join results of one checkpoint on one split of one frame dataset, by one protocol")
    return notes
