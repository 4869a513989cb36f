"""The codebook's size learns (issue 14): it grows on data that needs more codes, shrinks under
a large penalty, and the codes it switches on take features. A small task where the number of
codes is what matters: features in 16 tight clusters, each cluster its own colour, decoded
from the assigned code alone by a small MLP, with the extra code's what-if as NRC does it."""

import pytest
import torch

from nrc_model.codebook import CodebookAssigner, straight_through_what_if
from nrc_model.configs import CodebookConfig
from nrc_model.model import frozen

CLUSTERS, DIM = 16, 8


def task(seed=0):
    g = torch.Generator().manual_seed(seed)
    centres, colours = 3 * torch.randn(CLUSTERS, DIM, generator=g), torch.rand(CLUSTERS, 3, generator=g)

    def batch(n=256):
        c = torch.randint(0, CLUSTERS, (n,), generator=g)
        return centres[c] + 0.1 * torch.randn(n, DIM, generator=g), colours[c]

    return batch


def train(steps: int, init_score: float, score_weight: float, switched_on: list | None = None, what_if=True):
    torch.manual_seed(0)
    batch = task()
    cb = CodebookAssigner(DIM, CodebookConfig(max_codes=32, init_score=init_score, score_weight=score_weight,
                                              seed_from="features", score_lr=0.05))
    head = torch.nn.Sequential(torch.nn.Linear(DIM, 32), torch.nn.ReLU(), torch.nn.Linear(32, 3))
    opt = torch.optim.Adam([{"params": [cb.codes, *head.parameters()], "lr": 1e-2},
                            {"params": [cb.score], "lr": cb.cfg.score_lr}])
    for step in range(steps):
        f, colour = batch()
        chosen, _, _ = cb(f)
        out = head(chosen)
        mask, extra, gate = cb.extra_code(f, cb.active_codes())
        if what_if and mask.any():  # as NRC.field: the points nearest the next code, decoded with it too
            out = out.clone()
            out[mask] = straight_through_what_if(out[mask], frozen(head, extra.expand(int(mask.sum()), DIM)), gate)
        loss = (out - colour).square().mean() + cb.penalty()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if switched_on is not None:
            switched_on.append(cb.active_codes())
    return cb, batch


def test_the_size_grows_on_data_that_needs_more_codes():
    cb, _ = train(1500, init_score=1.7, score_weight=0.0)  # 4 codes for 16 colours
    assert cb.active_codes() >= 10


def test_without_the_what_if_the_size_does_not_grow():
    """The paper's gate alone: the extra code is off in the forward pass and untrained, so no
    gradient tells s that one more code would help (why NRC adds the what-if)."""
    cb, _ = train(1500, init_score=1.7, score_weight=0.0, what_if=False)
    assert cb.active_codes() == 4


def test_a_large_penalty_shrinks_the_size():
    cb, _ = train(300, init_score=10.0, score_weight=1.0)
    assert cb.active_codes() <= 3


def test_codes_switched_on_take_features():
    history = []
    cb, batch = train(1500, init_score=1.7, score_weight=0.0, switched_on=history)
    first = history[0]
    cb.eval()
    _, index, _ = cb(batch(4096)[0])
    taken = torch.bincount(index, minlength=cb.active_codes())
    assert cb.active_codes() > first and (taken[first:] > 0).all()


def test_the_what_if_changes_no_value_and_reaches_only_the_gate_and_the_extra_code():
    torch.manual_seed(0)
    head = torch.nn.Linear(DIM, 3)
    x, extra = torch.randn(5, DIM), torch.randn(DIM, requires_grad=True)
    gate = torch.zeros((), requires_grad=True)
    out = head(x)
    mixed = straight_through_what_if(out, frozen(head, extra.expand(5, DIM)), gate)
    assert torch.equal(mixed, out)
    target = torch.rand(5, 3)
    (mixed - target).square().sum().backward()
    grad_out = 2 * (out - target).detach()
    with torch.no_grad():
        expected_gate = (grad_out * (head(extra)[None] - out)).sum()  # <dL/d out, out_extra - out>
        torch.testing.assert_close(extra.grad, grad_out.sum(0) @ head.weight)  # as if it were the output
        torch.testing.assert_close(head.weight.grad, grad_out.T @ x)  # from out alone: the what-if is frozen
    assert float(gate.grad) == pytest.approx(float(expected_gate), rel=1e-5)
