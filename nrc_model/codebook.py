"""The codebook: features assigned to their nearest categorical code, codes added as a
learnable score grows (the paper's "Assigning + Learning Codes" and "Adding Categorical Codes").

Forward: code i (1-based) is on when T(sigmoid(s - i^2 / lambda), 1/2) = 1, i.e. s > i^2 /
lambda; each feature takes the argmax of softmax(-||l_i - f||) over the k codes on, exactly
one-hot. Backward: the softmax stands in for the argmax (straight-through), so gradients reach
the codes and the features.

How s learns. The paper keeps one code more than the k on, gated off in the forward pass, for
the straight-through estimator to move s. As the paper states it, nothing tells s that this
code would help: off in the forward pass it is never trained, and the gradient through its
gate only says whether its untrained value would (measured: s drifts with the penalty, and on
a task that needs 16 codes from 4 the size never grows; tests/nrc_model/test_codebook.py). So the
extra code is given a what-if (``extra_code``, used by ``NRC.field``): the points whose
features are nearer to it than to any code that is on are decoded with it too, its gate takes
the first-order change of the loss were they to switch to it, and it learns in the shadow from
the gradient those points would give it. s then rises when the next code would render its
points better, against the penalty on s; the gates of the codes already on carry no gradient
(they would only pull s back whenever a code has just switched on).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from nrc_model.configs import CodebookConfig


def straight_through_what_if(out: torch.Tensor, out_extra: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
    """``out`` (..., C) in the forward pass. Backward: ``gate`` (0 forward) receives the
    first-order change of the loss were ``out`` replaced by ``out_extra`` (what the points
    would give with the extra code), <dL/d out, out_extra - out>; ``out_extra`` receives
    dL/d out, the gradient it would get were it the output (how the extra code learns while
    off). The extra terms are exactly zero forward."""
    return out + gate * (out_extra - out.detach()) + (out_extra - out_extra.detach())


class CodebookAssigner(nn.Module):
    def __init__(self, dim: int, cfg: CodebookConfig):
        super().__init__()
        self.cfg = cfg
        self.codes = nn.Parameter(torch.randn(cfg.max_codes, dim))  # drawn again as each code joins
        self.score = nn.Parameter(torch.tensor(float(cfg.init_score)), requires_grad=cfg.learned_size)
        self.register_buffer("drawn", torch.tensor(0, dtype=torch.long))  # codes drawn fresh so far
        self.register_buffer("draws", torch.tensor(0, dtype=torch.long))  # draws of any kind: seeds each
        self.register_buffer("idle", torch.zeros(cfg.max_codes, dtype=torch.long))  # passes since last taken
        # Training passes so far: idle codes are looked for every 10th. A buffer, so that a resumed
        # run looks at the passes the uninterrupted one would have.
        self.register_buffer("passes", torch.tensor(0, dtype=torch.long))
        self._drawn = 0  # ``drawn`` on the host, so that a pass need not read it from the device
        self._passes = 0  # ``passes`` on the host
        self._known = (-1, 0)  # (s's version counter, k): k as last read from s on the host

    def gate(self, i: int, k: int) -> torch.Tensor:
        """() The gate T(sigmoid(s - (i + 1)^2 / lambda), 1/2) of code i (0-based) when k
        codes are on: 1 or 0 forward, the sigmoid's gradient backward (the straight-through
        estimator), through which s learns."""
        sig = torch.sigmoid(self.score - (i + 1) ** 2 / self.cfg.lam)
        return float(i < k) + (sig - sig.detach())

    def active_codes(self) -> int:
        """k: the codes on now. Read from s on the device only when s has changed since the
        last read (or since ``know_score``): a pass on a GPU then needs no host sync for k."""
        if self._known[0] != self.score._version:
            self.know_score(float(self.score.detach()))
        return self._known[1]

    def know_score(self, score: float) -> None:
        """Tell the codebook the value of s just read on the host (the training loop reads
        it with the loss once a step), so that the next passes take k from it."""
        self._known = (self.score._version, self.codes_on(score))

    def codes_on(self, score: float) -> int:
        """The codes on at score s (host arithmetic; the gates' forward pass): code 1 always,
        code i when sigmoid(s - i^2 / lambda) > 1/2, i.e. s > i^2 / lambda."""
        if not self.cfg.learned_size:
            return self.cfg.fixed_codes
        return max(1, sum(1 for i in range(1, self.cfg.max_codes + 1) if score > i * i / self.cfg.lam))

    @torch.no_grad()
    def _seed(self, i: int, others: torch.Tensor, features: torch.Tensor) -> None:
        """Give code ``i`` a fresh value: N(0, 1), or (``seed_from = "features"``) one of the
        ``features`` (N, D) drawn with probability proportional to its squared distance to the
        nearest of ``others`` (M, D) (k-means++ seeding). The generator is seeded by the count
        of draws, and under DDP rank 0's value is sent to every rank, so all ranks agree."""
        g = torch.Generator().manual_seed(0x5EED + int(self.draws))
        self.draws += 1
        if self.cfg.seed_from == "normal":
            value = torch.randn(self.codes.shape[1], generator=g).to(self.codes)
        else:
            x = features.detach().float().cpu()
            weight = torch.cdist(x, others.float().cpu()).min(-1).values.square() if len(others) else torch.ones(len(x))
            if not weight.sum() > 0:  # every feature sits on a code: any will do
                weight = torch.ones(len(x))
            value = x[torch.multinomial(weight, 1, generator=g)[0]].to(self.codes)
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.broadcast(value, 0)
        self.codes[i] = value
        self.idle[i] = 0

    def _maintain(self, k: int, kept: int, features: torch.Tensor) -> None:
        """Before a training pass: draw the codes joining the kept set (each as it first joins,
        as the extra code that lets s grow, so it is fresh when it switches on), and re-seed
        active codes idle for ``reseed_after`` passes."""
        for i in range(self._drawn, kept):
            self._seed(i, self.codes[:i].detach(), features)
        if kept > self._drawn:
            self._drawn = kept
            self.drawn.fill_(kept)
        self._passes += 1
        self.passes.fill_(self._passes)
        if self.cfg.reseed_after and self._passes % 10 == 0:  # a host sync: not every pass
            for i in torch.nonzero(self.idle[:k] >= self.cfg.reseed_after).flatten().tolist():
                others = torch.cat([self.codes[:i], self.codes[i + 1:k]]).detach()
                self._seed(i, others, features)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """features (..., D) -> assigned codes (..., D), code index (...,) and the one-hot
        assignment (..., k) over the k codes that are on."""
        k = self.active_codes()
        flat = features.reshape(-1, features.shape[-1])
        if self.training:
            self._maintain(k, min(k + 1, self.cfg.max_codes) if self.cfg.learned_size else k, flat)
        codes = self.codes[:k]
        dist = torch.cdist(flat, codes)  # (N, k) L2 distances
        soft = torch.softmax(-dist, dim=-1)
        index = dist.detach().argmin(-1)
        assign = F.one_hot(index, k).to(soft.dtype) + (soft - soft.detach())  # one-hot forward, softmax backward
        chosen = assign @ codes
        if self.training:
            self.idle[:k] += 1
            taken = torch.zeros(k, dtype=torch.bool, device=index.device).index_fill_(0, index, True)
            self.idle[:k].masked_fill_(taken, 0)  # masks, not boolean indexing: no host sync
        shape = features.shape[:-1]
        return chosen.reshape(*shape, -1), index.reshape(shape), assign.reshape(*shape, k)

    def extra_code(self, features: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """The code next in line after the ``k`` codes on, for the what-if that lets s learn
        (see ``NRC.field``): a mask (...,) of the features nearer to it than to any code that
        is on (those it would take), the code (D,) and its gate () (0 forward, sigmoid gradient
        backward). None when the size is fixed or every code is on."""
        if not self.cfg.learned_size or k >= self.cfg.max_codes:
            return None
        extra = self.codes[k]
        x = features.detach()
        nearest = torch.cdist(x.reshape(-1, x.shape[-1]), self.codes[:k + 1].detach()).argmin(-1)
        return (nearest == k).reshape(x.shape[:-1]), extra, self.gate(k, k)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # Checkpoints made before re-seeding existed: every draw was a new code, none idle; and
        # before the passes were kept, each resume counted them from 0.
        if prefix + "drawn" in state_dict:
            state_dict.setdefault(prefix + "draws", state_dict[prefix + "drawn"].clone())
            state_dict.setdefault(prefix + "idle", torch.zeros_like(self.idle))
            state_dict.setdefault(prefix + "passes", torch.zeros_like(self.passes))  # counted from 0 on each resume
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self._drawn, self._passes = int(self.drawn), int(self.passes)

    def nearest(self, features: torch.Tensor) -> torch.Tensor:
        """(..., D) -> (...,) index of the nearest code that is on (segmentation, inference)."""
        k = self.active_codes()
        flat = features.reshape(-1, features.shape[-1])
        return torch.cdist(flat, self.codes[:k]).argmin(-1).reshape(features.shape[:-1])

    def penalty(self) -> torch.Tensor:
        """The loss term on s (encourages few codes)."""
        return self.cfg.score_weight * self.score if self.cfg.learned_size else self.score.new_zeros(())
