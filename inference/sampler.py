"""The sampler loop, in one place: flow-matching denoising of the conditioned model with a diffusers scheduler.

Composition at inference (paper, Sec. 3): z_task from a source clip (prompt, hand motion, object
trajectories), z_emb from a target end-effector image, the VACE context from the source clip with the
agent masked out; the adapter's decoupled cross-attention reads both. Classifier-free guidance, when
`guidance` > 1, contrasts the prompt with a negative prompt's features, as diffusers' WanVACEPipeline
does (the same condition tokens in both branches: guidance is on the text only).

Schedulers: "unipc" is diffusers' `UniPCMultistepScheduler` configured as the published Wan2.1 scheduler
(flow_prediction, use_flow_sigmas, flow_shift = `shift`; everything else its defaults), the one
WanVACEPipeline ships with; "euler" is `FlowMatchEulerDiscreteScheduler(shift=shift)`. The loop makes no
host sync per step: the step index starts at 0 (`set_begin_index`, instead of the scheduler finding the
first timestep with a `.nonzero()`), and both schedulers keep their sigmas on the host.

The defaults here are the validation sampler's (Euler at the training shift, no guidance); the inference
pipeline passes its own settings (inference/pipeline.py: WanVACEPipeline's).
"""

from __future__ import annotations

import hashlib

import torch
from diffusers import FlowMatchEulerDiscreteScheduler, UniPCMultistepScheduler

from model.conditioned import ConditionedVACE

SCHEDULERS = ("unipc", "euler")


def make_scheduler(name: str, *, shift: float):
    """A fresh scheduler (they keep per-run state) by name; ValueError naming the choices otherwise."""
    if name == "unipc":
        return UniPCMultistepScheduler(prediction_type="flow_prediction", use_flow_sigmas=True, flow_shift=shift)
    if name == "euler":
        return FlowMatchEulerDiscreteScheduler(num_train_timesteps=1000, shift=shift)
    raise ValueError(f"scheduler {name!r} is not one of {', '.join(SCHEDULERS)}")


def clip_seed(seed: int, key: str) -> int:
    """The noise seed of one clip: from the run's seed and the clip's key, so it does not depend on which rank,
    batch or position the clip gets."""
    return int.from_bytes(hashlib.sha256(f"{seed}:{key}".encode("utf-8")).digest()[:8], "little") >> 1


def clip_noise(shape_cthw: tuple[int, ...], seeds: list[int]) -> torch.Tensor:
    """Initial latents [B, C, T, H, W], clip i drawn from a CPU generator seeded with seeds[i] (float32), as
    WanVACEPipeline draws them with `generator=torch.Generator().manual_seed(seed)`: the same noise on any device."""
    return torch.stack([torch.randn(shape_cthw, generator=torch.Generator().manual_seed(s), dtype=torch.float32)
                        for s in seeds])


@torch.no_grad()
def sample_latents(
    model: ConditionedVACE,
    *,
    vace_context: torch.Tensor,
    text_features: torch.Tensor,
    z_task: torch.Tensor,
    z_emb: torch.Tensor,
    steps: int = 50,
    scheduler: str = "euler",
    shift: float = 5.0,
    vace_scale: float | None = None,
    guidance: float = 1.0,
    negative_text_features: torch.Tensor | None = None,
    seed: int = 0,
    noise: torch.Tensor | None = None,
    callback=None,
) -> torch.Tensor:
    """Latents [B, 16, T', H', W'] denoised in `steps` steps from `noise` (else from a generator on the
    context's device seeded with `seed`). `callback(i, timestep, latents)` after each step may return new
    latents (None keeps them)."""
    b, _, t, h, w = vace_context.shape
    device = vace_context.device
    sched = make_scheduler(scheduler, shift=shift)
    sched.set_timesteps(steps, device=device)
    sched.set_begin_index(0)
    if noise is None:
        g = torch.Generator(device=device).manual_seed(seed)
        latents = torch.randn((b, model.backbone.config.in_channels, t, h, w), generator=g, device=device)
    else:
        latents = noise.to(device=device, dtype=torch.float32)
    tokens = model.cond_tokens(z_task, z_emb).to(model.vace_patch_embedding.weight.dtype)  # the adapter's dtype
    if guidance > 1 and negative_text_features is None:
        raise ValueError("guidance > 1 needs negative_text_features (the negative prompt's)")
    if guidance > 1 and negative_text_features.shape[0] != b:
        negative_text_features = negative_text_features.expand(b, *negative_text_features.shape[1:])
    for i, timestep in enumerate(sched.timesteps):
        ts = timestep.expand(b)
        pred = model.denoise(latents=latents, timestep=ts, text_features=text_features, vace_context=vace_context,
                             cond_tokens=tokens, vace_scale=vace_scale).float()
        if guidance > 1:
            uncond = model.denoise(latents=latents, timestep=ts, text_features=negative_text_features,
                                   vace_context=vace_context, cond_tokens=tokens, vace_scale=vace_scale).float()
            pred = uncond + guidance * (pred - uncond)
        latents = sched.step(pred, timestep, latents, return_dict=False)[0]
        if callback is not None:
            changed = callback(i, timestep, latents)
            latents = latents if changed is None else changed
    return latents
