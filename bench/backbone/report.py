"""The backbone's figures, measured on held-out clips through the package's own loading path and sampler.

- The agent's footprint: per embodiment, the narrow side of the box of the agent's own pixels in latent pixels and
  the transformer tokens the agent touches, per frame (what the backbone has to draw the agent with).
- The VAE round trip: PSNR over the clip and inside the agent's dilated mask, per embodiment.
- The backbone's redraw with the agent masked (closed injection: VACE itself, through inference.Pipeline): PSNR
  outside the mask (the scene it is given), inside it (the agent it draws from the prompt and the mask's shape),
  and the redraw's sharpness inside the mask (its mean spatial gradient over the clip's: 1 is as sharp as the
  clip, a blur is below).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from bench.backbone.clips import Data, pixels, render
from core.config import ModelConfig
from inference.pipeline import Pipeline, Settings
from model import build, presets


def model_config(out: Path) -> ModelConfig:
    """How a run loads the backbone in `out` (the same path as the real weights)."""
    return ModelConfig(preset=presets.SYNTHETIC_PRESET, pretrained=str(out), image_encoder=str(out / "image_encoder"))


def psnr(a: torch.Tensor, b: torch.Tensor, where: torch.Tensor | None = None) -> float:
    """PSNR (dB) of uint8 videos [.., H, W, 3], over the pixels of `where` (bool [.., H, W]) or all."""
    err = (a.float() - b.float()).square()
    if where is not None:
        err = err[where.expand(err.shape[:-1])]
    mse = float(err.mean()) if err.numel() else float("nan")
    return 10 * math.log10(255.0 ** 2 / max(mse, 1e-10))


def sharpness(a: torch.Tensor, b: torch.Tensor, where: torch.Tensor) -> float:
    """Mean spatial gradient magnitude of video `a` over that of `b` (uint8 [F, H, W, 3]) at the pixels of `where`."""
    def grad(v):
        v = v.float().mean(-1)
        gy = torch.zeros_like(v)
        gx = torch.zeros_like(v)
        gy[:, 1:] = (v[:, 1:] - v[:, :-1]).abs()
        gx[:, :, 1:] = (v[:, :, 1:] - v[:, :, :-1]).abs()
        return (gx + gy)[where].mean()
    return float(grad(a) / grad(b).clamp(min=1e-6))


def footprint(data: Data, *, spatial: int, patch: tuple[int, int, int]) -> dict[str, dict]:
    """Per embodiment, over every frame: the narrow side of the agent's own pixels' box in latent pixels (min, 5th
    percentile, mean) and the tokens it touches (cells of spatial x patch pixels), with the share of frames
    reaching 4 latent pixels and 16 tokens."""
    cell_h, cell_w = spatial * patch[1], spatial * patch[2]
    rows: dict[str, list[tuple[float, int]]] = {}
    for agent, emb in zip(data.agent, data.embodiments):
        for frame in agent:
            ys, xs = np.nonzero(frame)
            side = 0.0 if len(ys) == 0 else min(np.ptp(ys) + 1, np.ptp(xs) + 1) / spatial
            h, w = frame.shape
            tokens = int(frame.reshape(h // cell_h, cell_h, w // cell_w, cell_w).any((1, 3)).sum())
            rows.setdefault(emb, []).append((side, tokens))
    out = {}
    for emb, values in sorted(rows.items()):
        v = np.array(values, dtype=float)
        out[emb] = dict(frames=len(v), side_min=round(float(v[:, 0].min()), 2),
                        side_p5=round(float(np.percentile(v[:, 0], 5)), 2),
                        side_mean=round(float(v[:, 0].mean()), 2), side_share_4=round(float((v[:, 0] >= 4).mean()), 4),
                        tokens_min=int(v[:, 1].min()), tokens_mean=round(float(v[:, 1].mean()), 1),
                        tokens_share_16=round(float((v[:, 1] >= 16).mean()), 4))
    return out


@torch.no_grad()
def measure(out: Path, *, clips: int, seed: int, frames: int, size: int, held_out_embodiment: str, steps: int,
            shift: float) -> dict:
    """The backbone's figures on `clips` held-out clips of data seed `seed`, loaded through model.build."""
    model, frozen = build.build(model_config(out), torch.device("cpu"))
    pipe = Pipeline(model, frozen, settings=Settings(steps=steps, guidance_scale=1.0, shift=shift, scheduler="unipc"))
    data = render(clips, seed=seed, frames=frames, size=size)
    video = torch.from_numpy(data.video)
    by_emb: dict[str, dict[str, list[float]]] = {}
    for i in range(len(data.video)):
        batch = dict(video=video[i:i + 1], mask=torch.from_numpy(data.mask[i:i + 1]),
                     motion=torch.zeros(1, frames, 1, 10), objects=torch.zeros(1, frames, 1, 9),
                     prompt=[data.prompts[i]])
        round_trip = frozen.decode_video(frozen.encode_video(pixels(data.video[i:i + 1])))[0]
        edited = pipe.generate(batch, seeds=[i], z_emb=torch.zeros(1, model.cond_tokens.task.in_features))
        redraw, mask = edited["frames"][0], torch.from_numpy(data.mask[i])
        row = by_emb.setdefault(data.embodiments[i], dict(vae=[], vae_agent=[], outside=[], inside=[], sharpness=[]))
        row["vae"].append(psnr(round_trip, video[i]))
        row["vae_agent"].append(psnr(round_trip, video[i], mask))
        row["outside"].append(psnr(redraw, video[i], ~mask))
        row["inside"].append(psnr(redraw, video[i], mask))
        row["sharpness"].append(sharpness(redraw, video[i], mask))
    mean = lambda xs: round(float(np.mean(xs)), 2)  # noqa: E731
    per = {e: {k: mean(v) for k, v in r.items()} | dict(clips=len(r["vae"])) for e, r in sorted(by_emb.items())}
    seen = [e for e in per if e != held_out_embodiment]

    def over(names, key):
        return mean([x for e in names for x in by_emb[e][key]])

    spatial = 2 ** len(frozen.vae.config.temperal_downsample)
    return dict(
        held_out_clips=clips, data_seed=seed, sampler=pipe.settings.to_dict(),
        footprint=footprint(data, spatial=spatial, patch=tuple(model.backbone.config.patch_size)),
        vae_psnr=over(list(per), "vae"), vae_psnr_seen=over(seen, "vae"), vae_psnr_agent=over(list(per), "vae_agent"),
        masked_psnr_outside=over(list(per), "outside"), masked_psnr_inside=over(list(per), "inside"),
        masked_psnr_inside_seen=over(seen, "inside"), masked_sharpness_seen=over(seen, "sharpness"),
        masked_psnr_outside_seen=over(seen, "outside"),
        masked_psnr_outside_held_out=over([held_out_embodiment], "outside") if held_out_embodiment in per else None,
        per_embodiment=per, held_out_embodiment=held_out_embodiment)


def readme(report: dict, command: str) -> str:
    r, s = report["figures"], report["settings"]
    t, v = presets.SYNTHETIC_TRANSFORMER, presets.SYNTHETIC_VAE
    rows = "\n".join(f"| {e}{' (held out of the transformer)' if e == r['held_out_embodiment'] else ''} | "
                     f"{x['clips']} | "
                     f"{x['vae']:.2f} | {x['vae_agent']:.2f} | {x['outside']:.2f} | {x['inside']:.2f} | "
                     f"{x['sharpness']:.2f} |" for e, x in r["per_embodiment"].items())
    feet = "\n".join(f"| {e} | {f['side_min']:.2f} | {f['side_p5']:.2f} | {f['side_mean']:.2f} | "
                     f"{f['side_share_4']:.1%} | "
                     f"{f['tokens_min']} | {f['tokens_mean']:.1f} | {f['tokens_share_16']:.1%} |"
                     for e, f in r["footprint"].items())
    keys = report["keys"]
    return f"""# The synthetic benchmark's backbone

A small Wan2.1-VACE (preset `synthetic`: {t['num_layers']} DiT blocks of width
{t['num_attention_heads'] * t['attention_head_dim']}, patch {tuple(t['patch_size'])}, VACE blocks at {t['vace_layers']};
`AutoencoderKLWan` base_dim {v['base_dim']}) pretrained by this package on the synthetic world (bench/backbone/), in
the published diffusers layout:

    model.preset=synthetic model.pretrained=<this folder> model.image_encoder=<this folder>/image_encoder

- command: `{command}`
- commit: {report['commit']}; machine: {report['machine']}; {report['date']}; {report['minutes']:.0f} min in this call
  ({', '.join(f'{k} {m:.0f} min' for k, m in report['stage_minutes'].items())})
- settings: {', '.join(f'{k}={x}' for k, x in s.items())}
- keys (what each part consumed: settings, code, versions): VAE `{keys['vae']}`, transformer `{keys['dit']}`,
  report `{keys['report']}`; weights `{report['weights']}`
- never drawn in the transformer's training clips: `{r['held_out_embodiment']}`

On {r['held_out_clips']} held-out clips (data seed {r['data_seed']}), loaded through `model.build`, sampled by
`inference.Pipeline` with closed injection (VACE itself; {r['sampler']['scheduler']}, {r['sampler']['steps']}
steps, shift {r['sampler']['shift']}, no guidance): the VAE round trip **{r['vae_psnr']:.2f} dB** PSNR
({r['vae_psnr_agent']:.2f} dB inside the agent's dilated mask); the backbone's reconstruction with the agent masked
**{r['masked_psnr_outside']:.2f} dB** outside the mask (the scene it is given) and {r['masked_psnr_inside']:.2f} dB
inside it (the agent it draws from the prompt and the mask's shape; {r['masked_psnr_inside_seen']:.2f} dB for the
embodiments it was trained on, sharpness {r['masked_sharpness_seen']:.2f} of the clip's).

| embodiment | clips | VAE round trip PSNR | VAE round trip PSNR in the agent's mask | masked: PSNR outside the mask | masked: PSNR inside | masked: sharpness inside |
|---|---|---|---|---|---|---|
{rows}

The agent's footprint on those clips, per frame: the narrow side of the box of its own pixels in latent pixels,
and the transformer tokens it touches.

| embodiment | side min | side 5th pct | side mean | frames >= 4 | tokens min | tokens mean | frames >= 16 |
|---|---|---|---|---|---|---|---|
{feet}
"""  # noqa: E501 - a markdown table's row is one line
