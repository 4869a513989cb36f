"""``nrc-data shard``: turn a frame dataset into posed frame-pair shards.

Every frame shard is first checked against the source manifest's sha256 (a job per shard; sha256
runs at ~450 MB/s per core here): a damaged frame must never become pairs, where a JPEG's damage would
be invisible behind the pair shard's own, fresh sha256. Then four steps, each resumable:

1. plan: sliding windows over every video, pairs drawn per window with the seed, the angle
   filter (index rows only, no image is read);
2. measure: co-visibility of each candidate from its target's depth (one job per scene, cached
   in PAIRS/parts/covisibility/), then the co-visibility filter;
3. order: scenes split by the seed, the pairs of each split permuted by the seed and cut into
   shards, so that every shard mixes many scenes and videos; the plan is saved;
4. write: one job per shard reads the frames it needs by offset and copies their encoded
   bytes, never decoding them; then PAIRS/pairs.parquet and PAIRS/manifest.json.

The check's jobs and those of steps 2 and 4 run on an executor (nrc_data.run.executor: this process, local workers or
a Ray cluster); the bytes written do not depend on which.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.parquet as pq

from nrc_data.contract import schemas
from nrc_data.contract.fields import DEPTH, FIELDS, INST, PAIR_FIELDS, RECORD, RGB, SCHEMA_VERSION, SIDES, pair_key
from nrc_data.contract.manifest import load_index, load_manifest
from nrc_data.contract.reader import FrameReader
from nrc_data.contract.records import camera_json
from nrc_data.contract.store import ShardStore
from nrc_data.geometry.camera import rigid_mask
from nrc_data.geometry.pairs import baselines, covisibility, draw_pairs, optical_axis_angles, split_scenes
from nrc_data.run.claim import claim_output
from nrc_data.run.errors import DatasetError
from nrc_data.run.executor import Executor, ExecutorConfig, LocalExecutor, open_executor, tally
from nrc_data.run.fileio import atomic_path, sha256_file, write_json_atomic
from nrc_data.run.lock import output_lock

DEFAULT_SPLIT = (("train", 0.9), ("val", 0.05), ("test", 0.05))
Progress = Callable[[str, int, int], None]  # (stage, done, total)


@dataclass(frozen=True)
class ShardConfig:
    window: int = 5
    """frames per sliding window (the paper: 5)"""
    stride: int = 1
    """frames between window starts"""
    pairs_per_window: int = 1
    """(source, target) pairs drawn per window"""
    max_angle: float | None = None
    """keep pairs whose optical axes differ by at most this many degrees"""
    min_covisibility: float | None = None
    """keep pairs where at least this fraction of target depth pixels is seen by the source"""
    split: tuple[tuple[str, float], ...] = DEFAULT_SPLIT
    """(name, fraction) per split; scenes are divided, never shared"""
    pairs_per_shard: int = 1000
    """pairs per output tar"""
    fields: tuple[str, ...] | None = None
    """frame fields to copy (rgb is always one); None: every field the frames have"""
    seed: int = 0

    def __post_init__(self):
        if self.window < 2:
            raise ValueError(f"--window must be at least 2, got {self.window}")
        for name, low in (("stride", 1), ("pairs_per_window", 1), ("pairs_per_shard", 1), ("seed", 0)):
            if getattr(self, name) < low:
                raise ValueError(f"--{name.replace('_', '-')} must be at least {low}, got {getattr(self, name)}")
        if self.pairs_per_window > self.window * (self.window - 1):
            raise ValueError(f"--pairs-per-window {self.pairs_per_window} exceeds the {self.window * (self.window - 1)} "
                             f"ordered pairs of a window of {self.window}")
        if self.max_angle is not None and not 0 <= self.max_angle <= 180:
            raise ValueError(f"--max-angle must be in [0, 180] degrees, got {self.max_angle}")
        if self.min_covisibility is not None and not 0 <= self.min_covisibility <= 1:
            raise ValueError(f"--min-covisibility must be in [0, 1], got {self.min_covisibility}")
        if self.fields is not None:
            unknown = [f for f in self.fields if f not in FIELDS]
            if unknown:
                raise ValueError(f"--fields: unknown field {unknown[0]!r} (choose from {', '.join(FIELDS)})")
            if RGB.name not in self.fields:
                raise ValueError("--fields must include rgb")

    def record(self, fields: list[str]) -> dict:
        """The manifest's config: every argument the pairs depend on."""
        return {"window": self.window, "stride": self.stride, "pairs_per_window": self.pairs_per_window,
                "max_angle": self.max_angle, "min_covisibility": self.min_covisibility,
                "split": dict(self.split), "seed": self.seed, "fields": fields,
                "pairs_per_shard": self.pairs_per_shard}


# --- the frame index --------------------------------------------------------------------------

@dataclass
class FrameIndex:
    """Columns of frames.parquet as arrays, rows in (scene, video, t) order."""

    table: pa.Table
    scene: np.ndarray  # (N,)
    video: np.ndarray
    t: np.ndarray
    cam2world: np.ndarray  # (N, 4, 4) float64
    has_depth: bool
    has_inst: bool

    @classmethod
    def load(cls, root: Path, manifest: dict) -> "FrameIndex":
        table = load_index(root, manifest)
        scene = table.column("scene").to_numpy().astype(np.int64)
        video = table.column("video").to_numpy().astype(np.int64)
        t = table.column("t").to_numpy().astype(np.int64)
        order = np.lexsort((t, video, scene))
        if not np.array_equal(order, np.arange(len(order))):
            table, scene, video, t = table.take(order), scene[order], video[order], t[order]
        flat = table.column("cam2world").combine_chunks().flatten().to_numpy()
        cam2world = flat.reshape(-1, 4, 4).astype(np.float64)
        rigid = rigid_mask(cam2world)
        if not rigid.all():  # angles, baselines and co-visibility assume rigid poses
            raise DatasetError(f"{Path(root) / manifest['index']['path']}: frame {table.column('key')[int(np.argmin(rigid))].as_py()} "
                               f"has a cam2world that is not a rigid transform; see nrc-data verify {root}")
        return cls(table, scene, video, t, cam2world,
                   has_depth=table.column("depth_offset").null_count == 0 and len(table) > 0,
                   has_inst=table.column("inst_offset").null_count == 0 and len(table) > 0)

    def videos(self) -> list[tuple[int, int, int, int]]:
        """(scene, video, first row, frame count) per video."""
        key = self.scene * 1000 + self.video
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        counts = np.diff(np.r_[starts, len(key)])
        return [(int(self.scene[s]), int(self.video[s]), int(s), int(c)) for s, c in zip(starts, counts)]

    def rows(self, indices) -> list[dict]:
        return self.table.take(pa.array(indices, pa.int64())).to_pylist()

    def columns(self, indices, names: list[str] | None = None) -> dict[str, list]:
        table = self.table if names is None else self.table.select(names)
        return table.take(pa.array(indices, pa.int64())).to_pydict()


# --- 0. check the source ------------------------------------------------------------------------

def check_frame_shards(data_root: Path, source: dict, run: Executor = LocalExecutor(),
                       progress: Progress | None = None) -> None:
    """DatasetError naming the first frame shard of the manifest ``source`` that is missing or
    whose bytes differ from its sha256 (a job per shard on ``run``)."""
    entries = source["shards"]
    jobs = ((str(data_root), entry["path"], entry["sha256"]) for entry in entries)
    report = progress or (lambda stage, done, total: None)
    add = tally(lambda done, total: report("check", done, total), len(entries))
    run.map(_check_frame_shard, jobs, lambda _: add(1))


def _check_frame_shard(data_root: str, rel: str, sha256: str) -> None:
    path, manifest = Path(data_root) / rel, Path(data_root) / "manifest.json"
    if not path.is_file():
        raise DatasetError(f"{path}: missing (listed in {manifest})")
    if sha256_file(path) != sha256:
        raise DatasetError(f"{path}: sha256 differs from {manifest}'s (a damaged or changed frame shard); "
                           f"no pairs are made from it, see nrc-data verify {data_root}")


# --- 1. plan -----------------------------------------------------------------------------------

def plan_candidates(index: FrameIndex, cfg: ShardConfig) -> dict[str, np.ndarray]:
    """Candidate pairs as arrays: src, tgt (frame rows), scene, video, angle_deg, baseline_m.

    Video (scene, video) draws with its own generator, so its pairs never depend on others."""
    check_window(index, cfg)
    videos = index.videos()
    chunks = []
    for scene, video, first, n in videos:
        pairs = draw_pairs(n, cfg.window, cfg.stride, cfg.pairs_per_window, np.random.default_rng([cfg.seed, scene, video]))
        chunks.append(first + pairs)
    rows = np.concatenate(chunks) if chunks else np.zeros((0, 2), np.int64)
    src, tgt = rows[:, 0], rows[:, 1]
    return {
        "src": src, "tgt": tgt, "scene": index.scene[src], "video": index.video[src],
        # Rounded below the poses' float32 precision, so 30-degree turns measure exactly 30.
        "angle_deg": np.round(optical_axis_angles(index.cam2world[src], index.cam2world[tgt]), 4),
        "baseline_m": np.round(baselines(index.cam2world[src], index.cam2world[tgt]), 5),
    }


def check_window(index: FrameIndex, cfg: ShardConfig) -> None:
    """ValueError unless some video is at least a window long."""
    longest = max((n for *_, n in index.videos()), default=0)
    if longest < cfg.window:
        raise ValueError(f"--window {cfg.window} is longer than every video (the longest has {longest} frames)")


def select(plan: dict[str, np.ndarray], keep: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[keep] for k, v in plan.items()}


# --- 2. measure --------------------------------------------------------------------------------

def _intrinsics(row: dict) -> np.ndarray:
    return np.array([[row["fx"], 0.0, row["cx"]], [0.0, row["fy"], row["cy"]], [0.0, 0.0, 1.0]])


def measure_scene(data_root: str, rows: list[dict], pairs: np.ndarray) -> np.ndarray:
    """(P,) co-visibility of (P, 2) pairs given as positions into ``rows`` (frame index rows)."""
    depth_cache: dict[int, np.ndarray] = {}
    out = np.zeros(len(pairs), np.float64)
    with FrameReader(Path(data_root)) as reader:
        for p, (s, t) in enumerate(pairs):
            if t not in depth_cache:
                depth_cache[t] = reader.frame(rows[t], fields=(DEPTH.name,)).depth
            src, tgt = rows[s], rows[t]
            out[p] = covisibility(depth_cache[t], _intrinsics(tgt), _pose(tgt), _intrinsics(src), _pose(src),
                                  (src["width"], src["height"]))
    return out


def _pose(row: dict) -> np.ndarray:
    return np.array(row["cam2world"], np.float64).reshape(4, 4)


def _measure_job(data_root: str, cache: str, rows: list[dict], pairs: np.ndarray) -> int:
    values = measure_scene(data_root, rows, pairs)
    with atomic_path(Path(cache)) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, values)
    return len(values)


def measure(data_root: Path, out: Path, index: FrameIndex, plan: dict, run: Executor, progress: Progress) -> np.ndarray:
    """Co-visibility of every candidate, one job per scene, each scene cached once measured."""
    cache_dir = out / "parts" / "covisibility"
    scenes = np.unique(plan["scene"])
    todo = [int(s) for s in scenes if not (cache_dir / f"scene-{int(s):06d}.npy").is_file()]

    def jobs():
        for scene in todo:
            members = np.flatnonzero(plan["scene"] == scene)
            frames, local = np.unique(np.stack([plan["src"][members], plan["tgt"][members]], 1), return_inverse=True)
            yield str(data_root), str(cache_dir / f"scene-{scene:06d}.npy"), index.rows(frames), local.reshape(-1, 2)

    add = tally(lambda done, total: progress("measure", done, total), int(np.isin(plan["scene"], todo).sum()))
    run.map(_measure_job, jobs(), add)
    values = np.zeros(len(plan["scene"]), np.float64)
    for scene in scenes:
        members = np.flatnonzero(plan["scene"] == scene)
        values[members] = np.load(cache_dir / f"scene-{int(scene):06d}.npy")
    return values


# --- 3. order ----------------------------------------------------------------------------------

def order_pairs(plan: dict, splits: dict[str, list[int]], cfg: ShardConfig) -> pa.Table:
    """The final plan: pairs permuted with the seed, split by scene, numbered, cut into shards."""
    scene_split = np.full(max(max(v, default=0) for v in splits.values()) + 1, -1)
    for k, scenes in enumerate(splits.values()):
        scene_split[scenes] = k
    perm = np.random.default_rng([cfg.seed, 0x9A15]).permutation(len(plan["src"]))
    split_index = scene_split[plan["scene"]]
    columns: dict[str, list] = {k: [] for k in ("pair_id", "split", "shard", *plan)}
    next_id = 0
    for k, name in enumerate(splits):
        members = perm[split_index[perm] == k]
        for col, values in plan.items():
            columns[col].append(values[members])
        columns["pair_id"].append(np.arange(next_id, next_id + len(members)))
        columns["split"].append(np.full(len(members), name, dtype=object))
        shard_names = np.array([f"{name}/pairs-{i:06d}.tar" for i in range(-(-len(members) // cfg.pairs_per_shard))], dtype=object)
        columns["shard"].append(shard_names[np.arange(len(members)) // cfg.pairs_per_shard])
        next_id += len(members)
    # NaN co-visibility (frames without depth) becomes null.
    return pa.table({k: pa.array(np.concatenate(v), from_pandas=True) for k, v in columns.items()})


# --- 4. write ----------------------------------------------------------------------------------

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
                record = orjson.dumps({
                    "schema_version": SCHEMA_VERSION, "pair_id": plan["pair_id"][i], "scene": plan["scene"][i],
                    "video": plan["video"][i], "src_t": src["t"][i], "tgt_t": tgt["t"][i],
                    "src_key": src["key"][i], "tgt_key": tgt["key"][i],
                    "angle_deg": plan["angle_deg"][i], "baseline_m": plan["baseline_m"][i],
                    "covisibility": plan["covisibility"][i], "split": plan["split"][i],
                })
                # The cameras go in as the frames' own JSON text: exact, and never parsed here.
                (k_src, pose_src), (k_tgt, pose_tgt) = cameras(src, i), cameras(tgt, i)
                record = b"".join((record[:-1], b',"K_src":', k_src, b',"K_tgt":', k_tgt, b',"src_cam2world":',
                                   pose_src, b',"tgt_cam2world":', pose_tgt, b"}"))
                yield key, members("src", src, i) + members("tgt", tgt, i) + [(RECORD, record)]

        def make_index(spans):
            columns = {"key": keys, **{c: plan[c] for c in ("pair_id", "split", "scene", "video")},
                       "src_t": src["t"], "tgt_t": tgt["t"], "src_key": src["key"], "tgt_key": tgt["key"],
                       **{c: plan[c] for c in ("angle_deg", "baseline_m", "covisibility")}, "shard": [rel] * len(keys)}
            names = {name.split(".")[0]: name for name in spans[0]} if spans else {}  # same fields in every sample
            for column in PAIR_COLUMNS:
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


# --- the whole command ------------------------------------------------------------------------

def shard(data_root: Path, out: Path, cfg: ShardConfig, executor: ExecutorConfig = ExecutorConfig(),
          progress: Progress | None = None) -> dict:
    """Shard the frame dataset at ``data_root`` into ``out`` (locked meanwhile: lock.DirectoryBusy
    if another run holds it), checking, measuring and writing on ``executor``; return the pair
    manifest. ``progress(step, done, total)`` per step."""
    data_root, out = Path(data_root), Path(out)
    source = load_manifest(data_root, kind="frames")
    index = FrameIndex.load(data_root, source)
    fields = _fields(cfg, index, data_root)
    check_window(index, cfg)  # bad arguments before the frame shards' check
    with output_lock(out, "nrc-data shard"):
        return _shard(data_root, out, cfg, source, index, fields, executor, progress or (lambda stage, done, total: None))


def _shard(data_root: Path, out: Path, cfg: ShardConfig, source: dict, index: FrameIndex, fields: list[str],
           executor: ExecutorConfig, report: Progress) -> dict:
    config = cfg.record(fields)
    store = ShardStore(out, "pairs")
    _claim(out, config, sha256_file(data_root / "manifest.json"))
    splits = split_scenes(sorted({int(s) for s in index.scene}), dict(cfg.split), cfg.seed)
    with open_executor(executor, out, inputs=[data_root]) as run:
        check_frame_shards(data_root, source, run, report)
        ordered = _load_or_make_plan(data_root, out, index, cfg, splits, run, report)
        store.remove_stale_temps(*splits)
        shards = write_shards(data_root, out, ordered, index, fields, run, report)

    entries, index_entry = store.write_index(shards, "pairs.parquet")
    split_col = ordered.column("split").to_numpy(zero_copy_only=False)
    counts = {"pairs": ordered.num_rows, **{name: int((split_col == name).sum()) for name in splits}}
    counts.update(_plan_counts(out))
    manifest = {
        "kind": "pairs", "schema_version": SCHEMA_VERSION,
        "source": {"manifest_sha256": sha256_file(data_root / "manifest.json"), "path": str(data_root)},
        "config": config, "splits": splits, "counts": counts, "index": index_entry, "shards": entries,
    }
    schemas.validate(manifest, "manifest", where=str(out / "manifest.json"))
    write_json_atomic(out / "manifest.json", manifest)
    return manifest


def _fields(cfg: ShardConfig, index: FrameIndex, data_root: Path) -> list[str]:
    available = {RGB.name: True, DEPTH.name: index.has_depth, INST.name: index.has_inst}
    if cfg.min_covisibility is not None and not index.has_depth:
        raise ValueError(f"--min-covisibility needs depth, and {data_root} has no depth maps")
    if cfg.fields is None:
        return [f for f in FIELDS if available[f]]
    for f in cfg.fields:
        if not available[f]:
            raise ValueError(f"--fields {f}: {data_root} has no {f} maps")
    return [f for f in FIELDS if f in cfg.fields]


def _claim(out: Path, config: dict, source_sha: str) -> None:
    """Tie ``out`` to this config and source (see run/claim.py); refuse one made otherwise. A
    claim with no plan yet (a run that failed early) is replaced, and its co-visibility caches
    with it."""
    def mismatch(have: dict) -> str:
        what = "another frame dataset" if have.get("source_manifest_sha256") != source_sha else "other arguments"
        return f"holds pairs made from {what}; use another --out or the same arguments"

    def foreign() -> str | None:
        return "holds a dataset this command did not make; use another --out" if (out / "manifest.json").exists() else None

    claim_output(out, out / "parts" / "config.json", {"config": config, "source_manifest_sha256": source_sha},
                 started=lambda: (out / "parts" / "plan.parquet").exists() or (out / "manifest.json").exists(),
                 foreign=foreign, mismatch=mismatch,
                 release=lambda: shutil.rmtree(out / "parts" / "covisibility", ignore_errors=True))


def _load_or_make_plan(data_root, out, index, cfg, splits, run: Executor, report) -> pa.Table:
    path = out / "parts" / "plan.parquet"
    if path.is_file():
        return pq.read_table(path)
    plan = plan_candidates(index, cfg)
    counts = {"candidates": len(plan["src"])}
    if cfg.max_angle is not None:
        plan = select(plan, plan["angle_deg"] <= cfg.max_angle)
    counts["after_angle_filter"] = len(plan["src"])
    if index.has_depth:
        plan["covisibility"] = measure(data_root, out, index, plan, run, report)
        if cfg.min_covisibility is not None:
            plan = select(plan, plan["covisibility"] >= cfg.min_covisibility)
    else:
        plan["covisibility"] = np.full(len(plan["src"]), np.nan)
    counts["after_covisibility_filter"] = len(plan["src"])
    if len(plan["src"]) == 0:
        raise ValueError(f"the filters leave no pairs ({_describe(counts)}); loosen --max-angle or --min-covisibility")
    table = order_pairs(plan, splits, cfg)
    table = table.replace_schema_metadata({"nrc_counts": json.dumps(counts)})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return pq.read_table(path)


def _plan_counts(out: Path) -> dict:
    meta = pq.read_schema(out / "parts" / "plan.parquet").metadata
    return json.loads(meta[b"nrc_counts"])


def _describe(counts: dict) -> str:
    return ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in counts.items())
