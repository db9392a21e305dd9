"""Pretrain the synthetic benchmark's backbone: a small Wan2.1-VACE that can draw the synthetic world.

    python -m bench.backbone --out DIR [--seed 0] [--held-out-embodiment gripper_black] [--threads 2]

The method freezes a pretrained VACE; on the synthetic benchmark a random one reconstructs nothing (its VAE scores
below a constant video), so no edit can be seen. This command pretrains one with the real classes, as Wan and
VACE are trained, at the `synthetic` preset's dimensions (model/presets.py):

1. `vae-crops`, `vae-frames`, `vae-clips`, `vae-agent`: `AutoencoderKLWan` on 32x32 crops and then whole single
   frames of the training clips (cheap: the spatial layers), then on whole clips (the causal temporal layers), then
   on clips with the agent's pixels weighted `1 + --vae-agent-weight` (the round trip loses most in the moving agent,
   13-19 dB inside its mask against 29-32 dB outside after `vae-clips`, and the agent is what the edit redraws): MSE
   of the reconstruction from the posterior's mode (what every encoder here uses) + `--kl-weight` x KL. Then
   `vae-decoder`: the decoder alone on the same weighted clips, the encoder frozen (so the latents stay as
   `vae-agent` left them: +0.7 dB on the round trip, where more steps of the whole VAE gained nothing). Then
   `latents_mean` / `latents_std` are measured on the training clips and written into its config, as diffusers'
   WanVACEPipeline normalises with them.
2. `contexts`: the transformer's training inputs, encoded once by the trained VAE through the same
   FrozenModels.vace_context as the method's training: per clip its target latents and `--contexts` VACE contexts
   (the clip with a mask greyed out, the mask itself): the agent's dilated mask, the box it sweeps over the clip
   (data/masks.py `box`: a coarse mask that hides the agent's shape), or a random box (inpainting).
3. `dit`: `WanVACETransformer3DModel` with Wan's flow matching (train/losses.py: x = (1 - s) x0 + s noise,
   timestep 1000 s, target noise - x0, sigmas shifted by `--shift`) on those inputs and the prompt's features,
   the prompt dropped to "" for `--drop-prompt` of the samples (so classifier-free guidance has an unconditional
   branch).

The text and image encoders are the tiny preset's (frozen, seeded random), as UMT5 and CLIP stay frozen in the
paper. One embodiment (`--held-out-embodiment`) is never drawn in the transformer's training clips, as the
pretrained VACE has never seen the target robot; the VAE, a codec of the world's pixels like Wan's, sees every
embodiment's frames. Every stage is seeded (batches and noise drawn from (seed, stage, step)), saves its state
every `--save-every` steps under DIR/work/, and a rerun goes on from there (the same result as an uninterrupted
run); a finished DIR with the same identity (settings and this package's code) is reused as it is.

DIR is written in the published diffusers layout (model_index.json, transformer/, vae/, text_encoder/,
tokenizer/, scheduler/; the CLIP as image_encoder/ + image_processor/, as Wan2.1-I2V-14B-480P-Diffusers has it) and
loads like the real weights:

    model.preset=synthetic model.pretrained=DIR model.image_encoder=DIR/image_encoder

DIR/report.json and DIR/README.md give its figures, measured on held-out clips of another data seed, through
the package's own loading path (model.build) and sampler (inference.Pipeline, closed injection: VACE itself):
the VAE round trip (PSNR over the clip, per embodiment, the held-out one apart) and the backbone's reconstruction
with the agent masked (PSNR outside the dilated mask, where the context shows the scene, and inside it).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from diffusers import AutoencoderKLWan, UniPCMultistepScheduler, WanVACETransformer3DModel

from bench.provenance import ROOT, commit, machine
from core.atomic import atomic_file
from core.cli import Parser, refusing
from core.config import ModelConfig
from core.clip_shape import shape_problem
from core.config_io import AT_LEAST_1, NON_NEGATIVE, POSITIVE, SEED, UNIT, config_hash
from core.outputs import claim, read_marker
from data.masks import coarse_mask, random_box_mask
from data.synthetic import EMBODIMENTS, render_clip
from inference.pipeline import Pipeline, Settings
from model import build, presets
from model.frozen import FrozenModels, conditioning_video
from train import losses

WRITER = "bench.backbone"
# What the result depends on besides the settings: the code that renders, trains and encodes.
CODE = ("bench/backbone.py", "data/synthetic.py", "data/masks.py", "model/presets.py", "model/frozen.py",
        "train/losses.py")
CONTEXT_KINDS = ("agent", "box", "random")


@dataclass
class Data:
    """Training clips (uint8 video [N, F, H, W, 3], bool mask [N, F, H, W], prompts, embodiments)."""

    video: np.ndarray
    mask: np.ndarray
    prompts: list[str]
    embodiments: list[str]


def render(num_clips: int, *, seed: int, frames: int, size: int, counterparts: bool = False) -> tuple[Data, list]:
    clips = [render_clip(index=i, seed=seed, frames=frames, height=size, width=size, fps=15.0, image_size=32,
                         counterparts=tuple(e.name for e in EMBODIMENTS) if counterparts else ())
             for i in range(num_clips)]
    data = Data(np.stack([c.video for c in clips]), np.stack([c.mask for c in clips]), [c.meta["prompt"] for c in clips],
                [c.meta["embodiment"] for c in clips])
    return data, clips


def _pixels(video_nfhwc: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(video_nfhwc).permute(0, 4, 1, 2, 3).float() / 127.5 - 1.0


def _generator(seed: int, stage: str, step: int) -> torch.Generator:
    """The batch and noise of a stage's step: from (seed, stage, step) alone, so a resumed stage draws the same."""
    words = np.random.SeedSequence([seed, zlib.crc32(stage.encode()), step]).generate_state(2)
    return torch.Generator().manual_seed(int(words[0]) << 32 | int(words[1]))


# ----------------------------------------------------------------------------------------------- resumable stages


class Stage:
    """A resumable training loop: `module` and its AdamW (with a cosine schedule after `warmup` steps) are saved
    with the step under work/<name>.pt every `save_every` steps and at the end; a rerun continues from there."""

    def __init__(self, name: str, module: torch.nn.Module, *, steps: int, lr: float, work: Path, save_every: int,
                 warmup: int = 50):
        self.name, self.module, self.steps, self.path, self.save_every = name, module, steps, work / f"{name}.pt", save_every
        self.opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=lr, weight_decay=0.0)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lambda s: min(1.0, (s + 1) / warmup) * (
            0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(s, steps) / max(steps, 1)))))
        self.step = 0
        if self.path.is_file():
            state = torch.load(self.path, weights_only=True)
            module.load_state_dict(state["module"])
            self.opt.load_state_dict(state["opt"])
            self.sched.load_state_dict(state["sched"])
            self.step = state["step"]

    def save(self) -> None:
        with atomic_file(self.path) as tmp:
            torch.save(dict(module=self.module.state_dict(), opt=self.opt.state_dict(), sched=self.sched.state_dict(),
                            step=self.step), tmp)

    def run(self, loss_of, *, progress: bool = True) -> list[float]:
        """Steps to `steps`, each `loss_of(step)`; returns the losses of this call (for the report)."""
        from tqdm import tqdm

        seen = []
        bar = tqdm(total=self.steps, initial=self.step, desc=self.name, disable=not progress, dynamic_ncols=True)
        self.module.train()
        while self.step < self.steps:
            loss = loss_of(self.step)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.module.parameters(), 1.0)
            self.opt.step()
            self.sched.step()
            self.step += 1
            seen.append(float(loss.detach()))
            bar.update(1)
            bar.set_postfix(loss=f"{np.mean(seen[-20:]):.4f}")
            if self.step % self.save_every == 0 or self.step == self.steps:
                self.save()
        bar.close()
        self.module.eval()
        return seen


# ----------------------------------------------------------------------------------------------- the VAE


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
    term): the decoder alone learns. (Measured on this world at 32x32, 256 clips, 3000 AdamW steps at 3e-4:
    27.4 dB held-out at base_dim 12, 29.7 at 24; L1 + MSE at 1e-3 stalled at about 22 dB, the mean image.)"""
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


# ----------------------------------------------------------------------------------------------- the transformer


def transformer_clips(data: Data, held_out_embodiment: str) -> Data:
    """The clips the transformer trains on: every one but the held-out embodiment's."""
    keep = [i for i, e in enumerate(data.embodiments) if e != held_out_embodiment]
    return Data(data.video[keep], data.mask[keep], [data.prompts[i] for i in keep], [data.embodiments[i] for i in keep])


def context_masks(data: Data, *, contexts: int, seed: int) -> np.ndarray:
    """bool [N, contexts, F, H, W]: each clip's masks to grey out, kinds drawn per clip from CONTEXT_KINDS (the
    agent's mask or its box first, then random boxes)."""
    rng = np.random.default_rng([seed, 7])
    out = np.zeros((len(data.video), contexts, *data.mask.shape[1:]), dtype=bool)
    for i, mask in enumerate(data.mask):
        for k in range(contexts):
            kind = ("agent", "box")[int(rng.integers(2))] if k == 0 else CONTEXT_KINDS[int(rng.integers(3))]
            out[i, k] = (mask if kind == "agent" else coarse_mask(mask, "box") if kind == "box"
                         else random_box_mask(mask.shape, rng))
    return out


@torch.no_grad()
def encode_contexts(frozen: FrozenModels, data: Data, masks: np.ndarray, batch: int = 16) -> tuple[torch.Tensor, torch.Tensor]:
    """(target latents [N, 16, T', h, w], VACE contexts [N, contexts, 96, T', h, w]) through FrozenModels, as the
    method's training builds them."""
    targets, contexts = [], []
    for i in range(0, len(data.video), batch):
        video = _pixels(data.video[i:i + batch])
        targets.append(frozen.encode_video(video))
        per = []
        for k in range(masks.shape[1]):
            mask = torch.from_numpy(masks[i:i + batch, k]).float().unsqueeze(1)
            per.append(frozen.vace_context(conditioning_video(video, mask), mask))
        contexts.append(torch.stack(per, 1))
    return torch.cat(targets), torch.cat(contexts)


def dit_loss(model: WanVACETransformer3DModel, *, targets, contexts, text, step: int, seed: int, batch: int,
             shift: float) -> torch.Tensor:
    g = _generator(seed, "dit", step)
    n, k = contexts.shape[:2]
    idx = torch.randint(n, (batch,), generator=g)
    which = torch.randint(k, (batch,), generator=g)
    x0, context = targets[idx], contexts[idx, which]
    noise = torch.randn(x0.shape, generator=g)
    sigmas = losses.sample_sigmas(batch, shift=shift, generator=g)
    pred = model(hidden_states=losses.add_noise(x0, noise, sigmas), timestep=sigmas * 1000,
                 encoder_hidden_states=text[idx], control_hidden_states=context,
                 control_hidden_states_scale=torch.ones(len(model.config.vace_layers)), return_dict=False)[0]
    return losses.flow_matching_loss(pred, losses.flow_matching_target(x0, noise))


# ----------------------------------------------------------------------------------------------- the layout


def write_layout(out: Path, parts: dict, *, shift: float) -> None:
    for name in ("transformer", "vae", "text_encoder", "tokenizer"):
        parts[name].save_pretrained(out / name)
    UniPCMultistepScheduler(prediction_type="flow_prediction", use_flow_sigmas=True, flow_shift=shift).save_pretrained(
        out / "scheduler")
    parts["image_encoder"].save_pretrained(out / "image_encoder")
    parts["image_processor"].save_pretrained(out / "image_processor")
    index = dict(presets.VACE_INDEX, image_encoder=["transformers", "CLIPVisionModel"],
                 image_processor=["transformers", "CLIPImageProcessor"])
    (out / "model_index.json").write_text(json.dumps(index, indent=2) + "\n")


def model_config(out: Path) -> ModelConfig:
    """How a run loads this backbone (the same path as the real weights)."""
    return ModelConfig(preset=presets.SYNTHETIC_PRESET, pretrained=str(out), image_encoder=str(out / "image_encoder"))


# ----------------------------------------------------------------------------------------------- the report


def _psnr(a: torch.Tensor, b: torch.Tensor, where: torch.Tensor | None = None) -> float:
    """PSNR (dB) of uint8 videos, over the pixels of `where` (bool [.., H, W]) or all."""
    err = (a.float() - b.float()).square()
    if where is not None:
        err = err[where.expand(err.shape[:-1])]
    mse = float(err.mean()) if err.numel() else float("nan")
    return 10 * math.log10(255.0 ** 2 / max(mse, 1e-10))


@torch.no_grad()
def measure(out: Path, *, clips: int, seed: int, frames: int, size: int, held_out_embodiment: str, steps: int,
            shift: float) -> dict:
    """The backbone's figures on `clips` held-out clips of data seed `seed`, loaded through model.build."""
    model, frozen = build.build(model_config(out), torch.device("cpu"))
    pipe = Pipeline(model, frozen, settings=Settings(steps=steps, guidance_scale=1.0, shift=shift, scheduler="unipc"))
    data, _ = render(clips, seed=seed, frames=frames, size=size)
    video = torch.from_numpy(data.video)
    by_emb: dict[str, dict[str, list[float]]] = {}
    for i in range(len(data.video)):
        batch = dict(video=video[i:i + 1], mask=torch.from_numpy(data.mask[i:i + 1]),
                     motion=torch.zeros(1, frames, 1, 10), objects=torch.zeros(1, frames, 1, 9),
                     prompt=[data.prompts[i]])
        round_trip = frozen.decode_video(frozen.encode_video(_pixels(data.video[i:i + 1])))[0]
        edited = pipe.generate(batch, seeds=[i], z_emb=torch.zeros(1, model.cond_tokens.task.in_features))
        frames_out, mask = edited["frames"][0], torch.from_numpy(data.mask[i])[..., None]
        row = by_emb.setdefault(data.embodiments[i], dict(vae=[], vae_agent=[], outside=[], inside=[]))
        row["vae"].append(_psnr(round_trip, video[i]))
        row["vae_agent"].append(_psnr(round_trip, video[i], mask[..., 0]))
        row["outside"].append(_psnr(frames_out, video[i], ~mask[..., 0]))
        row["inside"].append(_psnr(frames_out, video[i], mask[..., 0]))
    mean = lambda xs: round(float(np.mean(xs)), 2)  # noqa: E731
    per = {e: {k: mean(v) for k, v in r.items()} | dict(clips=len(r["vae"])) for e, r in sorted(by_emb.items())}
    seen = [e for e in per if e != held_out_embodiment]

    def over(names, key):
        return mean([x for e in names for x in by_emb[e][key]])

    return dict(
        held_out_clips=clips, data_seed=seed, sampler=pipe.settings.to_dict(),
        vae_psnr=over(list(per), "vae"), vae_psnr_seen=over(seen, "vae"), vae_psnr_agent=over(list(per), "vae_agent"),
        masked_psnr_outside=over(list(per), "outside"), masked_psnr_inside=over(list(per), "inside"),
        masked_psnr_outside_seen=over(seen, "outside"),
        masked_psnr_outside_held_out=over([held_out_embodiment], "outside") if held_out_embodiment in per else None,
        per_embodiment=per, held_out_embodiment=held_out_embodiment)


def readme(report: dict, command: str) -> str:
    r, s = report["figures"], report["settings"]
    rows = "\n".join(f"| {e}{' (held out of the transformer)' if e == r['held_out_embodiment'] else ''} | {v['clips']} | "
                     f"{v['vae']:.2f} | {v['vae_agent']:.2f} | {v['outside']:.2f} | {v['inside']:.2f} |"
                     for e, v in r["per_embodiment"].items())
    return f"""# The synthetic benchmark's backbone

A small Wan2.1-VACE (preset `synthetic`: {presets.SYNTHETIC_TRANSFORMER['num_layers']} DiT blocks of width
{presets.SYNTHETIC_TRANSFORMER['num_attention_heads'] * presets.SYNTHETIC_TRANSFORMER['attention_head_dim']}, VACE
blocks at {presets.SYNTHETIC_TRANSFORMER['vace_layers']}; `AutoencoderKLWan` base_dim {presets.SYNTHETIC_VAE['base_dim']})
pretrained by this package on the synthetic world (bench/backbone.py), in the published diffusers layout:

    model.preset=synthetic model.pretrained=<this folder> model.image_encoder=<this folder>/image_encoder

- command: `{command}`
- commit: {report['commit']}; machine: {report['machine']}; {report['date']}; {report['minutes']:.0f} min
- settings: {', '.join(f'{k}={v}' for k, v in s.items())}
- never drawn in the transformer's training clips: `{r['held_out_embodiment']}`

On {r['held_out_clips']} held-out clips (data seed {r['data_seed']}), loaded through `model.build`, sampled by
`inference.Pipeline` with closed injection (VACE itself; {r['sampler']['scheduler']}, {r['sampler']['steps']}
steps, shift {r['sampler']['shift']}, no guidance): the VAE round trip **{r['vae_psnr']:.2f} dB** PSNR; the backbone's
reconstruction with the agent masked **{r['masked_psnr_outside']:.2f} dB** outside the dilated mask (the scene it
is given) and {r['masked_psnr_inside']:.2f} dB inside it (the agent it draws from the prompt and the mask's shape).

| embodiment | clips | VAE round trip PSNR | VAE round trip PSNR in the agent's mask | masked: PSNR outside the mask | masked: PSNR inside |
|---|---|---|---|---|---|
{rows}
"""


# ----------------------------------------------------------------------------------------------- the command


def identity_of(settings: dict) -> str:
    code = hashlib.sha256()
    for rel in CODE:
        code.update(rel.encode() + b"\0" + (ROOT / rel).read_bytes())
    return config_hash(dict(settings, code=code.hexdigest()))


def pretrain(out: Path, settings: dict, *, progress: bool = True, command: str = "") -> dict:
    """Pretrain into `out` (claimed, core/outputs.py; resumed where an earlier call of the same identity stopped)."""
    s = settings
    identity = identity_of(s)
    marker = read_marker(out) if out.is_dir() else None
    if marker and marker.get("state") == "done" and marker.get("identity") == identity:
        print(f"{WRITER}: {out} holds this backbone already (same settings and code): reused", flush=True)
        return json.loads((out / "report.json").read_text())
    started = time.time()
    output = claim(out, writer=WRITER, identity=identity, resume=True)
    work = out / "work"
    work.mkdir(exist_ok=True)
    torch.manual_seed(s["seed"])
    data, _ = render(s["clips"], seed=s["seed"], frames=s["frames"], size=s["size"])
    frames_u8 = data.video.reshape(-1, 1, *data.video.shape[2:])  # [N * F, 1, H, W, 3], each frame a 1-frame clip

    parts = presets.tiny_components(seed=s["seed"])
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(s["seed"])
        vae = AutoencoderKLWan(**presets.SYNTHETIC_VAE)
    common = dict(work=work, save_every=s["save_every"])

    def crop_loss(step):  # random crops of single frames: a quarter of the pixels a sample, the same codec
        g = _generator(s["seed"], "vae-crops", step)
        n, c = s["vae_batch_crops"], s["crop"]
        idx = torch.randint(len(frames_u8), (n,), generator=g).tolist()
        corner = torch.randint(0, s["size"] - c + 1, (n, 2), generator=g).tolist()
        crops = np.stack([frames_u8[i, :, y:y + c, x:x + c] for i, (y, x) in zip(idx, corner)])
        return vae_loss(vae, _pixels(crops), s["kl_weight"])

    def frame_loss(step):
        idx = torch.randint(len(frames_u8), (s["vae_batch_frames"],), generator=_generator(s["seed"], "vae-frames", step))
        return vae_loss(vae, _pixels(frames_u8[idx.numpy()]), s["kl_weight"])

    def clip_loss(step):
        idx = torch.randint(len(data.video), (s["vae_batch_clips"],), generator=_generator(s["seed"], "vae-clips", step))
        return vae_loss(vae, _pixels(data.video[idx.numpy()]), s["kl_weight"])

    def weighted_loss(stage, *, encoder=True):  # clips, the agent's pixels weighted: where the round trip loses most,
        def loss_of(step):                       # and what the edit redraws
            idx = torch.randint(len(data.video), (s["vae_batch_clips"],), generator=_generator(s["seed"], stage, step))
            weight = 1.0 + s["vae_agent_weight"] * torch.from_numpy(data.mask[idx.numpy()]).float().unsqueeze(1)
            return vae_loss(vae, _pixels(data.video[idx.numpy()]), s["kl_weight"], weight, encoder=encoder)
        return loss_of

    # Each stage starts from the previous one's weights (in `vae` by then), or from its own state when resumed.
    history = {}
    for name, loss_of, steps, lr in (("vae-crops", crop_loss, s["vae_crop_steps"], s["vae_lr"]),
                                     ("vae-frames", frame_loss, s["vae_frame_steps"], s["vae_lr"] / 3),
                                     ("vae-clips", clip_loss, s["vae_clip_steps"], s["vae_lr"] / 3),
                                     ("vae-agent", weighted_loss("vae-agent"), s["vae_agent_steps"], s["vae_lr"] / 3)):
        history[name] = Stage(name, vae, steps=steps, lr=lr, **common).run(loss_of, progress=progress)
    # The decoder alone (its optimizer holds only the parameters that require a gradient): the latents, and so
    # their statistics, the contexts and the transformer below, stay what the encoder made of them.
    vae.requires_grad_(False)
    vae.decoder.requires_grad_(True)
    vae.post_quant_conv.requires_grad_(True)
    history["vae-decoder"] = Stage("vae-decoder", vae, steps=s["vae_decoder_steps"], lr=s["vae_lr"] / 3, **common).run(
        weighted_loss("vae-decoder", encoder=False), progress=progress)
    vae.requires_grad_(False)
    mean, std = latent_statistics(vae, _pixels(data.video[:256]))
    vae.register_to_config(latents_mean=mean, latents_std=std)

    frozen = FrozenModels(vae=vae, text_encoder=parts["text_encoder"], tokenizer=parts["tokenizer"],
                          image_encoder=parts["image_encoder"], image_processor=parts["image_processor"],
                          max_text_len=presets.TINY_MAX_TEXT_LEN)
    seen = transformer_clips(data, s["held_out_embodiment"])
    cached = work / "contexts.pt"
    if cached.is_file():
        targets, contexts = (t for t in torch.load(cached, weights_only=True))
    else:
        print(f"{WRITER}: encoding {len(seen.video)} clips x {s['contexts']} VACE contexts", flush=True)
        targets, contexts = encode_contexts(frozen, seen, context_masks(seen, contexts=s["contexts"], seed=s["seed"]))
        with atomic_file(cached) as tmp:
            torch.save((targets, contexts), tmp)
    rng = np.random.default_rng([s["seed"], 11])
    prompts = ["" if rng.random() < s["drop_prompt"] else p for p in seen.prompts]
    text = torch.cat([frozen.encode_text(prompts[i:i + 64])[0] for i in range(0, len(prompts), 64)])

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(s["seed"] + 1)
        transformer = WanVACETransformer3DModel(**presets.SYNTHETIC_TRANSFORMER)
    history["dit"] = Stage("dit", transformer, steps=s["dit_steps"], lr=s["dit_lr"], **common).run(
        lambda step: dit_loss(transformer, targets=targets, contexts=contexts, text=text, step=step, seed=s["seed"],
                              batch=s["dit_batch"], shift=s["shift"]), progress=progress)

    parts.update(transformer=transformer.eval(), vae=vae.eval())
    write_layout(out, parts, shift=s["shift"])
    figures = measure(out, clips=s["report_clips"], seed=s["seed"] + 1, frames=s["frames"], size=s["size"],
                      held_out_embodiment=s["held_out_embodiment"], steps=s["report_steps"], shift=s["shift"])
    report = dict(settings=s, identity=identity, figures=figures, commit=commit(), machine=machine(),
                  date=time.strftime("%Y-%m-%d"), minutes=(time.time() - started) / 60,
                  final_losses={k: round(float(np.mean(v[-50:])), 5) for k, v in history.items() if v})
    (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "README.md").write_text(readme(report, command))
    shutil.rmtree(work)
    output.done()
    return report


DEFAULTS = dict(seed=0, clips=2048, frames=9, size=64, held_out_embodiment="gripper_black", crop=32,
                vae_crop_steps=6000, vae_frame_steps=600, vae_clip_steps=600, vae_agent_steps=1500, vae_agent_weight=4.0,
                vae_decoder_steps=1000, vae_batch_crops=16, vae_batch_frames=8, vae_batch_clips=2, vae_lr=3e-4, kl_weight=1e-6, contexts=2,
                dit_steps=4000, dit_batch=16, dit_lr=5e-4, shift=3.0, drop_prompt=0.1, report_clips=48, report_steps=20,
                save_every=200)


@refusing(FileNotFoundError, ValueError)
def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m bench.backbone", description=__doc__.split("\n\n")[0])
    count = AT_LEAST_1.arg(int)
    parser.add_argument("--out", required=True, help="the backbone's folder (published diffusers layout)")
    kinds = dict(seed=SEED.arg(int), kl_weight=NON_NEGATIVE.arg(float), vae_lr=POSITIVE.arg(float),
                 vae_agent_weight=NON_NEGATIVE.arg(float), vae_agent_steps=NON_NEGATIVE.arg(int),
                 vae_decoder_steps=NON_NEGATIVE.arg(int),
                 dit_lr=POSITIVE.arg(float), shift=POSITIVE.arg(float), drop_prompt=UNIT.arg(float),
                 held_out_embodiment=str)
    for key, default in DEFAULTS.items():
        parser.add_argument("--" + key.replace("_", "-"), type=kinds.get(key, count), default=default)
    parser.add_argument("--threads", type=count, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    names = [e.name for e in EMBODIMENTS]
    if args.held_out_embodiment not in names:
        parser.error(f"--held-out-embodiment: {args.held_out_embodiment!r} is not one of {', '.join(names)}")
    problem = shape_problem(args.frames, args.size, args.size, names=("--frames", "--size", "--size"))
    if problem:
        parser.error(problem)
    if args.crop > args.size or args.crop % 16:
        parser.error(f"--crop: {args.crop} is not a multiple of 16 up to --size {args.size}")
    if args.threads:
        torch.set_num_threads(args.threads)
    settings = {k: getattr(args, k) for k in DEFAULTS}
    command = "python -m bench.backbone " + " ".join(argv if argv is not None else sys.argv[1:])
    report = pretrain(Path(args.out), settings, progress=not args.quiet, command=command)
    f = report["figures"]
    print(f"backbone: {args.out}\n  VAE round trip {f['vae_psnr']:.2f} dB PSNR ({f['vae_psnr_agent']:.2f} in the agent's "
          f"mask); with the agent masked "
          f"{f['masked_psnr_outside']:.2f} dB outside the mask, {f['masked_psnr_inside']:.2f} dB inside "
          f"({f['held_out_clips']} held-out clips)\n  model.preset=synthetic model.pretrained={args.out} "
          f"model.image_encoder={os.path.join(args.out, 'image_encoder')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
