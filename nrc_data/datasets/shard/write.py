"""Writing pair shards: one job per shard reads the frames it needs by offset and copies their
encoded bytes (never decoded), with each pair's record."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from nrc_data.contract.fields import FIELDS, PAIR_FIELDS, RECORD, RGB, SIDES, pair_key
from nrc_data.contract.reader import FrameReader
from nrc_data.contract.records import camera_json, pair_record
from nrc_data.contract.store import ShardStore
from nrc_data.run.errors import DatasetError
from nrc_data.run.executor import Executor, LocalExecutor, tally

from .index import FrameIndex
from .measure import Progress

# The pair index's columns that point into a shard (each has _offset and _size).
PAIR_COLUMNS = (*PAIR_FIELDS, RECORD)


def write_pair_shard(data_root: str, out_root: str, rel: str, pairs: pa.Table, src: dict[str, list],
                     tgt: dict[str, list], fields: list[str]) -> dict:
    """Write one pair shard, copying the frames' encoded bytes; return its manifest entry.

    ``pairs`` are the plan's rows of this shard; ``src`` and ``tgt`` the frame index columns of
    each pair's source and target. Columns, not row dicts: this loop is the sharder's hot path.
    """
    plan = pairs.to_pydict()
    keys = [pair_key(i) for i in plan["pair_id"]]
    with FrameReader(Path(data_root)) as reader:
        def cameras(frames: dict, i: int) -> tuple[bytes, bytes]:
            try:
                return camera_json(reader.read_span(frames["shard"][i], frames["json_offset"][i], frames["json_size"][i]))
            except (ValueError, KeyError) as e:
                raise DatasetError(f"{Path(data_root) / frames['shard'][i]}: frame {frames['key'][i]}: bad record ({e})") from None

        spans_of = {side: [(frames[f"{f}_offset"], frames[f"{f}_size"]) for f in fields] for side, frames in (("src", src), ("tgt", tgt))}
        # rgb first: its extension is the frame's; the maps' members are named as the table says
        map_members = {side: [FIELDS[f].pair_members(side)[0] for f in fields[1:]] for side in SIDES}

        def members(side: str, frames: dict, i: int) -> list[tuple[str, bytes]]:
            shard = frames["shard"][i]
            names = [side + frames["rgb_name"][i][len(RGB.name):]] + map_members[side]
            return [(name, reader.read_span(shard, offsets[i], sizes[i])) for name, (offsets, sizes) in zip(names, spans_of[side])]

        def samples():
            for i, key in enumerate(keys):
                (k_src, pose_src), (k_tgt, pose_tgt) = cameras(src, i), cameras(tgt, i)
                record = pair_record(plan["pair_id"][i], plan["scene"][i], plan["video"][i], src["t"][i], tgt["t"][i],
                                     src["key"][i], tgt["key"][i], plan["angle_deg"][i], plan["baseline_m"][i],
                                     plan["covisibility"][i], plan["split"][i], (k_src, k_tgt, pose_src, pose_tgt))
                yield key, members("src", src, i) + members("tgt", tgt, i) + [(RECORD, record)]

        def make_index(spans):
            columns = {"key": keys, **{c: plan[c] for c in ("pair_id", "split", "scene", "video")},
                       "src_t": src["t"], "tgt_t": tgt["t"], "src_key": src["key"], "tgt_key": tgt["key"],
                       **{c: plan[c] for c in ("angle_deg", "baseline_m", "covisibility")}, "shard": [rel] * len(keys)}
            names = {name.split(".")[0]: name for name in spans[0]} if spans else {}  # same fields in every sample
            for column in PAIR_COLUMNS:
                field = PAIR_FIELDS.get(column)
                if field is not None and field.opt_in and field.name not in fields:
                    continue  # an opt-in field's columns only in an index of pairs carrying it
                name = names.get(column)
                columns[f"{column}_offset"] = [s[name][0] for s in spans] if name else [None] * len(spans)
                columns[f"{column}_size"] = [s[name][1] for s in spans] if name else [None] * len(spans)
            return pa.table(columns)

        return ShardStore(Path(out_root), "pairs").write_shard(rel, samples(), make_index)


def write_shards(data_root: Path, out: Path, ordered: pa.Table, index: FrameIndex, fields: list[str],
                 run: Executor = LocalExecutor(), report: Progress | None = None) -> list[str]:
    """Write every shard of the plan ``ordered`` not yet complete, one job per shard; return all
    shard paths."""
    report = report or (lambda stage, done, total: None)
    store = ShardStore(out, "pairs")
    shard_col = ordered.column("shard").to_numpy(zero_copy_only=False)
    starts = np.flatnonzero(np.r_[True, shard_col[1:] != shard_col[:-1]])  # shards are contiguous
    bounds = dict(zip(shard_col[starts], zip(starts, np.diff(np.r_[starts, len(shard_col)]))))
    todo = [rel for rel in bounds if not store.is_complete(rel)]
    needed = ["key", "t", "shard", "rgb_name", "json_offset", "json_size",
              *[f"{f}_{part}" for f in fields for part in ("offset", "size")]]

    def jobs():
        for rel in todo:
            start, n = bounds[rel]
            # A copy: a slice would take the whole plan's buffers along into every job's pickle.
            pairs = ordered.take(np.arange(start, start + n))
            yield (str(data_root), str(out), rel, pairs, index.columns(pairs.column("src"), needed),
                   index.columns(pairs.column("tgt"), needed), fields)

    add = tally(lambda done, total: report("write", done, total), sum(int(bounds[rel][1]) for rel in todo))
    run.map(write_pair_shard, jobs(), lambda entry: add(entry["samples"]))
    return list(bounds)
