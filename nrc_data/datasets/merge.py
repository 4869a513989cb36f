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
from nrc_data.sources.collect import class_table
from nrc_data.sources.driver import SceneJob, write_scenes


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
        if g.get("backend") != "procedural":
            raise DatasetError(f"{store.root}: made by nrc-data ingest ({g.get('backend')}), not collect: merge combines "
                               "scene ranges of one collection; import the scenes together instead (one root holding "
                               "every scene's folder)")
        if generator is not None and g != generator:
            raise DatasetError(f"{store.root}: made with other arguments than {stores[0].root}; only ranges of one collection merge")
        generator = g
    owner: dict[int, FrameStore] = {}  # the source each scene is copied from
    for store in stores:
        for scene in store.completed_scenes():
            if scene in owner and not _same_shard(store, owner[scene], scene):
                raise DatasetError(f"{store.shard_path(scene)}: scene {scene} also in {owner[scene].root} with other bytes")
            owner.setdefault(scene, store)
    jobs = [SceneJob(scene, (str(store.root), scene)) for scene, store in sorted(owner.items())]
    return write_scenes(Path(out), "nrc-data merge", generator, _copy_scene, jobs, class_table())


def _same_shard(a: FrameStore, b: FrameStore, scene: int) -> bool:
    return a.read_part(scene)[1]["sha256"] == b.read_part(scene)[1]["sha256"]


def _copy_scene(root: str, source: str, scene: int) -> dict:
    """Copy a shard and its part, part first, each atomically; check the shard's sha256; return
    its entry."""
    src, dst = FrameStore(Path(source)), FrameStore(Path(root))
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
    return entry
