"""Sampling with the trained parts: flow-matching Euler over diffusers' FlowMatchEulerDiscreteScheduler.

Composition at inference (paper, Sec. 3): z_task from a source clip (prompt, hand motion, object
trajectories), z_emb from a target end-effector image, the VACE context from the source clip with the
agent masked out; the adapter's decoupled cross-attention reads both. Classifier-free guidance, when
`guidance` > 1, contrasts the prompt with empty-prompt features (Wan's recipe).
"""

from __future__ import annotations

import torch
from diffusers import FlowMatchEulerDiscreteScheduler

from model.conditioned import ConditionedVACE


@torch.no_grad()
def sample_latents(
    model: ConditionedVACE,
    *,
    vace_context: torch.Tensor,
    text_features: torch.Tensor,
    z_task: torch.Tensor,
    z_emb: torch.Tensor,
    steps: int = 50,
    shift: float = 5.0,
    vace_scale: float | None = None,
    guidance: float = 1.0,
    negative_text_features: torch.Tensor | None = None,
    seed: int = 0,
) -> torch.Tensor:
    """Latents [B, 16, T', H', W'] denoised from seeded noise in `steps` Euler steps."""
    b, _, t, h, w = vace_context.shape
    device = vace_context.device
    scheduler = FlowMatchEulerDiscreteScheduler(num_train_timesteps=1000, shift=shift)
    scheduler.set_timesteps(steps, device=device)
    g = torch.Generator(device=device).manual_seed(seed)
    latents = torch.randn((b, model.backbone.config.in_channels, t, h, w), generator=g, device=device)
    tokens = model.cond_tokens(z_task, z_emb)
    if guidance > 1 and negative_text_features is None:
        raise ValueError("guidance > 1 needs negative_text_features (the empty prompt's)")
    for timestep in scheduler.timesteps:
        ts = timestep.expand(b).to(device)
        pred = model.denoise(latents=latents, timestep=ts, text_features=text_features, vace_context=vace_context,
                             cond_tokens=tokens, vace_scale=vace_scale)
        if guidance > 1:
            uncond = model.denoise(latents=latents, timestep=ts, text_features=negative_text_features,
                                   vace_context=vace_context, cond_tokens=tokens, vace_scale=vace_scale)
            pred = uncond + guidance * (pred - uncond)
        latents = scheduler.step(pred.float(), timestep, latents, return_dict=False)[0]
    return latents
