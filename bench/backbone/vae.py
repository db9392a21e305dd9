"""The backbone's VAE stages: `AutoencoderKLWan` trained on the synthetic world's clips.

`vae-crops`, `vae-frames`, `vae-clips`, `vae-agent`: the VAE on 32x32 crops and then whole single frames of the
training clips (cheap: the spatial layers), then on whole clips (the causal temporal layers), then on clips with
the agent's pixels weighted `1 + vae_agent_weight` (the agent is what the edit redraws): MSE of the reconstruction
from the posterior's mode (what every encoder here uses) + `kl_weight` x KL. Then `vae-decoder`: the decoder alone
on the same weighted clips, the encoder frozen, so the latents stay what `vae-agent` made them. Last, the latents'
per-channel mean and std are measured on the training clips and written into the VAE's config, as diffusers'
WanVACEPipeline normalises with them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from diffusers import AutoencoderKLWan

from bench.backbone.clips import Data, generator, pixels
from bench.backbone.stage import Stage

# The settings the VAE's stages consume (their key; bench/backbone/__main__.py).
SETTINGS = ("seed", "clips", "frames", "size", "crop", "vae_crop_steps", "vae_frame_steps", "vae_clip_steps",
            "vae_agent_steps", "vae_agent_weight", "vae_decoder_steps", "vae_batch_crops", "vae_batch_frames",
            "vae_batch_clips", "vae_lr", "kl_weight")


def decode_for_training(vae: AutoencoderKLWan, z: torch.Tensor) -> torch.Tensor:
    """AutoencoderKLWan's decode without its final clamp to [-1, 1] (a clamped output gives a pixel past the range
    no gradient), frame by frame with the causal cache, as `_decode` does."""
    vae.clear_cache()
    x = vae.post_quant_conv(z)
    out = []
    for i in range(z.shape[2]):
        vae._conv_idx = [0]
        out.append(vae.decoder(x[:, :, i:i + 1], feat_cache=vae._feat_map, feat_idx=vae._conv_idx, first_chunk=i == 0))
    vae.clear_cache()
    return torch.cat(out, 2)


def vae_loss(vae: AutoencoderKLWan, x: torch.Tensor, kl_weight: float, weight: torch.Tensor | None = None, *,
             encoder: bool = True) -> torch.Tensor:
    """MSE of the reconstruction from the posterior's mode + kl_weight x KL; `weight` [N, 1, F, H, W] weighs the
    pixels (normalised to a mean of 1). With `encoder=False` the encoder is a fixed function (no gradient, no KL
    term): the decoder alone learns."""
    with torch.set_grad_enabled(encoder and torch.is_grad_enabled()):
        posterior = vae.encode(x).latent_dist
    rec = decode_for_training(vae, posterior.mode())
    err = (rec - x).square()
    mse = err.mean() if weight is None else (weight * err).mean() / weight.mean()
    return mse + kl_weight * posterior.kl().mean() if encoder else mse


@torch.no_grad()
def latent_statistics(vae: AutoencoderKLWan, video: torch.Tensor, batch: int = 16) -> tuple[list[float], list[float]]:
    """Per-channel mean and std of the posterior modes of clips [N, 3, F, H, W]."""
    latents = torch.cat([vae.encode(video[i:i + batch]).latent_dist.mode() for i in range(0, len(video), batch)])
    flat = latents.transpose(0, 1).reshape(latents.shape[1], -1).double()
    return flat.mean(1).tolist(), flat.std(1).clamp(min=1e-4).tolist()


def train_vae(s: dict, data: Data, *, config: dict, key: str, work: Path, save_every: int,
              progress: bool = True) -> tuple[AutoencoderKLWan, dict[str, list[float]]]:
    """The VAE of `config` (AutoencoderKLWan's arguments) trained through the five stages on `data` with the
    settings `s`; each stage resumable under `key` (a stopped run goes on where it stopped). Returns the VAE, its
    latents' statistics in its config, and each stage's losses."""
    frames_u8 = data.video.reshape(-1, 1, *data.video.shape[2:])  # [N * F, 1, H, W, 3], each frame a 1-frame clip
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(s["seed"])
        vae = AutoencoderKLWan(**config)

    def crop_loss(step):  # random crops of single frames: a quarter of the pixels a sample, the same codec
        g = generator(s["seed"], "vae-crops", step)
        n, c = s["vae_batch_crops"], s["crop"]
        idx = torch.randint(len(frames_u8), (n,), generator=g).tolist()
        corner = torch.randint(0, s["size"] - c + 1, (n, 2), generator=g).tolist()
        crops = np.stack([frames_u8[i, :, y:y + c, x:x + c] for i, (y, x) in zip(idx, corner)])
        return vae_loss(vae, pixels(crops), s["kl_weight"])

    def frame_loss(step):
        idx = torch.randint(len(frames_u8), (s["vae_batch_frames"],),
                            generator=generator(s["seed"], "vae-frames", step))
        return vae_loss(vae, pixels(frames_u8[idx.numpy()]), s["kl_weight"])

    def clip_loss(step):
        idx = torch.randint(len(data.video), (s["vae_batch_clips"],), generator=generator(s["seed"], "vae-clips", step))
        return vae_loss(vae, pixels(data.video[idx.numpy()]), s["kl_weight"])

    def weighted_loss(stage, *, encoder=True):  # clips, the agent's pixels weighted
        def loss_of(step):
            idx = torch.randint(len(data.video), (s["vae_batch_clips"],), generator=generator(s["seed"], stage, step))
            weight = 1.0 + s["vae_agent_weight"] * torch.from_numpy(data.mask[idx.numpy()]).float().unsqueeze(1)
            return vae_loss(vae, pixels(data.video[idx.numpy()]), s["kl_weight"], weight, encoder=encoder)
        return loss_of

    common = dict(work=work, save_every=save_every)
    history = {}
    # Each stage starts from the previous one's weights (in `vae` by then), or from its own state when resumed.
    for name, loss_of, steps, lr in (("vae-crops", crop_loss, s["vae_crop_steps"], s["vae_lr"]),
                                     ("vae-frames", frame_loss, s["vae_frame_steps"], s["vae_lr"] / 3),
                                     ("vae-clips", clip_loss, s["vae_clip_steps"], s["vae_lr"] / 3),
                                     ("vae-agent", weighted_loss("vae-agent"), s["vae_agent_steps"], s["vae_lr"] / 3)):
        history[name] = Stage(name, vae, steps=steps, lr=lr, key=f"{key}/{name}",
                              **common).run(loss_of, progress=progress)
    # The decoder alone (its optimizer holds only the parameters that require a gradient).
    vae.requires_grad_(False)
    vae.decoder.requires_grad_(True)
    vae.post_quant_conv.requires_grad_(True)
    history["vae-decoder"] = Stage("vae-decoder", vae, steps=s["vae_decoder_steps"], lr=s["vae_lr"] / 3,
                                   key=f"{key}/vae-decoder", **common).run(weighted_loss("vae-decoder", encoder=False),
                                                                           progress=progress)
    vae.requires_grad_(False)
    mean, std = latent_statistics(vae, pixels(data.video[:256]))
    vae.register_to_config(latents_mean=mean, latents_std=std)
    return vae.eval(), history
