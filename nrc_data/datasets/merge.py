"""``nrc-data merge``: combine frame datasets collected apart (disjoint ``--scene-range``s).

Shards and their parts are copied (each shard's sha256 checked on the way), then the index and
manifest are derived as collect derives them, so merging ranges gives the same bytes as one
run over their union.
"""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

from nrc_data.contract.writer import FrameStore
from nrc_data.run.errors import DatasetError
from nrc_data.run.fileio import atomic_path
from nrc_data.run.lock import output_lock
from nrc_data.sources.collect import class_table


def merge(sources: list[Path], out: Path) -> dict:
    """Merge collected frame datasets into ``out`` (new, or a dataset of the same generator)."""
    if not sources:
        raise DatasetError("merge needs at least one source dataset")
    stores = [FrameStore(Path(s)) for s in sources]
    generator = None
    for store in stores:
        g = store.read_generator()
        if g is None:
            raise DatasetError(f"{store.root}: not a collected frame dataset (no {store.generator_path.relative_to(store.root)})")
        if generator is not None and g != generator:
            raise DatasetError(f"{store.root}: made with other arguments than {stores[0].root}; only ranges of one collection merge")
        generator = g
    with output_lock(Path(out), "nrc-data merge"):
        return _merge_into(FrameStore(Path(out)), stores, generator)


def _merge_into(target: FrameStore, stores: list[FrameStore], generator: dict) -> dict:
    target.claim(generator)
    owner: dict[int, Path] = {scene: target.root for scene in target.completed_scenes()}
    for store in stores:
        for scene in store.completed_scenes():
            if scene in owner:
                if owner[scene] == target.root or _same_shard(store, FrameStore(owner[scene]), scene):
                    continue
                raise DatasetError(f"{store.shard_path(scene)}: scene {scene} also in {owner[scene]} with other bytes")
            _copy_scene(store, target, scene)
            owner[scene] = store.root
    return target.finalize(class_table())


def _same_shard(a: FrameStore, b: FrameStore, scene: int) -> bool:
    return a.read_part(scene)[1]["sha256"] == b.read_part(scene)[1]["sha256"]


def _copy_scene(src: FrameStore, dst: FrameStore, scene: int) -> None:
    """Copy a shard and its part, part first, each atomically; check the shard's sha256."""
    _, entry = src.read_part(scene)
    with atomic_path(dst.part_path(scene)) as tmp:
        shutil.copyfile(src.part_path(scene), tmp)
    digest = hashlib.sha256()
    with atomic_path(dst.shard_path(scene)) as tmp:
        with open(src.shard_path(scene), "rb") as fin, open(tmp, "wb") as fout:
            while block := fin.read(1 << 20):
                digest.update(block)
                fout.write(block)
        if digest.hexdigest() != entry["sha256"]:
            raise DatasetError(f"{src.shard_path(scene)}: sha256 differs from its part's record (corrupt shard)")
