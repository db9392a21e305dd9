"""Training objectives (docs/architecture.md, "Objective"): flow matching and SupCon (the CLUB bound is model/club.py).

Pure functions of tensors; no module state. Everything reduces to a float32 scalar.

Flow matching follows Wan / diffusers' `FlowMatchEulerDiscreteScheduler` so that the frozen
pretrained weights keep their meaning: sigma in (0, 1), x_sigma = (1 - sigma) x0 + sigma noise,
timestep = 1000 sigma, velocity target = noise - x0. (The paper's t = 1 - sigma, v = x1 - x0 is
the same loss.)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# Sigmas are kept in [_SIGMA_EPS, 1 - _SIGMA_EPS]: sigma = 0 or 1 would be a clean or pure-noise
# input the scheduler never feeds the model. 1 - 1e-6 is still representable in float32.
_SIGMA_EPS = 1e-6


def shift_sigmas(sigmas: torch.Tensor, *, shift: float) -> torch.Tensor:
    """Wan / SD3 timestep shift, sigma' = shift * sigma / (1 + (shift - 1) * sigma).

    The formula `FlowMatchEulerDiscreteScheduler` applies to its sigmas when
    `use_dynamic_shifting` is off; shift > 1 moves mass towards high noise (Wan uses 5.0 at 480p).
    """
    return shift * sigmas / (1 + (shift - 1) * sigmas)


def sample_sigmas(
    batch_size: int,
    *,
    shift: float = 5.0,
    density: str = "uniform",
    logit_mean: float = 0.0,
    logit_std: float = 1.0,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Draw training sigmas, float32 [batch_size], strictly inside (0, 1).

    u ~ U(0, 1) ("uniform") or u = sigmoid(N(logit_mean, logit_std^2)) ("logit_normal", SD3's
    density, as in diffusers' `compute_density_for_timestep_sampling`), then `shift_sigmas`.
    Continuous, not snapped to the scheduler's 1000-step grid.
    """
    if device is None and generator is not None:
        device = generator.device
    if density == "uniform":
        u = torch.rand(batch_size, generator=generator, device=device, dtype=torch.float64)
    elif density == "logit_normal":
        z = torch.randn(batch_size, generator=generator, device=device, dtype=torch.float64)
        u = torch.sigmoid(z * logit_std + logit_mean)
    else:
        raise ValueError(f"density must be 'uniform' or 'logit_normal', got {density!r}")
    # float64 until the clamp, so that the bound survives the cast to float32.
    sigmas = shift_sigmas(u, shift=shift).clamp(_SIGMA_EPS, 1 - _SIGMA_EPS)
    return sigmas.to(torch.float32)


def _per_sample(sigmas: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return sigmas.reshape(-1, *([1] * (like.ndim - 1)))


def add_noise(latents: torch.Tensor, noise: torch.Tensor, sigmas: torch.Tensor) -> torch.Tensor:
    """x_sigma = (1 - sigma) * latents + sigma * noise, one sigma per sample ([B, C, T, H, W]).

    Same as the scheduler's `scale_noise`. Mixed in float32 (sigmas are float32; bf16 would
    round 1 - sigma), returned in the latents' dtype for the model.
    """
    s = _per_sample(sigmas.float(), latents)
    return ((1 - s) * latents + s * noise).to(latents.dtype)


def flow_matching_target(latents: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """Velocity d x_sigma / d sigma = noise - latents (what Wan's transformer predicts)."""
    return noise - latents


def flow_matching_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over every element, in float32 whatever the model's dtype."""
    return F.mse_loss(pred.float(), target.float())


def _cosine_logits(features: torch.Tensor, labels, temperature: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(labels [N], cosine similarities of the L2-normalised features over the temperature [N, N]) in float32."""
    labels = torch.as_tensor(labels, device=features.device).reshape(-1)
    n = features.shape[0]
    if labels.shape[0] != n:
        raise ValueError(f"{n} features but {labels.shape[0]} labels")
    # Under bf16 autocast the matmul would round cosines by ~4e-3, i.e. ~4e-2 in logits at T = 0.1.
    with torch.autocast(device_type=features.device.type, enabled=False):
        z = F.normalize(features.float(), dim=1)
        return labels, z @ z.T / temperature


def supcon_loss(features: torch.Tensor, labels: torch.Tensor, *, temperature: float = 0.1) -> torch.Tensor:
    """Supervised contrastive loss, SupCon's L_out (Khosla et al. 2020), on [N, D] features.

    For anchor i with positives P(i) = {p != i : labels[p] == labels[i]}:
        l_i = -1/|P(i)| sum_{p in P(i)} log( exp(s_ip / T) / sum_{a != i} exp(s_ia / T) )
    with s the cosine similarity of L2-normalised features. The loss is the mean of l_i over
    anchors with |P(i)| > 0 (HobbitLong's code counts the others as 0 in the mean; we leave them
    out). If no anchor has a positive the result is a zero that still depends on `features`.
    Features gathered from several ranks are just a bigger N. The log-sum-exp subtracts the row
    max internally, which is the reference's stabilisation.
    """
    labels, logits = _cosine_logits(features, labels, temperature)
    n = len(labels)
    self_mask = torch.eye(n, dtype=torch.bool, device=features.device)
    log_prob = logits - torch.logsumexp(logits.masked_fill(self_mask, float("-inf")), dim=1, keepdim=True)
    positives = (labels[:, None] == labels[None, :]) & ~self_mask
    num_pos = positives.sum(dim=1)
    has_pos = num_pos > 0
    # Masked sums instead of `if has_pos.any()` and `[has_pos]`: on a GPU each would make the host wait for the
    # device (a value read back, a data-dependent shape) in the middle of the step.
    mean_log_prob_pos = torch.where(positives, log_prob, 0.0).sum(dim=1) / num_pos.clamp(min=1)
    return -(mean_log_prob_pos * has_pos).sum() / has_pos.sum().clamp(min=1)


def infonce_loss(features: torch.Tensor, labels: torch.Tensor, *, temperature: float = 1.0) -> torch.Tensor:
    """The paper's Eq. 2 on [N, D] features: InfoNCE with one positive and the other classes as negatives.

    For anchor i, a positive p (labels[p] == labels[i], p != i) and negatives N(i) = {k : labels[k] != labels[i]}:
        l_ip = -log( exp(s_ip / T) / (exp(s_ip / T) + sum_{k in N(i)} exp(s_ik / T)) )
    with s the cosine similarity (the paper: T = 1, no temperature). Eq. 2 takes the expectation over the choice of
    positive: here every positive in turn, averaged per anchor; the loss is the mean over anchors with a positive
    (as `supcon_loss`). Unlike SupCon, the other positives are not in the denominator."""
    labels, logits = _cosine_logits(features, labels, temperature)
    n = len(labels)
    same = labels[:, None] == labels[None, :]
    positives = same & ~torch.eye(n, dtype=torch.bool, device=features.device)
    negatives = torch.logsumexp(logits.masked_fill(same, float("-inf")), dim=1, keepdim=True)  # -inf: none
    per_pair = F.softplus(negatives - logits)  # -log(e^s / (e^s + sum_k e^s_k)); 0 without negatives
    num_pos = positives.sum(dim=1)
    has_pos = num_pos > 0
    per_anchor = torch.where(positives, per_pair, 0.0).sum(dim=1) / num_pos.clamp(min=1)
    return (per_anchor * has_pos).sum() / has_pos.sum().clamp(min=1)


CONTRASTS = {"supcon": supcon_loss, "infonce": infonce_loss}


@torch.no_grad()
def contrastive_top1(features: torch.Tensor, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """InfoNCE top-1 accuracy as (hits, anchors): an anchor counts when it has a positive in the batch (as in
    `supcon_loss`), and hits when its most similar other sample (cosine) shares its label. Summed over
    micro-batches and divided when logged, so a batch without positives adds nothing instead of a NaN."""
    labels = torch.as_tensor(labels, device=features.device).reshape(-1)
    n = features.shape[0]
    with torch.autocast(device_type=features.device.type, enabled=False):
        z = F.normalize(features.float(), dim=1)
        sims = z @ z.T
    self_mask = torch.eye(n, dtype=torch.bool, device=features.device)
    nearest = sims.masked_fill(self_mask, float("-inf")).argmax(dim=1)
    has_pos = ((labels[:, None] == labels[None, :]) & ~self_mask).any(dim=1)
    hits = (labels[nearest] == labels) & has_pos
    return hits.sum().float(), has_pos.sum().float()
