"""NRC: the parts wired together. Encode the source view, then for target rays: sample points,
project them into the source, assign codes to the features there, perturb them into instance
codes, decode (rgb, sigma) and composite."""

from __future__ import annotations

import torch
from torch import nn

from nrc_model.codebook import CodebookAssigner, straight_through_what_if
from nrc_model.configs import ModelConfig
from nrc_model.decoder import NeRFDecoder
from nrc_model.encoder import SpatialEncoder
from nrc_model.projection import sample_source_features
from nrc_model.render import composite, importance_samples, stratified_samples
from nrc_model.variation import VariationModule


def frozen(module: nn.Module, *args):
    """``module(*args)`` with its parameters held fixed: gradients reach the inputs only."""
    params = {name: p.detach() for name, p in module.named_parameters()}
    return torch.func.functional_call(module, params, args)


class NRC(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.encoder.out_channels
        self.encoder = SpatialEncoder(cfg.encoder)
        self.codebook = CodebookAssigner(d, cfg.codebook)
        self.variation = VariationModule(d, cfg.variation)
        self.decoder = NeRFDecoder(d, cfg.decoder)

    def param_groups(self, lr: float) -> list[dict]:
        """Adam parameter groups: everything at ``lr``, the codebook's score s at its own rate
        when ``codebook.score_lr`` is set."""
        score_lr = self.cfg.codebook.score_lr
        if score_lr is None:
            return [{"params": list(self.parameters()), "lr": lr}]
        rest = [p for name, p in self.named_parameters() if name != "codebook.score"]
        return [{"params": rest, "lr": lr}, {"params": [self.codebook.score], "lr": score_lr}]

    def encode(self, src: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) source images -> (B, D, H/2, W/2) feature map f."""
        return self.encoder(src)

    def encode_fixed(self, src: torch.Tensor) -> torch.Tensor:
        """``encode`` with no graph through the encoder (no gradient computed for its weights),
        but tied to each of its weights by a zero term, so that each still receives a gradient
        (of zeros): DDP, without find_unused_parameters, waits for one from every parameter."""
        with torch.no_grad():
            f = self.encoder(src)
        return f + sum(p.reshape(-1)[0] for p in self.encoder.parameters()) * 0.0

    def field(self, features, K_src, src_cam2world, image_size, points, dirs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(rgb (B, N, 3), sigma (B, N), code index (B, N)) at world points (B, N, 3) seen along
        unit directions (B, N, 3). Points behind the source camera or outside its image take
        the border features, or are empty space with ``render.outside = "empty"``. In training,
        the points nearest the next code also carry its what-if (see ``_with_extra_code``)."""
        f, points_src, valid = sample_source_features(features, points, K_src, src_cam2world, image_size)
        code, index, assign = self.codebook(f)
        instance = self.variation(code, f)
        dirs_src = torch.einsum("bij,bnj->bni", src_cam2world[:, :3, :3].transpose(1, 2), dirs)
        rgb, sigma = self.decoder(instance, points_src, dirs_src)
        what_if = self.codebook.extra_code(f, assign.shape[-1]) if self.training else None
        if what_if is not None:
            rgb, sigma = self._with_extra_code(what_if, f, points_src, dirs_src, rgb, sigma)
        if self.cfg.render.outside == "empty":
            sigma = sigma * valid
        return rgb, sigma, index

    def _with_extra_code(self, what_if, f, points_src, dirs_src, rgb, sigma) -> tuple[torch.Tensor, torch.Tensor]:
        """The straight-through what-if that lets the codebook's size learn. The points whose
        features are nearest the code next in line (gate 0 forward) are decoded with it too;
        their outputs become out + g (out_extra - out) + (out_extra - sg(out_extra)), the same
        values forward. Backward, s receives through the gate g the first-order change of the
        loss were those points to take the extra code, so it rises when that code would render
        them better than their own (against the penalty on s), and the extra code learns, in
        the shadow, from the gradient those points would give it."""
        mask, extra, gate = what_if
        where = mask.nonzero(as_tuple=True)  # one host sync
        if not len(where[0]):
            return rgb, sigma
        f_e = f[where].detach()  # (M, D): the what-if teaches the extra code only
        inst_e = frozen(self.variation, extra.expand_as(f_e)[None], f_e[None])[0]
        rgb_e, sigma_e = frozen(self.decoder, inst_e, points_src[where], dirs_src[where])
        rgb, sigma = rgb.clone(), sigma.clone()
        rgb[where] = straight_through_what_if(rgb[where], rgb_e, gate)
        sigma[where] = straight_through_what_if(sigma[where], sigma_e, gate)
        return rgb, sigma

    def render_rays(self, features, batch: dict, rays_o, rays_d) -> dict[str, torch.Tensor]:
        """Render rays (B, R, 3) of the target: coarse (and fine) rgb (B, R, 3) and depth (B, R)."""
        rc = self.cfg.render
        B, R, _ = rays_o.shape
        H, W = batch["src"].shape[-2:]
        t = stratified_samples(rc.near, rc.far, rc.coarse, (B, R), rays_o.device, jitter=self.training)
        out = {}
        passes = [("coarse", t)]
        for name, t in passes:
            S = t.shape[-1]
            points = rays_o[:, :, None, :] + t[..., None] * rays_d[:, :, None, :]  # (B, R, S, 3)
            dirs = rays_d[:, :, None, :].expand(B, R, S, 3)
            rgb, sigma, _ = self.field(features, batch["K_src"], batch["src_cam2world"], (W, H),
                                           points.reshape(B, R * S, 3), dirs.reshape(B, R * S, 3))
            result = composite(rgb.reshape(B, R, S, 3), sigma.reshape(B, R, S), t, rc.far)
            out[f"{name}_rgb"], out[f"{name}_depth"] = result["rgb"], result["depth"]
            if name == "coarse" and rc.fine > 0:
                fine_t = importance_samples(t, result["weights"].detach(), rc.far, rc.fine, jitter=self.training)
                passes.append(("fine", torch.sort(torch.cat([t, fine_t], -1), -1).values))
        return out

    def forward(self, batch: dict, encoder_fixed: bool = False) -> dict[str, torch.Tensor]:
        """The training objective on a batch with rays (rays_o, rays_d, rays_rgb (B, R, 3)):
        L2 photometric loss of the coarse (and fine) renders plus the codebook's score term.
        ``encoder_fixed``: the encoder's weights learn nothing from it (``encode_fixed``)."""
        features = self.encode_fixed(batch["src"]) if encoder_fixed else self.encode(batch["src"])
        out = self.render_rays(features, batch, batch["rays_o"], batch["rays_d"])
        target = batch["rays_rgb"]
        mse = {name: ((out[f"{name}_rgb"] - target) ** 2).mean() for name in ("coarse", "fine") if f"{name}_rgb" in out}
        final = mse.get("fine", mse["coarse"])
        out["loss"] = sum(mse.values()) + self.codebook.penalty()
        out["mse"] = final.detach()
        out["psnr"] = -10.0 * torch.log10(final.detach().clamp_min(1e-10))
        return out

