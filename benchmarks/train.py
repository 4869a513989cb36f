"""Training throughput and the paper's headline claim (render cost does not grow with the
number of objects): one JSON line.

- tiny (and, on a GPU, paper) preset: pairs/s and rays/s of full training steps (forward,
  backward, Adam) on batches of 128 px pairs;
- what_if_cost: the tiny step's time over the same step with a fixed codebook of as many codes
  (no what-if decode of the next code's points: what letting the size learn costs);
- guard_cost: the tiny step with train's check of its state (every weight and BatchNorm
  statistic against its bound, read with the loss) over the same step reading the loss alone
  (the two timed in turns, the fastest round of each);
- render_cost_ratio_30_vs_2_objects: NRC rendering the same rays from a source view of a
  30-object scene over a 2-object scene (codes are assigned per point: one decode per point);
- slot_baseline_ratio: the same ratio for a slot-composition renderer of the same decoder size
  that decodes every point once per slot, K = the number of objects (uORF, ObSuRF).

    python benchmarks/train.py [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import torch

from nrc_data.geometry.camera import intrinsics_from_fov, pixel_rays, pose_from_heading
from nrc_data.sim.materials import Material, material_arrays
from nrc_data.sim.render import BoxRenderer
from nrc_data.sim.scene import Scene
from nrc_model.configs import preset_model
from nrc_model.decoder import NeRFDecoder
from nrc_model.divergence import StateBounds
from nrc_model.model import NRC
from nrc_model.render import composite, stratified_samples

RES = 128


def box_room(n_objects: int, seed: int = 0) -> Scene:
    """A floor, four walls and ``n_objects`` boxes of random colours in front of the camera."""
    rng = np.random.default_rng(seed)
    boxes = [((-4, -0.1, -4), (4, 0, 6), 1), ((-4, 0, 6), (4, 3, 6.1), 2), ((-4.1, 0, -4), (-4, 3, 6), 3),
             ((4, 0, -4), (4.1, 3, 6), 4), ((-4, 3, -4), (4, 3.1, 6), 5)]
    for i in range(n_objects):
        x, z, s = rng.uniform(-3, 3), rng.uniform(1.5, 5.5), rng.uniform(0.2, 0.5)
        boxes.append(((x - s, 0, z - s), (x + s, rng.uniform(0.3, 1.5), z + s), 6 + i))
    mats = [Material(tuple(rng.uniform(0.2, 1, 3)), (0.5, 0.5, 0.5), 0, 1.0) for _ in boxes]
    return Scene(index=0, plan=None, lo=np.array([b[0] for b in boxes], float), hi=np.array([b[1] for b in boxes], float),
                 box_instance=np.array([b[2] for b in boxes], np.int32), box_material=np.arange(len(boxes), dtype=np.int32),
                 materials=material_arrays(mats), instance_class={b[2]: "Cabinet" for b in boxes},
                 light_dirs=np.array([[0.3, 0.9, 0.3], [-0.5, 0.3, -0.5]], np.float32),
                 light_weights=np.array([0.4, 0.5, 0.1], np.float32), occupancy=None, footprints=[])


def batch_for(scene: Scene, batch: int, rays: int, device) -> dict:
    K = intrinsics_from_fov(RES, RES, 90.0)
    pose = pose_from_heading([0, 1.5, 0], 0.0)
    image = BoxRenderer(scene, K, RES, RES).render(pose).rgb
    rng = np.random.default_rng(0)
    flat = rng.choice(RES * RES, rays, replace=False)
    v, u = np.divmod(flat, RES)
    o, d = pixel_rays(K, pose, u, v)
    t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32, device=device)
    rep = lambda x: x[None].repeat(batch, *[1] * x.dim())
    return {"src": rep(t(image.transpose(2, 0, 1) / 255.0)), "K_src": rep(t(K)), "src_cam2world": rep(t(pose)),
            "rays_o": rep(t(o)), "rays_d": rep(t(d)), "rays_rgb": rep(t(image[v, u] / 255.0))}


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, device, repeat: int) -> float:
    fn()
    sync(device)
    start = time.perf_counter()
    for _ in range(repeat):
        fn()
    sync(device)
    return (time.perf_counter() - start) / repeat


def train_throughput(preset: str, device, steps: int, fixed_size: bool = False) -> dict:
    cfg = preset_model(preset)
    if fixed_size:  # the codes the learned size starts with, fixed: the step without the what-if
        k = NRC(cfg).codebook.active_codes()
        cfg = dataclasses.replace(cfg, codebook=dataclasses.replace(cfg.codebook, learned_size=False, fixed_codes=k))
    torch.manual_seed(0)
    model = NRC(cfg).to(device)
    opt = torch.optim.Adam(model.param_groups(1e-4), lr=1e-4)
    batch = batch_for(box_room(8), 4, 128, device)

    def step():
        out = model(batch)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()

    seconds = timed(step, device, steps)
    return {"pairs_per_s": round(4 / seconds, 2), "rays_per_s": round(4 * 128 / seconds, 1), "step_s": round(seconds, 4)}


def guard_cost(device, rounds: int = 5, steps: int = 3) -> float:
    """The tiny step with ``StateBounds``' check read with the loss, over the step reading the
    loss alone: timed in turns, the ratio of each's fastest round (the least disturbed by a
    machine whose load drifts)."""
    torch.manual_seed(0)
    model = NRC(preset_model("tiny")).to(device)
    opt = torch.optim.Adam(model.param_groups(1e-4), lr=1e-4)
    bounds = StateBounds(model)
    batch = batch_for(box_room(8), 4, 128, device)

    def step(guarded: bool):
        loss = model(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        loss = loss.detach()
        if guarded:
            torch.stack([loss, bounds.unfit(bounds.largest()).float()]).tolist()
        else:
            loss.item()

    plain, guarded = [], []
    for _ in range(rounds):
        plain.append(timed(lambda: step(False), device, steps))
        guarded.append(timed(lambda: step(True), device, steps))
    return round(min(guarded) / min(plain), 3)


class SlotRenderer(torch.nn.Module):
    """Slot composition: every point decoded once per slot latent, densities summed, colours
    density-weighted: the cost grows with the slots."""

    def __init__(self, decoder: NeRFDecoder, dim: int):
        super().__init__()
        self.decoder, self.dim = decoder, dim

    def forward(self, slots, points, dirs):
        K = slots.shape[0]
        rgb, sigma = self.decoder(slots[:, None, :].expand(K, points.shape[0], self.dim),
                                  points[None].expand(K, *points.shape), dirs[None].expand(K, *dirs.shape))
        total = sigma.sum(0)
        return (sigma[..., None] * rgb).sum(0) / total.clamp_min(1e-8)[..., None], total


def render_cost(device, repeat: int) -> dict:
    cfg = preset_model("paper")
    cfg.render.fine = 0
    model = NRC(cfg).to(device).eval()
    rays, samples = 256, 64

    @torch.no_grad()
    def nrc(batch):
        features = model.encode(batch["src"])
        model.render_rays(features, batch, batch["rays_o"], batch["rays_d"])

    batches = {n: batch_for(box_room(n, seed=n), 1, rays, device) for n in (2, 30)}
    nrc_s = {n: timed(lambda b=b: nrc(b), device, repeat) for n, b in batches.items()}

    slot = SlotRenderer(model.decoder, cfg.encoder.out_channels).to(device).eval()
    b = batches[2]
    t = stratified_samples(0.4, 5.5, samples, (1, rays), device, jitter=False)
    points = (b["rays_o"][:, :, None] + t[..., None] * b["rays_d"][:, :, None]).reshape(-1, 3)
    dirs = b["rays_d"][:, :, None].expand(1, rays, samples, 3).reshape(-1, 3)

    @torch.no_grad()
    def slots(k):
        rgb, sigma = slot(torch.randn(k, cfg.encoder.out_channels, device=device), points, dirs)
        composite(rgb.reshape(1, rays, samples, 3), sigma.reshape(1, rays, samples), t, 5.5)

    slot_s = {k: timed(lambda k=k: slots(k), device, repeat) for k in (2, 30)}
    return {"render_cost_ratio_30_vs_2_objects": round(nrc_s[30] / nrc_s[2], 3),
            "slot_baseline_ratio": round(slot_s[30] / slot_s[2], 2),
            "nrc_render_s": round(nrc_s[2], 4), "slot_render_s_2_30": [round(slot_s[2], 4), round(slot_s[30], 4)],
            "render_rays": rays, "render_samples": samples}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = ap.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)
    result = {"benchmark": "train", "device": str(device), "threads": torch.get_num_threads(),
              "tiny": train_throughput("tiny", device, 10)}
    fixed = train_throughput("tiny", device, 10, fixed_size=True)
    result["what_if_cost"] = round(fixed["pairs_per_s"] / result["tiny"]["pairs_per_s"], 3)
    result["guard_cost"] = guard_cost(device)
    if device.type == "cuda":
        result["paper"] = train_throughput("paper", device, 10)
    else:
        result["paper_on_cpu"] = train_throughput("paper", device, 2)
    result.update(render_cost(device, repeat=3))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
