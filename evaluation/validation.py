"""Periodic validation inside a training run, on a fixed held-out set split across ranks.

The held-out clips are read once. Rank r takes clips r, r + world, ...; ranks with fewer clips repeat
their first one as padding (excluded from every metric), so every rank runs the same number of model
calls and the sharded model's collectives never wait on a rank that has finished: a set that does not
divide does not hang. Reconstruction PSNR/SSIM are summed over each rank's real clips and all-reduced;
the embeddings are gathered for the probes, the cross-correlation and the CLUB bound.

Conditioning strength: cond_ratio (the decoupled cross-attention's output RMS over the residual stream's,
averaged over the adapter blocks and every denoising step), and the embodiment-swap effect: each rank's first
ceil(swap_clips / world) entries are rendered again with the z_emb of another of its clips of another
embodiment (same seed), and the mean absolute pixel change (0-255) inside and outside the agent mask is
all-reduced over the real clips that had one. Every rank runs the same number of swaps.

Transfer fidelity: when the held-out shards hold counterparts (data.synthetic --counterparts, read once with the
clips, as evaluation.evaluate reads them), each swap of a real clip whose counterpart of the target embodiment
exists is also compared against it (evaluation/transfers.py `measure_swap`, as the evaluation measures a swap):
full-frame PSNR, and PSNR and SSIM in the agent region (the union of both agents' dilated masks), summed and
all-reduced over those clips (val_transfer_psnr, val_transfer_agent_psnr, val_transfer_agent_ssim;
val_transfer_clips counts them; absent without counterparts).
Pixels only: no model call is added, so the ranks' model calls stay equal.

With a media directory, rank 0 also writes comparison videos of its first clips (source | masked
context | generated | target) and the latent-space pictures of the whole set (evaluation/media.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.distributed as dist

from evaluation import media as media_files
from evaluation import metrics as M
from evaluation.heldout import Embeddings, embed, held_out_batches, labels
from evaluation.probes import probe_accuracies
from evaluation.transfers import cut_counterparts, measure_swap
from inference.sampler import sample_latents
from model.conditioned import injection_ratios, recording_injection
from core import distributed as dist_utils
from core.config_io import ConfigError


@dataclass
class ValidationResult:
    metrics: dict[str, float]
    images: dict[str, Path] = field(default_factory=dict)  # written by rank 0 only
    videos: dict[str, Path] = field(default_factory=dict)


class Validator:
    def __init__(self, shards: str, *, max_clips: int, steps: int, num_frames: int, height: int, width: int,
                 fps: float, seed: int, swap_clips: int = 0, mask_kind: str = "tracked"):
        clips = list(held_out_batches(shards, num_frames=num_frames, height=height, width=width, fps=fps,
                                      max_clips=max_clips, seed=seed, mask_kind=mask_kind))
        if not clips:
            raise ConfigError(f"eval.shards: no usable clip in {shards}")
        self.num_clips, self.steps, self.seed = len(clips), steps, seed
        rank, world = dist_utils.rank(), dist_utils.world_size()
        mine = clips[rank::world]
        per_rank = math.ceil(len(clips) / world)
        self.local = [(clip, True) for clip in mine] + [(mine[0] if mine else clips[0], False)] * (per_rank - len(mine))
        self.swaps = min(per_rank, math.ceil(swap_clips / world))
        # This rank's swapped clips' counterparts, cut as the clips were (none for plain or non-local shards).
        swapped = [clip for clip, real in self.local[:self.swaps] if real]
        self.counterparts = cut_counterparts(shards, swapped, num_frames=num_frames, height=height,
                                             width=width)[0] if swapped else {}

    @torch.no_grad()
    def run(self, model, frozen, club, device: torch.device, *, media_dir: Path | None = None, videos: int = 0,
            plots: bool = False, fps: float = 15.0) -> ValidationResult:
        """Validation metrics (the same on every rank) and, on rank 0 with `media_dir`, the media files;
        a collective: every rank must call it."""
        write_media = media_dir is not None and dist_utils.rank() == 0
        result = ValidationResult(metrics={})

        was_training = model.training
        model.eval()
        sums = torch.zeros(3, dtype=torch.float64, device=device)  # psnr, ssim, count
        swap_sums = torch.zeros(3, dtype=torch.float64, device=device)  # inside, outside, count
        # psnr, count; agent psnr, count; agent ssim, count: against the counterparts
        transfer_sums = torch.zeros(6, dtype=torch.float64, device=device)
        rows, renders, ratios = [], [], []
        for index, (clip, real) in enumerate(self.local):
            x = frozen.inputs(clip, device)  # the trainer's own feature path
            z_task, z_emb = embed(model, x)
            with recording_injection(model):
                latents = sample_latents(model, vace_context=x["vace_context"], text_features=x["text_features"],
                                         z_task=z_task, z_emb=z_emb, steps=self.steps, seed=self.seed)
                ratios.append(injection_ratios(model).mean())
            generated = frozen.decode_video(latents).cpu()
            if index < self.swaps:  # kept for the swaps below: the features and rendering of these clips only
                renders.append((clip, real, x, z_task, z_emb, generated))
            if not real:
                continue
            fake, target = generated.float() / 255, clip["video"].float() / 255
            sums += torch.tensor([M.psnr(fake, target), M.ssim(fake, target), 1.0], dtype=torch.float64, device=device)
            if write_media and len(result.videos) < videos:
                name = f"video_{len(result.videos)}"
                result.videos[name] = media_files.write_video(
                    media_dir / f"{name}.mp4", media_files.comparison_panels(clip, generated[0]), fps)
            rows.append((z_task.float().cpu(), z_emb.float().cpu(), *labels(clip)))
        for clip, real, x, z_task, z_emb, own in renders:
            # another embodiment's z_emb from this rank's clips (none: its own, uncounted; no extra encoder call,
            # which under FSDP2 would be a collective the other ranks do not join)
            other = next((r for r in rows if r[3] != labels(clip)[1]), None)
            z_other = other[1].to(device) if other is not None else z_emb
            latents = sample_latents(model, vace_context=x["vace_context"], text_features=x["text_features"],
                                     z_task=z_task, z_emb=z_other, steps=self.steps, seed=self.seed)
            fake = frozen.decode_video(latents).cpu()[0]
            target = self.counterparts.get(clip["key"][0], {}).get(other[3][0]) if real and other is not None else None
            swap = measure_swap(fake, own[0], clip["mask"][0], target)
            inside, outside = swap["inside"], swap["outside"]
            if real and other is not None and inside is not None and outside is not None:
                swap_sums += torch.tensor([inside, outside, 1.0], dtype=torch.float64, device=device)
            if target is not None:
                row = swap["counterpart"]
                values = [row["psnr"], row["agent_psnr"], row["agent_ssim"]]
                pairs = [(v, 1.0) if v is not None else (0.0, 0.0) for v in values]  # (sum, count) per metric
                transfer_sums += torch.tensor(pairs, dtype=torch.float64, device=device).flatten()
        if was_training:
            model.train()
        ratio = torch.stack(ratios).mean().to(torch.float64).reshape(1)  # every rank has at least one entry
        if dist_utils.is_distributed():
            dist.all_reduce(sums)
            dist.all_reduce(swap_sums)
            dist.all_reduce(transfer_sums)
            dist.all_reduce(ratio)
            ratio /= dist_utils.world_size()
            gathered: list = [None] * dist_utils.world_size()
            dist.all_gather_object(gathered, rows)
            rows = [r for part in gathered for r in part]
        out = dict(val_psnr=float(sums[0] / sums[2]), val_ssim=float(sums[1] / sums[2]), val_clips=float(sums[2]),
                   val_cond_ratio=float(ratio[0]))
        if swap_sums[2] > 0:
            out.update(val_swap_inside_mask=float(swap_sums[0] / swap_sums[2]),
                       val_swap_outside_mask=float(swap_sums[1] / swap_sums[2]))
        if transfer_sums[1] > 0:
            out["val_transfer_clips"] = float(transfer_sums[1])
            for k, name in enumerate(("val_transfer_psnr", "val_transfer_agent_psnr", "val_transfer_agent_ssim")):
                if transfer_sums[2 * k + 1] > 0:
                    out[name] = float(transfer_sums[2 * k] / transfer_sums[2 * k + 1])
        e = Embeddings.of(rows)
        out["val_cross_correlation"] = M.cross_correlation(e.z_task, e.z_emb)[0]
        out["val_club_bound"] = float(club.bound(e.z_task.to(device), e.z_emb.to(device)))
        if len(rows) >= 6:  # 4-fold cross-validated, as evaluation.evaluate reports them
            for name, probe in probe_accuracies(e, seed=self.seed).items():
                out[f"val_probe_{name}"] = probe["accuracy"]
        if write_media and plots and len(rows) >= 4:
            result.images = media_files.latent_figures(e.z_task, e.z_emb, e.tasks, e.embodiments, media_dir,
                                                       seed=self.seed)
        result.metrics = out
        return result
