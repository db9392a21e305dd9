"""The training loop: one process (the distributed system builds on this in its own issue).

Data flows one way: shard -> batch -> frozen features -> conditioned model -> losses ->
two optimizers -> metrics / export. Per step (DESIGN.md section 3):
1. the CLUB estimator takes its own AdamW step on the detached (z_task, z_emb) of the batch;
2. the main model steps on L_FM + lambda_task * L_task + lambda_emb * L_emb, plus
   lambda_dis * L_disentangle (the CLUB bound through the just-updated estimator) on every
   `club.main_every`-th step (steps 0, main_every, 2*main_every, ...).
A step whose loss or gradient is not finite is skipped, counted and logged; `train.max_nonfinite`
consecutive ones stop the run.
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from accelerate import Accelerator

from checkpoints.export import write_export
from data.reader import list_shards
from data.stream import ShardStream
from train import losses
from train.club import CLUBEstimator
from train.config import Config
from train.config_io import ConfigError, dump_yaml, to_dict
from train.frozen import FrozenModels, build_frozen, cast_frozen, freeze
from train.model import ConditionedVACE


class TrainingError(RuntimeError):
    """A run that cannot go on (repeated non-finite steps, data that does not fit the config)."""


@dataclass
class TrainResult:
    run_dir: Path
    export_dir: Path
    num_steps: int
    metrics: dict


def lr_lambda(*, warmup_steps: int, total_steps: int, schedule: str):
    def factor(step: int) -> float:
        if warmup_steps and step < warmup_steps:
            return (step + 1) / warmup_steps
        if schedule == "cosine":
            progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
            return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
        return 1.0

    return factor


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def build_models(cfg: Config, device: torch.device) -> tuple[ConditionedVACE, FrozenModels]:
    m = cfg.model
    backbone, frozen = build_frozen(
        preset=m.preset, pretrained=m.pretrained, image_encoder=m.image_encoder, max_text_len=m.max_text_len, seed=m.seed
    )
    model = ConditionedVACE(
        backbone,
        text_dim=frozen.text_encoder.config.d_model,
        image_dim=frozen.image_encoder.config.hidden_size,
        embed_dim=m.embed_dim,
        encoder_heads=m.encoder_heads,
        num_cond_tokens=m.num_cond_tokens,
        vace_scale=m.vace_scale,
    )
    model.gradient_checkpointing = m.gradient_checkpointing
    dtype = getattr(torch, m.backbone_dtype)
    cast_frozen(model.backbone, dtype)  # the trainable parts stay float32 (master weights)
    for module in frozen.modules().values():
        freeze(module)
    frozen.to(device=device, dtype=dtype)
    return model.to(device), frozen


class MetricsLog:
    """Metrics to stdout, <run>/metrics.jsonl and (when enabled) wandb."""

    def __init__(self, run_dir: Path, cfg: Config):
        self.path = run_dir / "metrics.jsonl"
        self.wandb = None
        if cfg.wandb.mode != "disabled":
            import wandb

            # The API key comes from the environment only; argv capture off (REFERENCES.md, pitfalls).
            self.wandb = wandb.init(
                project=cfg.wandb.project,
                entity=cfg.wandb.entity,
                name=cfg.train.name,
                mode=cfg.wandb.mode,
                dir=str(run_dir),
                config=to_dict(cfg),
                settings=wandb.Settings(disable_code=True, x_disable_meta=True),
            )

    def log(self, step: int, metrics: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps({"step": step, **metrics}) + "\n")
        shown = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in metrics.items())
        print(f"step {step:>6} {shown}", flush=True)
        if self.wandb is not None:
            self.wandb.log(metrics, step=step)

    def close(self) -> None:
        if self.wandb is not None:
            self.wandb.finish()


def train(cfg: Config) -> TrainResult:
    accelerator = Accelerator(cpu=cfg.train.device == "cpu")
    if accelerator.num_processes > 1:
        raise ConfigError(
            f"train: {accelerator.num_processes} processes launched; this trainer runs one process "
            "(multi-process FSDP/DeepSpeed training is not in this version)"
        )
    if cfg.train.device == "cuda" and accelerator.device.type != "cuda":
        raise ConfigError("train.device: cuda requested but no CUDA device is visible")
    device = accelerator.device
    run_dir = Path(cfg.train.output_dir or Path("runs") / cfg.train.name)
    run_dir.mkdir(parents=True, exist_ok=True)
    dump_yaml(cfg, run_dir / "config.yaml")
    try:
        shards = list_shards(cfg.data.shards)
    except FileNotFoundError as e:
        raise ConfigError(f"data.shards: {e}") from None

    seed_everything(cfg.train.seed)
    model, frozen = build_models(cfg, device)
    club = CLUBEstimator(x_dim=cfg.model.embed_dim, y_dim=cfg.model.embed_dim, hidden_dim=cfg.club.hidden_dim).to(device)
    params = [p for _, p in model.trainable_named_parameters()]
    opt = torch.optim.AdamW(params, lr=cfg.optim.lr, betas=cfg.optim.betas, weight_decay=cfg.optim.weight_decay)
    club_opt = torch.optim.AdamW(club.parameters(), lr=cfg.club.lr, weight_decay=cfg.club.weight_decay)
    total = cfg.train.max_steps
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lr_lambda(warmup_steps=cfg.optim.warmup_steps, total_steps=total, schedule=cfg.optim.schedule)
    )
    club_sched = torch.optim.lr_scheduler.LambdaLR(
        club_opt, lr_lambda(warmup_steps=cfg.club.warmup_steps, total_steps=total, schedule="constant")
    )
    generator = torch.Generator(device=device).manual_seed(cfg.train.seed)
    d = cfg.data
    stream = ShardStream(
        shards, batch_size=d.batch_size, seed=cfg.train.seed, num_frames=d.num_frames, height=d.height, width=d.width,
        fps=d.fps, num_workers=d.num_workers, shuffle=d.shuffle, chunk_size=d.chunk_size,
        max_bad_fraction=d.max_bad_fraction,
    )
    batches = iter(stream)
    log = MetricsLog(run_dir, cfg)
    num_trainable = sum(p.numel() for p in params)
    print(f"run directory: {run_dir}  trainable parameters: {num_trainable:,}  device: {device}", flush=True)

    model.train()
    num_nonfinite = num_skipped = 0
    metrics: dict = {}
    t_last, step_last = time.perf_counter(), -1
    for step in range(total):
        t_data = time.perf_counter()
        batch = next(batches)
        data_s = time.perf_counter() - t_data
        step_metrics = train_step(
            cfg, step=step, batch=batch, model=model, frozen=frozen, club=club, opt=opt, club_opt=club_opt,
            params=params, generator=generator, device=device,
        )
        club_sched.step()
        if step_metrics.pop("applied"):
            sched.step()
            num_nonfinite = 0
        else:
            num_nonfinite += 1
            num_skipped += 1
            print(f"step {step}: non-finite loss or gradient, step skipped ({num_nonfinite} in a row)", flush=True)
            if num_nonfinite >= cfg.train.max_nonfinite:
                raise TrainingError(
                    f"{num_nonfinite} consecutive non-finite steps (train.max_nonfinite={cfg.train.max_nonfinite}); "
                    "lower optim.lr or check the data"
                )
        if step % cfg.train.log_every == 0 or step == total - 1:
            now = time.perf_counter()
            metrics = dict(
                step_metrics,
                lr=sched.get_last_lr()[0],
                club_lr=club_sched.get_last_lr()[0],
                data_s=data_s,
                step_time_s=(now - t_last) / (step - step_last),
                skipped_steps=num_skipped,
                epoch=batch["epoch"],
                bad_samples=stream.stats.bad,
                bad_shards=stream.stats.bad_shards,
            )
            t_last, step_last = now, step
            log.log(step, metrics)
    log.close()

    export_dir = write_export(
        run_dir / "export",
        model=model,
        club=club,
        backbone=dict(
            preset=cfg.model.preset,
            pretrained=cfg.model.pretrained,
            image_encoder=cfg.model.image_encoder,
            seed=cfg.model.seed,
            max_text_len=frozen.max_text_len,
        ),
        training=dict(num_steps=total, skipped_steps=num_skipped, run_dir=os.fspath(run_dir), final_metrics=metrics),
    )
    return TrainResult(run_dir=run_dir, export_dir=export_dir, num_steps=total, metrics=metrics)


def model_inputs(batch: dict, frozen: FrozenModels, device: torch.device) -> dict[str, torch.Tensor]:
    """What the conditioned model reads: computed by the frozen models, or read from a precomputed batch."""
    if "features" in batch:  # stored in the frozen models' dtype by data.precompute
        return {k: v.to(device) for k, v in batch["features"].items()}
    return frozen.features(batch, device=device)


def train_step(
    cfg: Config,
    *,
    step: int,
    batch: dict,
    model: ConditionedVACE,
    frozen: FrozenModels,
    club: CLUBEstimator,
    opt: torch.optim.Optimizer,
    club_opt: torch.optim.Optimizer,
    params: list[torch.nn.Parameter],
    generator: torch.Generator,
    device: torch.device,
) -> dict:
    """One step of both optimizers; returns float metrics and whether the main step was applied."""
    lc = cfg.loss
    inputs = model_inputs(batch, frozen, device)
    latents = inputs.pop("latents")
    b = latents.shape[0]
    sigmas = losses.sample_sigmas(
        b, shift=lc.sigma_shift, density=lc.sigma_density, logit_mean=lc.logit_mean, logit_std=lc.logit_std,
        generator=generator, device=device,
    )
    noise = torch.randn(latents.shape, generator=generator, device=device, dtype=latents.dtype)
    # A bf16 backbone runs under autocast: the float32 trainable weights are cast per op, their
    # gradients and optimizer state stay float32.
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.model.backbone_dtype == "bfloat16"):
        out = model(latents=losses.add_noise(latents, noise, sigmas), timestep=sigmas * 1000, **inputs)

    # 1. The estimator learns q(z_emb | z_task) on this batch's detached embeddings.
    club_opt.zero_grad(set_to_none=True)
    club_loss = club.learning_loss(out.z_task, out.z_emb)
    club_loss.backward()
    club_opt.step()

    # 2. The main objective; the bound's gradient reaches the encoders only every main_every steps.
    task_labels, emb_labels = batch["task_label"].to(device), batch["embodiment_label"].to(device)
    fm = losses.flow_matching_loss(out.pred, losses.flow_matching_target(latents, noise))
    task_c = losses.supcon_loss(out.z_task, task_labels, temperature=lc.temperature)
    emb_c = losses.supcon_loss(out.z_emb, emb_labels, temperature=lc.temperature)
    apply_dis = lc.lambda_dis > 0 and step % cfg.club.main_every == 0
    with torch.set_grad_enabled(apply_dis):
        dis = club.bound(out.z_task, out.z_emb)
    loss = fm + lc.lambda_task * task_c + lc.lambda_emb * emb_c
    if apply_dis:
        loss = loss + lc.lambda_dis * dis

    opt.zero_grad(set_to_none=True)
    loss.backward()
    clip = cfg.optim.grad_clip if cfg.optim.grad_clip > 0 else float("inf")
    grad_norm = torch.nn.utils.clip_grad_norm_(params, clip)
    applied = bool(torch.isfinite(loss) and torch.isfinite(grad_norm))
    if applied:
        opt.step()
    return dict(
        applied=applied,
        loss=loss.item(),
        loss_fm=fm.item(),
        loss_task_contrast=task_c.item(),
        loss_emb_contrast=emb_c.item(),
        loss_disentangle=dis.item(),
        club_learning_loss=club_loss.item(),
        disentangle_applied=int(apply_dis),
        grad_norm=grad_norm.item(),
        gate_abs_mean=torch.cat([a.gate.detach().abs() for a in model.cond_attn]).mean().item(),
    )
