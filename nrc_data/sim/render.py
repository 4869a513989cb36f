"""A box ray caster: RGB, z-depth, instance ids and surface normals that agree exactly with K
and the pose.

Testing every pixel's ray against every box is too slow in numpy (~65 ms a frame at 128 px).
Each box is first projected into the image (clipped at the near plane) and only the rays in
its pixel rectangle are tested, all boxes at once: the candidate (pixel, box) pairs go through
one vectorised slab test and a per-pixel minimum over (depth, box) keys picks the nearest hit.
Rays have camera z = 1, so a hit's ray parameter is its z-depth. A hit's face is the box's
slab the ray entered last, so its normal is that axis, signed against the ray.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

from nrc_data.contract.fields import DEFAULT_FIELDS, DEPTH, INST, NORMAL, RGB
from nrc_data.geometry.camera import invert_pose, pixel_directions

from .materials import CHECKER, PLAIN, PLANKS, SPECKLE, STRIPES
from .scene import Scene, class_ids

NEAR = 1e-3
_DEPTH_QUANTUM = 1e-6  # metres per unit of the depth part of a z-buffer key
_BOX_BITS = 16
# Box corners in (lo, hi) selector form, and the 12 edges as corner index pairs.
_CORNERS = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], bool)
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1])
# For a face whose normal is along axis a, the two in-plane axes used as texture coordinates.
_FACE_AXES = np.array([[2, 1], [0, 2], [0, 1]])
RENDERED = (RGB.name, DEPTH.name, INST.name, NORMAL.name)  # the frame fields (the field table's names) a BoxRenderer makes


@dataclass
class Render:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 z-depth in metres, 0 where no surface
    instance: np.ndarray  # (H, W) uint16, 0 = void
    class_id: np.ndarray  # (H, W) uint16, 0 = void
    normal: np.ndarray | None = None  # (H, W, 3) float32 unit normals, camera frame, facing it; 0 where no surface

    def fields(self, names: Iterable[str]) -> dict[str, np.ndarray]:
        """Its frame fields ``names`` (of RENDERED, made by its renderer), by the field table's names."""
        made = {RGB.name: self.rgb, DEPTH.name: self.depth, INST.name: self.instance, NORMAL.name: self.normal}
        return {name: made[name] for name in names}


class BoxRenderer:
    """Renders one scene from any camera with intrinsics ``K`` at ``width`` x ``height``, making
    the frame fields ``fields`` (of RENDERED; by default collect's, the opt-in normals not)."""

    def __init__(self, scene: Scene, K: np.ndarray, width: int, height: int, fields: Iterable[str] = DEFAULT_FIELDS):
        if len(scene.lo) >= 1 << _BOX_BITS:
            raise ValueError(f"at most {1 << _BOX_BITS} boxes, scene has {len(scene.lo)}")
        self.fields = tuple(fields)
        if not set(self.fields) <= set(RENDERED):
            raise ValueError(f"renders {', '.join(RENDERED)}, not {', '.join(sorted(set(self.fields) - set(RENDERED)))}")
        self.scene, self.K, self.width, self.height = scene, np.asarray(K, float), width, height
        self.dirs_cam = pixel_directions(self.K, width, height).reshape(-1, 3).astype(np.float32)
        lo, hi = scene.lo, scene.hi
        self.corners = np.where(_CORNERS[None], hi[:, None, :], lo[:, None, :])  # (N, 8, 3)
        self.class_of_instance = class_ids(scene)

    def render(self, cam2world: np.ndarray) -> Render:
        H, W = self.height, self.width
        R = cam2world[:3, :3].astype(np.float32)
        origin = cam2world[:3, 3]
        dirs = self.dirs_cam @ R.T  # (HW, 3) world directions, camera z = 1
        dirs = np.where(np.abs(dirs) < 1e-12, np.float32(1e-12), dirs)
        inv = 1.0 / dirs
        lo_o = (self.scene.lo - origin).astype(np.float32)  # (N, 3) box bounds relative to the camera
        hi_o = (self.scene.hi - origin).astype(np.float32)

        box, pix = self._candidates(invert_pose(cam2world))
        t_min, t_max = _slab(lo_o[box], hi_o[box], inv[pix])
        t_near = np.maximum(np.maximum(t_min[:, 0], t_min[:, 1]), t_min[:, 2])
        t_far = np.minimum(np.minimum(t_max[:, 0], t_max[:, 1]), t_max[:, 2])
        hit = (t_near <= t_far) & (t_far > NEAR)
        t_hit = np.maximum(t_near[hit], NEAR)
        keys = (t_hit / _DEPTH_QUANTUM).astype(np.int64) << _BOX_BITS | box[hit]
        zbuf = np.full(H * W, np.iinfo(np.int64).max, np.int64)
        np.minimum.at(zbuf, pix[hit], keys)

        seen = zbuf != np.iinfo(np.int64).max
        winner = np.where(seen, zbuf & ((1 << _BOX_BITS) - 1), 0)
        t_min, _ = _slab(lo_o[winner], hi_o[winner], inv)  # exact depth and entry face per pixel
        t = np.maximum(np.maximum(t_min[:, 0], t_min[:, 1]), t_min[:, 2])
        axis = np.where(t_min[:, 0] == t, 0, np.where(t_min[:, 1] == t, 1, 2))
        sign = -np.sign(np.take_along_axis(dirs, axis[:, None], 1)[:, 0])  # the face's normal points at the camera
        t = np.where(seen, np.maximum(t, NEAR), 0.0).astype(np.float32)
        rgb = self._shade(winner, t, axis, sign, dirs, origin)
        rgb[~seen] = 0
        instance = np.where(seen, self.scene.box_instance[winner], 0).astype(np.uint16)
        normal = None
        if NORMAL.name in self.fields:
            # The world normal sign * e_axis in the camera's frame: R^T e_axis is row `axis` of R.
            normal = (sign[:, None] * cam2world[:3, :3][axis]).astype(np.float32)
            normal[~seen] = 0
            normal = normal.reshape(H, W, 3)
        return Render(
            rgb=rgb.reshape(H, W, 3),
            depth=t.reshape(H, W),
            instance=instance.reshape(H, W),
            class_id=self.class_of_instance[instance].reshape(H, W),
            normal=normal,
        )

    def _candidates(self, world2cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(box, pixel) index pairs for every pixel inside each box's projected rectangle."""
        u0, v0, u1, v1 = self._box_rects(world2cam)
        w, h = u1 - u0, v1 - v0
        keep = np.nonzero((w > 0) & (h > 0))[0]
        w, h, u0, v0 = w[keep], h[keep], u0[keep], v0[keep]
        counts = w * h
        box = np.repeat(keep, counts)
        local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        wr = np.repeat(w, counts)
        pix = (np.repeat(v0, counts) + local // wr) * self.width + np.repeat(u0, counts) + local % wr
        return box, pix

    def _box_rects(self, world2cam: np.ndarray):
        """Pixel rectangles [u0, u1) x [v0, v1) (N,) each covering a box's visible projection."""
        pc = self.corners @ world2cam[:3, :3].T + world2cam[:3, 3]  # (N, 8, 3) camera frame
        z = pc[..., 2]
        # Points that bound the part in front of the near plane: corners in front, and the
        # crossings of the near plane along edges with one end behind it.
        a, b = pc[:, _EDGES[:, 0]], pc[:, _EDGES[:, 1]]  # (N, 12, 3)
        za, zb = a[..., 2], b[..., 2]
        crosses = (za > NEAR) != (zb > NEAR)
        s = np.where(crosses, (NEAR - za) / np.where(crosses, zb - za, 1.0), 0.0)
        crossing = a + s[..., None] * (b - a)
        pts = np.concatenate([pc, crossing], axis=1)  # (N, 20, 3)
        valid = np.concatenate([z > NEAR, crosses], axis=1)
        zs = np.where(valid, np.maximum(pts[..., 2], NEAR), 1.0)
        u = self.K[0, 0] * pts[..., 0] / zs + self.K[0, 2]
        v = self.K[1, 1] * pts[..., 1] / zs + self.K[1, 2]
        inf = np.inf
        umin = np.where(valid, u, inf).min(1)
        umax = np.where(valid, u, -inf).max(1)
        vmin = np.where(valid, v, inf).min(1)
        vmax = np.where(valid, v, -inf).max(1)
        any_valid = valid.any(1)
        W, H = self.width, self.height
        u0 = np.clip(np.floor(np.where(any_valid, umin, W)), 0, W).astype(np.int64)
        u1 = np.clip(np.ceil(np.where(any_valid, umax, 0)), 0, W).astype(np.int64)
        v0 = np.clip(np.floor(np.where(any_valid, vmin, H)), 0, H).astype(np.int64)
        v1 = np.clip(np.ceil(np.where(any_valid, vmax, 0)), 0, H).astype(np.int64)
        return u0, v0, u1, v1

    def _shade(self, box, t, axis, sign, dirs, origin) -> np.ndarray:
        """(HW, 3) uint8 colour: procedural texture times ambient + two directional lights; the
        hit face's normal is ``sign`` (HW,) times world axis ``axis`` (HW,)."""
        scene = self.scene
        point = origin.astype(np.float32) + t[:, None] * dirs
        uv = np.take_along_axis(point, _FACE_AXES[axis], 1)  # (HW, 2) in-plane coordinates
        mat = scene.box_material[box]
        scale = scene.materials["scale"][mat]
        cell = np.floor(uv / scale[:, None]).astype(np.int64)
        pattern = scene.materials["pattern"][mat]
        mix = np.zeros(len(box), np.float32)
        mix = np.where(pattern == STRIPES, (cell[:, 0] & 1).astype(np.float32), mix)
        mix = np.where(pattern == CHECKER, ((cell[:, 0] + cell[:, 1]) & 1).astype(np.float32), mix)
        planks = np.floor(uv[:, 1] / (4 * scale)).astype(np.int64)
        mix = np.where(pattern == PLANKS, _hash01(cell[:, 0], planks), mix)
        mix = np.where(pattern == SPECKLE, _hash01(cell[:, 0], cell[:, 1]), mix)
        mix = np.where(pattern == PLAIN, 0.0, mix)[:, None]
        colour = scene.materials["base"][mat] * (1 - mix) + scene.materials["alt"][mat] * mix
        # n . L for an axis-aligned normal is the light's component on that axis, signed.
        ndl = sign[:, None] * scene.light_dirs[:, axis].T  # (HW, 2)
        ambient, key, fill = scene.light_weights
        light = ambient + key * np.maximum(ndl[:, 0], 0) + fill * np.maximum(ndl[:, 1], 0)
        return np.clip(colour * light[:, None] * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _slab(lo_o, hi_o, inv):
    """Per-axis entry and exit parameters (M, 3) of rays (inverse directions) through boxes
    given relative to the ray origin."""
    t1, t2 = lo_o * inv, hi_o * inv
    return np.minimum(t1, t2), np.maximum(t1, t2)


def _hash01(i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """A cheap integer hash of a grid cell, as float32 in [0, 1)."""
    h = (i * 73856093) ^ (j * 19349663)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h >> 8) & 0xFFFF).astype(np.float32) / 65536.0
