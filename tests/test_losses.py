"""Flow matching against diffusers' FlowMatchEulerDiscreteScheduler; SupCon by hand and by the reference loop."""

from __future__ import annotations

import math

import pytest
import torch
from diffusers import FlowMatchEulerDiscreteScheduler

from train import losses


def test_shift_matches_scheduler_training_sigmas():
    """A fresh scheduler holds the training grid t/1000, t = 1000..1, shifted by its `shift`."""
    sched = FlowMatchEulerDiscreteScheduler(num_train_timesteps=1000, shift=5.0)
    grid = torch.arange(1000, 0, -1, dtype=torch.float64) / 1000
    torch.testing.assert_close(losses.shift_sigmas(grid, shift=5.0).float(), sched.sigmas.float())
    torch.testing.assert_close(sched.timesteps.float(), sched.sigmas.float() * 1000)


def test_add_noise_matches_scheduler_scale_noise():
    sched = FlowMatchEulerDiscreteScheduler(num_train_timesteps=1000, shift=5.0)
    sched.set_timesteps(20)
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(1, 16, 3, 4, 4, generator=g)
    noise = torch.randn(x0.shape, generator=g)
    t = sched.timesteps[7:8]
    sigma = sched.sigmas[7:8]
    ours = losses.add_noise(x0, noise, sigma)
    torch.testing.assert_close(ours, sched.scale_noise(x0, t, noise))


def test_target_velocity_takes_scheduler_euler_step_to_clean_latents():
    """With the true velocity the scheduler's Euler update lands on (1 - s') x0 + s' noise at every step."""
    sched = FlowMatchEulerDiscreteScheduler(num_train_timesteps=1000, shift=5.0)
    sched.set_timesteps(10)
    g = torch.Generator().manual_seed(1)
    x0 = torch.randn(2, 16, 2, 4, 4, generator=g)
    noise = torch.randn(x0.shape, generator=g)
    v = losses.flow_matching_target(x0, noise)
    x = noise.clone()
    for i, t in enumerate(sched.timesteps):
        x = sched.step(v, t, x, return_dict=False)[0]
        expected = losses.add_noise(x0, noise, sched.sigmas[i + 1].expand(2))
        torch.testing.assert_close(x, expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(x, x0, rtol=1e-5, atol=1e-5)


def test_sample_sigmas_range_density_and_determinism():
    g = torch.Generator().manual_seed(0)
    s = losses.sample_sigmas(100_000, shift=5.0, generator=g)
    assert s.dtype == torch.float32 and (s > 0).all() and (s < 1).all()
    # Under the shift, P(sigma <= shift(0.5)) = 0.5.
    assert (s <= 5 * 0.5 / (1 + 4 * 0.5)).float().mean().item() == pytest.approx(0.5, abs=0.01)
    a = losses.sample_sigmas(8, generator=torch.Generator().manual_seed(3))
    b = losses.sample_sigmas(8, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    ln = losses.sample_sigmas(50_000, shift=1.0, density="logit_normal", generator=g)
    assert ln.median().item() == pytest.approx(0.5, abs=0.01)
    with pytest.raises(ValueError, match="density"):
        losses.sample_sigmas(2, density="beta")


def test_flow_matching_loss_is_float32_mse():
    pred = torch.ones(2, 3, dtype=torch.bfloat16)
    target = torch.zeros(2, 3)
    loss = losses.flow_matching_loss(pred, target)
    assert loss.dtype == torch.float32 and loss.item() == 1.0


def _reference_supcon(features, labels, temperature):
    """HobbitLong/SupContrast SupConLoss (contrast_mode 'all', one view), anchors without positives left out."""
    z = torch.nn.functional.normalize(features.double(), dim=1)
    n = len(labels)
    total, count = 0.0, 0
    for i in range(n):
        positives = [p for p in range(n) if p != i and labels[p] == labels[i]]
        if not positives:
            continue
        denom = sum(math.exp(float(z[i] @ z[a]) / temperature) for a in range(n) if a != i)
        total += -sum(float(z[i] @ z[p]) / temperature - math.log(denom) for p in positives) / len(positives)
        count += 1
    return total / count


def test_supcon_four_sample_hand_example():
    """Unit vectors at 0, 90, 180, 270 degrees; labels a, a, b, b; T = 1.

    Cosines from anchor 0: to 1 -> 0, to 2 -> -1, to 3 -> 0. Denominator e^0 + e^-1 + e^0 = 2 + 1/e.
    Anchor 0's positive is 1 (cos 0): l_0 = -log(1 / (2 + 1/e)) = log(2 + 1/e). By symmetry every
    anchor has the same loss (its positive is at 90 degrees, the opposite point is a negative).
    """
    f = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]) * 3.0  # scale is normalised away
    labels = torch.tensor([0, 0, 1, 1])
    expected = math.log(2 + math.exp(-1))
    assert losses.supcon_loss(f, labels, temperature=1.0).item() == pytest.approx(expected, rel=1e-6)
    # Relabel so that each point's positive is its opposite (cos -1): loss = log(2 + 1/e) + 1.
    labels = torch.tensor([0, 1, 0, 1])
    assert losses.supcon_loss(f, labels, temperature=1.0).item() == pytest.approx(expected + 1, rel=1e-6)


def test_supcon_matches_reference_loop_and_masks_lonely_anchors():
    g = torch.Generator().manual_seed(0)
    f = torch.randn(10, 5, generator=g)
    labels = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2, 2, 3])  # label 3 has no positive
    for t in (0.07, 0.1, 0.5):
        assert losses.supcon_loss(f, labels, temperature=t).item() == pytest.approx(
            _reference_supcon(f, labels.tolist(), t), rel=1e-5
        )


def test_supcon_gradients_pull_positives_together():
    f = torch.tensor([[1.0, 0.2], [0.2, 1.0], [-1.0, 0.1]], requires_grad=True)
    loss = losses.supcon_loss(f, torch.tensor([0, 0, 1]), temperature=0.1)
    loss.backward()
    stepped = (f - 0.01 * f.grad).detach()
    z = torch.nn.functional.normalize(stepped, dim=1)
    z0 = torch.nn.functional.normalize(f.detach(), dim=1)
    assert (z[0] @ z[1]) > (z0[0] @ z0[1])


def test_supcon_without_positives_is_differentiable_zero():
    f = torch.randn(3, 4, requires_grad=True)
    loss = losses.supcon_loss(f, torch.tensor([0, 1, 2]))
    assert loss.item() == 0.0
    loss.backward()
    assert torch.equal(f.grad, torch.zeros_like(f))
    with pytest.raises(ValueError, match="labels"):
        losses.supcon_loss(f, torch.tensor([0, 1]))


def test_supcon_large_logits_are_stable():
    f = torch.randn(6, 4)
    loss = losses.supcon_loss(f, torch.tensor([0, 0, 1, 1, 2, 2]), temperature=1e-3)
    assert torch.isfinite(loss)


def _reference_infonce(features, labels, temperature):
    """The paper's Eq. 2 as written: for each anchor and each choice of its positive z+, -log(e^s+ / (e^s+ +
    sum over the other classes' samples e^s-)), cosine similarity; averaged over the positives, then the anchors."""
    z = torch.nn.functional.normalize(features.double(), dim=1)
    n = len(labels)
    total, count = 0.0, 0
    for i in range(n):
        positives = [p for p in range(n) if p != i and labels[p] == labels[i]]
        if not positives:
            continue
        negatives = sum(math.exp(float(z[i] @ z[k]) / temperature) for k in range(n) if labels[k] != labels[i])
        total += sum(-math.log(math.exp(float(z[i] @ z[p]) / temperature)
                               / (math.exp(float(z[i] @ z[p]) / temperature) + negatives))
                     for p in positives) / len(positives)
        count += 1
    return total / count


def test_infonce_is_the_papers_equation_and_not_supcon():
    g = torch.Generator().manual_seed(1)
    f = torch.randn(10, 5, generator=g, requires_grad=True)
    labels = torch.tensor([0, 0, 0, 1, 1, 2, 2, 2, 2, 3])  # label 3 has no positive
    for t in (1.0, 0.1):
        got = losses.infonce_loss(f, labels, temperature=t)
        assert got.item() == pytest.approx(_reference_infonce(f.detach(), labels.tolist(), t), rel=1e-5)
        assert got.item() != pytest.approx(losses.supcon_loss(f, labels, temperature=t).item(), rel=1e-3)
    losses.infonce_loss(f, labels).backward()
    assert torch.isfinite(f.grad).all() and f.grad.abs().sum() > 0
    # One class only: no negatives, nothing to push apart: 0 (as -log(e^s / e^s)).
    assert losses.infonce_loss(f, torch.zeros(10, dtype=torch.long)).item() == pytest.approx(0.0, abs=1e-7)
    assert set(losses.CONTRASTS) == {"supcon", "infonce"}
