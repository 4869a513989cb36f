"""nrc_model/codebook.py: assignment, gates and code seeding against closed forms; and the size
learning (issue 14): it grows on data that needs more codes, shrinks under a large penalty, and
the codes it switches on take features. The size task is one where the number of codes is what
matters: features in 16 tight clusters, each cluster its own colour, decoded from the assigned
code alone by a small MLP, with the extra code's what-if as NRC does it."""

import pytest
import torch

from nrc_model.codebook import CodebookAssigner, straight_through_what_if
from nrc_model.configs import CodebookConfig
from nrc_model.model import frozen


def codebook(**kw):
    torch.manual_seed(0)
    return CodebookAssigner(16, CodebookConfig(max_codes=32, **kw))


def test_assignment_is_exactly_one_hot_and_picks_the_nearest_active_code():
    cb = codebook(lam=10.0, init_score=10.0)
    f = torch.randn(50, 16)
    chosen, index, assign = cb(f)
    k = cb.active_codes()
    assert k == 9  # s = 10 > i^2 / 10 for i = 1..9
    assert assign.shape == (50, k) and torch.equal(assign.sum(-1), torch.ones(50))
    assert set(assign.unique().tolist()) <= {0.0, 1.0}
    nearest = torch.cdist(f, cb.codes[:k]).argmin(-1)
    assert torch.equal(index, nearest) and torch.equal(chosen, cb.codes[nearest])
    assert torch.equal(cb.nearest(f), nearest)


def test_gradients_reach_codes_features_and_the_score():
    cb = codebook()
    f = torch.randn(40, 16, requires_grad=True)
    chosen, _, _ = cb(f)
    (chosen.pow(2).sum() + cb.penalty()).backward()
    assert f.grad.abs().sum() > 0
    assert cb.codes.grad[: cb.active_codes()].abs().sum() > 0
    assert cb.score.grad is not None and cb.score.grad != 0


@pytest.mark.parametrize("score,expected", [(-3.0, 1), (0.2, 1), (2.5, 4), (10.0, 9), (1000.0, 32)])
def test_active_codes_follow_the_score(score, expected):
    cb = codebook(lam=10.0, init_score=score)
    assert cb.active_codes() == expected == max(1, sum(1 for i in range(1, 33) if score > i * i / 10.0))
    cb(torch.randn(5, 16))  # never fails for lack of codes: code 1 is always on


def test_new_codes_are_drawn_once_as_the_extra_code_and_alike_on_every_rank():
    a, b = codebook(init_score=2.5, seed_from="normal"), codebook(init_score=2.5, seed_from="normal")
    torch.manual_seed(123)  # another rank's seed: the drawn codes must not depend on it
    b.codes.data.normal_()
    a(torch.randn(3, 16)), b(torch.randn(3, 16))
    kept = a.active_codes() + 1
    assert torch.equal(a.codes[:kept], b.codes[:kept]) and int(a.drawn) == kept
    before = a.codes[:kept].clone()
    with torch.no_grad():
        a.score.fill_(10.0)
    a(torch.randn(3, 16))
    assert a.active_codes() > kept and torch.equal(a.codes[:kept], before)  # earlier codes keep their values


def test_active_codes_follow_every_change_of_s_without_rereading_it():
    cb = codebook(init_score=2.5)
    assert cb.active_codes() == cb.codes_on(2.5)
    opt = torch.optim.SGD([cb.score], lr=1.0)
    cb.score.grad = torch.tensor(-5.0)  # s: 2.5 -> 7.5
    opt.step()
    assert cb.active_codes() == cb.codes_on(7.5) > cb.codes_on(2.5)
    cb.know_score(7.5)  # what the training loop read: taken as is
    assert cb.active_codes() == cb.codes_on(7.5)
    cb.load_state_dict({**cb.state_dict(), "score": torch.tensor(2.5)})
    assert cb.active_codes() == cb.codes_on(2.5)


def test_codes_seeded_from_features_are_features_far_from_the_codes_there():
    cb = codebook(init_score=2.5)  # 4 on, 5 drawn
    far = torch.full((1, 16), 50.0)
    features = torch.cat([torch.randn(200, 16), far])
    cb(features)
    drawn = cb.codes[: int(cb.drawn)]
    assert all(any(torch.equal(code, f) for f in features) for code in drawn)  # each one of the features
    assert any(torch.equal(code, far[0]) for code in drawn)  # k-means++ finds the outlier


def test_an_idle_code_is_reseeded_among_the_features():
    cb = codebook(init_score=2.5, reseed_after=10)
    features = torch.randn(64, 16)
    cb(features)
    cb.codes.data[1] = 1000.0  # no feature will ever take it
    for _ in range(20):
        cb(features)
    assert any(torch.equal(cb.codes[1], f) for f in features) and int(cb.idle[1]) < 10


def test_a_reloaded_codebook_reseeds_at_the_passes_the_uninterrupted_one_does():
    # Issue 28: the pass counter lived on the host only, so a resumed run re-seeded idle codes
    # at other passes than the run never stopped.
    features = torch.randn(64, 16)
    whole = codebook(init_score=2.5, reseed_after=3)
    cut = codebook(init_score=2.5, reseed_after=3)
    for cb in (whole, cut):
        cb.codes.data[1] = 1000.0  # idle from the start
    for _ in range(7):
        whole(features), cut(features)
    resumed = codebook(init_score=2.5, reseed_after=3)
    resumed.load_state_dict(cut.state_dict())
    assert int(resumed.passes) == 7
    for _ in range(3):  # pass 10 looks for idle codes: in both, or in neither
        whole(features), resumed(features)
    assert torch.equal(whole.codes, resumed.codes) and torch.equal(whole.idle, resumed.idle)
    older = {k: v for k, v in cut.state_dict().items() if k != "passes"}  # a checkpoint of older code
    again = codebook(init_score=2.5, reseed_after=3)
    again.load_state_dict(older)
    assert int(again.passes) == 0


def test_the_penalty_lowers_the_score_and_a_fixed_codebook_has_no_score():
    cb = codebook(score_weight=1.0)
    opt = torch.optim.SGD([cb.score], lr=1.0)
    cb.penalty().backward()
    opt.step()
    assert float(cb.score.detach()) == pytest.approx(9.0)
    fixed = codebook(learned_size=False, fixed_codes=5)
    _, _, assign = fixed(torch.randn(10, 16))
    assert assign.shape[-1] == 5 and fixed.active_codes() == 5 and float(fixed.penalty()) == 0


# --- the size learns ---------------------------------------------------------------------------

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
