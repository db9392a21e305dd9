"""CLUB: the bound's arithmetic, the estimator's gradient isolation, known-MI Gaussians (on raw
embeddings, the reference's form), and what standardisation changes: a bound that rescaling cannot
lower, and an estimator that learns from embeddings whose spread is small against their mean."""

import math

import pytest
import torch

from model.club import CLUBEstimator
from model.club import club_bound, club_learning_loss


def _naive_club_bound(mu, logvar, y):
    """The reference's O(N^2 D) form (Linear95/CLUB `CLUB.forward`), materialising [N, N, D]."""
    pos = -((mu - y) ** 2) / 2 / logvar.exp()
    diffs = (y[None, :, :] - mu[:, None, :]) ** 2  # [i, j, d] = (y_j - mu_i)^2
    neg = -diffs.mean(dim=1) / 2 / logvar.exp()
    return (pos.sum(dim=1) - neg.sum(dim=1)).mean()


def _correlated(n, d, rho, generator):
    x = torch.randn(n, d, generator=generator)
    eps = torch.randn(n, d, generator=generator)
    return x, rho * x + math.sqrt(1 - rho**2) * eps


def _true_mi(d, rho):
    return -d / 2 * math.log(1 - rho**2)


def _exact_q_club(d, rho):
    """All-pairs CLUB with the exact conditional q(y | x) = N(rho x, 1 - rho^2) per dimension.

    pos: E[(y - rho x)^2] = 1 - rho^2 for a true pair, so E[pos] = -1/2 per dimension.
    neg: for independent x', y (each N(0, 1)), E[(y - rho x')^2] = 1 + rho^2, so
         E[neg] = -(1 + rho^2) / (2 (1 - rho^2)).
    pos - neg = (1 + rho^2 - (1 - rho^2)) / (2 (1 - rho^2)) = rho^2 / (1 - rho^2) per dimension,
    i.e. d rho^2 / (1 - rho^2) in all, which is >= the true MI -d/2 log(1 - rho^2) (CLUB is an
    upper bound; for small rho both are ~ d rho^2 times 1 and 1/2, so the gap is ~ d rho^2 / 2).
    The mean over j includes j = i, which scales the expectation by (1 - 1/N).
    """
    return d * rho**2 / (1 - rho**2)


def test_club_bound_matches_naive_all_pairs():
    g = torch.Generator().manual_seed(0)
    mu, y = torch.randn(37, 5, generator=g) + 0.5, torch.randn(37, 5, generator=g)
    logvar = torch.rand(37, 5, generator=g) * 2 - 1
    mu, logvar, y = (t.requires_grad_() for t in (mu, logvar, y))
    ours = club_bound(mu, logvar, y)
    naive = _naive_club_bound(mu, logvar, y)
    torch.testing.assert_close(ours, naive)
    grads = torch.autograd.grad(ours, (mu, logvar, y))
    naive_grads = torch.autograd.grad(naive, (mu, logvar, y))
    for a, b in zip(grads, naive_grads):
        torch.testing.assert_close(a, b)


def test_club_bound_far_from_origin_is_stable():
    """Embeddings with a large common offset: the variance form has no E[y^2] - E[y]^2 cancellation."""
    g = torch.Generator().manual_seed(1)
    mu, y = torch.randn(64, 8, generator=g), torch.randn(64, 8, generator=g)
    logvar = torch.zeros(64, 8)
    reference = _naive_club_bound(mu.double(), logvar.double(), y.double())
    shifted = club_bound(mu + 1e3, logvar, y + 1e3)
    torch.testing.assert_close(shifted, reference.float(), rtol=1e-3, atol=1e-3)


def test_club_bound_with_exact_conditional_matches_closed_form():
    d, rho, n = 4, 0.6, 200_000
    x, y = _correlated(n, d, rho, torch.Generator().manual_seed(2))
    bound = club_bound(rho * x, torch.full_like(x, math.log(1 - rho**2)), y).item()
    assert bound == pytest.approx(_exact_q_club(d, rho) * (1 - 1 / n), rel=0.02)


def test_club_learning_loss_is_gaussian_nll_without_constant():
    g = torch.Generator().manual_seed(3)
    mu, y = torch.randn(16, 6, generator=g), torch.randn(16, 6, generator=g)
    logvar = torch.rand(16, 6, generator=g) * 2 - 1
    nll = -torch.distributions.Normal(mu, (logvar / 2).exp()).log_prob(y).sum(dim=1).mean()
    dropped = 6 / 2 * math.log(2 * math.pi)
    torch.testing.assert_close(club_learning_loss(mu, logvar, y), nll - dropped)


def test_estimator_shapes_and_logvar_range():
    est = CLUBEstimator(x_dim=3, y_dim=5, hidden_dim=16)
    mu, logvar = est(torch.randn(7, 3) * 100)
    assert mu.shape == logvar.shape == (7, 5)
    assert logvar.abs().max() <= 1
    linears = [m for m in est.mu if isinstance(m, torch.nn.Linear)]
    assert len(linears) == 3
    assert isinstance(est.logvar[-1], torch.nn.Tanh)


@pytest.mark.parametrize("standardize", [True, False])
def test_bound_grads_reach_inputs_not_estimator(standardize):
    torch.manual_seed(0)
    est = CLUBEstimator(x_dim=4, y_dim=3, hidden_dim=16, standardize=standardize)
    x = torch.randn(10, 4, requires_grad=True)
    y = torch.randn(10, 3, requires_grad=True)
    bound = est.bound(x, y)
    with torch.no_grad():
        xs, ys = est.inputs(x, y)
        torch.testing.assert_close(bound, club_bound(*est(xs), ys))
    bound.backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert y.grad is not None and y.grad.abs().sum() > 0
    assert all(p.grad is None for p in est.parameters())


@pytest.mark.parametrize("standardize", [True, False])
def test_bound_leaves_estimator_grads_from_learning_loss_untouched(standardize):
    torch.manual_seed(0)
    est = CLUBEstimator(x_dim=4, y_dim=3, hidden_dim=16, standardize=standardize)
    x = torch.randn(10, 4, requires_grad=True)
    y = torch.randn(10, 3, requires_grad=True)
    est.learning_loss(x, y).backward()
    assert x.grad is None and y.grad is None  # the learning loss never reaches the encoders
    before = [p.grad.clone() for p in est.parameters()]
    est.bound(x, y).backward()
    for p, g in zip(est.parameters(), before):
        torch.testing.assert_close(p.grad, g, rtol=0, atol=0)


def _fit(est, sample, *, steps=300, batch=256):
    """Adam (lr 1e-3) on the learning loss, a fresh batch from `sample(n)` each step."""
    opt = torch.optim.Adam(est.parameters(), lr=1e-3)
    for _ in range(steps):
        loss = est.learning_loss(*sample(batch))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return est


def _trained_bound(*, rho, d=4, steps=300, batch=256, seed=0):
    """Fit q on raw embeddings (the reference's form) on fresh batches, then evaluate the bound on 8192 fresh pairs."""
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(1000 + seed)
    est = _fit(CLUBEstimator(x_dim=d, y_dim=d, standardize=False), lambda n: _correlated(n, d, rho, g),
               steps=steps, batch=batch)
    x, y = _correlated(8192, d, rho, g)
    with torch.no_grad():
        return est.bound(x, y).item()


# Tolerances, from 10 seeds of this exact recipe (spread of the trained bound around d rho^2/(1-rho^2)):
# rho 0.6: 2.11..2.30 against 2.25 -> 10 % relative; rho 0.1: 0.034..0.044 against 0.040 -> 0.015 absolute.
@pytest.mark.parametrize("rho, rel, abs_", [(0.6, 0.10, 0.0), (0.1, 0.0, 0.015)])
def test_trained_club_upper_bounds_mi_and_matches_closed_form(rho, rel, abs_):
    d = 4
    bound = _trained_bound(rho=rho, d=d)
    assert bound >= _true_mi(d, rho) - 0.02
    assert bound == pytest.approx(_exact_q_club(d, rho), rel=rel, abs=abs_)
    if rho == 0.1:
        # Small correlation: true MI 0.020, closed-form CLUB 0.040; the gap (~ d rho^2 / 2) is small
        # in absolute terms, and the trained bound stays within 0.035 of the true MI.
        assert bound == pytest.approx(_true_mi(d, rho), abs=0.035)


def test_trained_club_near_zero_for_independent_variables():
    # For independent x, y the expected bound is 0 for any q; 10 seeds gave |bound| <= 0.002.
    assert abs(_trained_bound(rho=0.0)) < 0.01


def _embodiment_like(n, generator, *, spread=0.01, d=16, classes=3):
    """Like z_task and z_emb early in training: three classes; x carries its class in a spread of
    `spread` around a shared mean of norm ~4 (plus as much noise); y is the class's direction plus noise."""
    torch.manual_seed(0)  # the same class directions and mean for every call
    mean, x_dirs, y_dirs = torch.randn(1, d), torch.randn(classes, d), torch.randn(classes, d)
    label = torch.randint(classes, (n,), generator=generator)
    x = mean + spread * (x_dirs[label] + torch.randn(n, d, generator=generator))
    y = y_dirs[label] + 0.3 * torch.randn(n, d, generator=generator)
    return x, y


def test_standardised_estimator_finds_the_class_in_a_small_spread():
    # z_task's spread across clips starts near 0.01 of its mean (measured on the synthetic benchmark);
    # standardised, the estimator reads the class from it like from any other x.
    g = torch.Generator().manual_seed(0)
    est = _fit(CLUBEstimator(x_dim=16, y_dim=16), lambda n: _embodiment_like(n, g))
    with torch.no_grad():
        x, y = _embodiment_like(4096, g)
        assert est.bound(x, y).item() > 1.0
        torch.testing.assert_close(est.bound(x, y), est.bound(100 * (x - x.mean(0)), y), rtol=1e-4, atol=1e-4)


def test_standardised_bound_cannot_be_lowered_by_rescaling():
    # The raw bound falls with the scale of z_emb (the encoders lowered it that way,
    # results/archive/club-paper-form-cpu2-2026-12-14.md); the standardised one does not change under an affine map of
    # z_task or a rescaling of z_emb.
    g = torch.Generator().manual_seed(0)
    x, y = _embodiment_like(2048, g, spread=1.0)
    for standardize in (True, False):
        est = _fit(CLUBEstimator(x_dim=16, y_dim=16, standardize=standardize),
                   lambda n: _embodiment_like(n, g, spread=1.0))
        scale = torch.tensor(1.0, requires_grad=True)
        bound = est.bound(x, scale * y)
        bound.backward()
        with torch.no_grad():
            moved, shrunk = est.bound(3.0 * x - 7.0, 0.1 * y).item(), est.bound(x, 0.1 * y).item()
        if standardize:
            assert bound.item() > 1.0
            assert moved == pytest.approx(bound.item(), rel=1e-4)
            assert abs(scale.grad.item()) < 1e-3 * bound.item()
        else:
            assert scale.grad.item() > 0.5 * bound.item()  # d bound / d scale: shrinking z_emb lowers it
            assert shrunk < 0.3 * bound.item()
