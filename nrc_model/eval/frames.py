"""The frames an evaluation reads: which (a split's scenes, evenly spaced), and their fields
decoded, a damaged field named by its shard and frame key."""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from nrc_data.contract.fields import RGB
from nrc_data.contract.manifest import MANIFEST, load_index, load_manifest
from nrc_data.contract.reader import FrameReader
from nrc_data.contract.records import Frame
from nrc_data.run.errors import ConfigError, DatasetError
from nrc_data.run.fileio import sha256_file


def select_frames(frames: Path, split_from: Path | None = None, split: str = "test",
                  max_frames: int | None = None) -> list[dict]:
    """Index rows of the frames to evaluate: those of ``split``'s scenes when ``split_from``
    names a pair dataset made from ``frames``; at most ``max_frames``, evenly spaced."""
    frames = Path(frames)
    if max_frames is not None and max_frames < 1:
        raise ConfigError("max_frames", f"must be at least 1, got {max_frames}")
    manifest = load_manifest(frames, kind="frames")
    rows = load_index(frames, manifest).to_pylist()
    if split_from is not None:
        pairs = load_manifest(Path(split_from), kind="pairs")
        if pairs["source"]["manifest_sha256"] != sha256_file(frames / MANIFEST):
            raise DatasetError(f"{split_from}: its pairs were made from another frame dataset than {frames}")
        if split not in pairs["splits"]:
            raise DatasetError(f"{split_from}: no split {split!r} (splits: {', '.join(pairs['splits'])})")
        scenes = set(pairs["splits"][split])
        rows = [r for r in rows if r["scene"] in scenes]
    if not rows:
        raise DatasetError(f"{frames}: no frames to evaluate" + (f" in split {split!r}" if split_from else ""))
    if max_frames is not None and len(rows) > max_frames:
        rows = [rows[i] for i in np.linspace(0, len(rows) - 1, max_frames).round().astype(int)]
    return rows


def read_frames(root: Path, rows: list[dict], need: tuple[str, ...] = ()) -> list[Frame]:
    """The frames of index rows, every field they have decoded (depth as float32 metres);
    ``need``: fields ("depth", "inst") the caller cannot do without (DatasetError if a frame
    lacks one)."""
    out = []
    with FrameReader(Path(root)) as reader:
        for row in rows:
            for field in need:
                if row[f"{field}_offset"] is None:
                    what = {"depth": "depth maps", "inst": "instance maps"}[field]
                    raise DatasetError(f"{root}: frame {row['key']} has no {field} field; this command needs {what}")
            out.append(reader.frame(row, float_dtype=np.float32))
    return out


def read_images(root: Path, rows: list[dict]) -> Iterator[np.ndarray]:
    """(H, W, 3) uint8 colour image of each row, in order (the other fields left unread)."""
    with FrameReader(Path(root)) as reader:
        for row in rows:
            yield reader.frame(row, fields=(RGB.name,)).rgb
