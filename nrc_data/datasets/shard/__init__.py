"""``nrc-data shard``: turn a frame dataset into posed frame-pair shards.

Every frame shard is first checked against the source manifest's sha256 (a job per shard; sha256
runs at ~450 MB/s per core here): a damaged frame must never become pairs, where a JPEG's damage would
be invisible behind the pair shard's own, fresh sha256. Then four steps, each resumable:

1. plan: every frame_step-th frame of each video; pairs drawn per sliding window with the seed
   (pairing window), or each frame's nearest views in its scene (pairing nearest); the angle
   and baseline filters (index rows only, no image is read);
2. measure: co-visibility of each candidate from its target's depth, on a grid at real
   resolutions (jobs of pairs of one scene, each cached in PAIRS/parts/covisibility/), then
   the co-visibility filter (and, nearest, each target's first sources of those kept);
3. order: scenes split by the seed, the pairs of each split permuted by the seed and cut into
   shards, so that every shard mixes many scenes and videos; the plan is saved;
4. write: one job per shard reads the frames it needs by offset and copies their encoded
   bytes, never decoding them; then PAIRS/pairs.parquet and PAIRS/manifest.json.

The check's jobs and those of steps 2 and 4 run on an executor (nrc_data.run.executor: this process, local workers or
a Ray cluster); the bytes written do not depend on which. The steps' modules: ``plan`` (1 and 3), ``measure`` (2),
``write`` (4), ``command`` (the check and the whole command), over ``index.FrameIndex``.
"""

from .command import shard
from .config import ShardConfig

__all__ = ["ShardConfig", "shard"]
