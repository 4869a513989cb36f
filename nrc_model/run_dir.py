"""A run directory of ``nrc-model train``: config.json (the settings of its latest start),
metrics.jsonl (the metrics log: a row per step) and checkpoints/ (last.pt, written with every
checkpoint, and step-NNNNNNN.pt every checkpoint_every steps). Imports no torch."""

from __future__ import annotations

import json
from pathlib import Path

from nrc_data.run.errors import DatasetError
from nrc_data.run.fileio import atomic_path, loads_json, parse_json, write_json_atomic


def last_checkpoint(out) -> Path:
    """OUT/checkpoints/last.pt: the checkpoint a resume starts from."""
    return Path(out) / "checkpoints" / "last.pt"


def numbered_checkpoint(out, step: int) -> Path:
    return Path(out) / "checkpoints" / f"step-{step:07d}.pt"


def metrics_log(out) -> Path:
    return Path(out) / "metrics.jsonl"


def write_run_config(out, train: dict, model: dict, world: int) -> None:
    """OUT/config.json: the training and model settings of a run and its number of ranks."""
    write_json_atomic(Path(out) / "config.json", {"train": train, "model": model, "world_size": world})


def truncate_metrics(out, step: int) -> None:
    """Keep the metrics log's rows up to ``step``: steps logged after the last checkpoint are redone."""
    path = metrics_log(out)
    if path.exists():
        rows = []
        for line in path.read_text().splitlines():
            try:
                if loads_json(line)["step"] <= step:
                    rows.append(line)
            except (ValueError, KeyError, TypeError):
                pass  # a line cut short by a kill, or one that is no row of ours: a resume redoes its step
        with atomic_path(path) as tmp:
            tmp.write_text("".join(r + "\n" for r in rows))


def log_row(out, row: dict) -> None:
    with open(metrics_log(out), "a") as f:
        f.write(json.dumps(row) + "\n")


def read_metrics(out, keys: tuple[str, ...]) -> list[dict]:
    """The rows of OUT's metrics log, each holding ``keys`` with numbers; ValueError naming the
    file (and the line) if it is missing, holds no rows, or a line is not such a row."""
    out, path = Path(out), metrics_log(out)
    if not path.is_file():
        raise DatasetError(f"{path}: missing; is {out} a run directory of nrc-model train?")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        rows.append(parse_json(line, f"{path}: line {n} is not JSON"))
        missing = [k for k in keys if not isinstance(rows[-1], dict) or k not in rows[-1]]
        if missing:
            raise DatasetError(f"{path}: line {n} lacks {', '.join(missing)}; is it a metrics log of nrc-model train?")
        for key in keys:  # every value the log holds is a number (NaN where a run diverged)
            value = rows[-1][key]
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise DatasetError(f"{path}: line {n}: {key} must be a number, got {value!r:.40}")
    if not rows:
        raise DatasetError(f"{path}: no rows yet")
    return rows
