"""The training loop, in one process or many (FSDP2 over accelerate's process group).

Data flows one way: shard stream -> batch -> frozen features -> conditioned model -> losses ->
two optimizers -> metrics / checkpoints / export. Per optimizer step (DESIGN.md section 3), over
`train.grad_accum` micro-batches of `data.batch_size` clips on each rank:

1. the main objective L_FM + lambda_task * L_task + lambda_emb * L_emb, plus lambda_dis * L_disentangle
   (the CLUB bound through the estimator as it stands at the start of the step) on steps 0,
   club.main_every, 2 * club.main_every, ...; the contrastive losses and the bound see the global
   batch (all ranks' embeddings, gathered with gradient);
2. the CLUB estimator learns q(z_emb | z_task) from the step's detached embeddings (gathered from all
   ranks, the batches the bound is taken over) and takes club.estimator_steps AdamW steps on them,
   every step: the bound's gradient only removes information while the estimator keeps up with the
   encoders (README, "Evaluation").

With gradient accumulation FM adds up to exactly the larger batch's; the contrastive losses, the bound
and the estimator's likelihood are computed per micro-batch (over all ranks), so their batch is
data.batch_size x processes, not the accumulated global batch.

A step whose loss or gradient is not finite on any rank is skipped on every rank, counted and logged;
`train.max_nonfinite` in a row stop the run. Checkpoints (checkpoints/state.py) hold everything needed
to continue exactly; `train.resume=auto` continues from the newest complete one. SIGUSR1/SIGTERM save
and stop at the next step boundary (train/preemption.py).
"""

from __future__ import annotations

import contextlib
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

from checkpoints import state as ckpt
from checkpoints.export import write_export
from data.reader import list_shards
from data.stream import ShardStream
from train import distributed as dist_utils
from train import flops as flop_model
from train import losses
from train.club import CLUBEstimator
from train.config import RESUMABLE_CHANGES, Config
from train.config_io import ConfigError, config_hash, dump_yaml, yaml_text
from train.frozen import FrozenModels, build_frozen, cast_frozen, freeze
from train.metrics import MetricsLog
from train.model import ConditionedVACE
from train.preemption import PreemptionFlag
from train.progress import Progress


class TrainingError(RuntimeError):
    """A run that cannot go on (repeated non-finite steps, data that does not fit the config)."""


@dataclass
class TrainResult:
    run_dir: Path
    export_dir: Path | None
    num_steps: int
    metrics: dict
    stopped_early: bool = False
    checkpoint: Path | None = None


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


def build_models(cfg: Config, device: torch.device, *, encoders: bool = True) -> tuple[ConditionedVACE, FrozenModels]:
    """The conditioned model and the frozen encoders (not loaded without `encoders`: precomputed data)."""
    m = cfg.model
    backbone, frozen = build_frozen(
        preset=m.preset, pretrained=m.pretrained, image_encoder=m.image_encoder, max_text_len=m.max_text_len, seed=m.seed,
        encoders=encoders,
    )
    model = ConditionedVACE(
        backbone,
        text_dim=frozen.text_dim,
        image_dim=frozen.image_dim,
        embed_dim=m.embed_dim,
        encoder_heads=m.encoder_heads,
        num_cond_tokens=m.num_cond_tokens,
        vace_scale=m.vace_scale,
    )
    model.activation_checkpointing = m.activation_checkpointing
    if m.attention_backend:
        try:
            model.set_attention_backend(m.attention_backend)
        except ValueError as e:
            raise ConfigError(f"model.attention_backend: {e}") from None
    if m.compile:
        model.compile_blocks()
    dtype = getattr(torch, m.backbone_dtype)
    cast_frozen(model.backbone, dtype)  # the trainable parts stay float32 (master weights)
    for module in frozen.modules().values():
        freeze(module)
    frozen.to(device=device, dtype=dtype)
    return model.to(device), frozen


def _use_cpu(cfg: Config) -> bool:
    return cfg.train.device == "cpu" or (cfg.train.device == "auto" and not torch.cuda.is_available())


def _check_layout(cfg: Config, world: int, deepspeed_launch: bool = False) -> str:
    """The parallelism to use, after checking batch sizes and the process count against the config."""
    parallelism = cfg.train.parallelism
    if parallelism == "auto":
        parallelism = "deepspeed" if deepspeed_launch else "fsdp" if world > 1 else "single"
    if parallelism == "single" and world > 1:
        raise ConfigError(f"train.parallelism: single, but {world} processes were launched")
    if parallelism == "deepspeed" and cfg.train.grad_accum != 1:
        raise ConfigError("train.grad_accum: the DeepSpeed path steps once per micro-batch (set 1 and raise "
                          "data.batch_size, or use FSDP2 for gradient accumulation)")
    global_batch = cfg.data.batch_size * world * cfg.train.grad_accum
    if cfg.data.global_batch_size is not None and cfg.data.global_batch_size != global_batch:
        raise ConfigError(
            f"data.global_batch_size: {cfg.data.global_batch_size} != data.batch_size {cfg.data.batch_size} x "
            f"{world} processes x train.grad_accum {cfg.train.grad_accum} = {global_batch}"
        )
    return parallelism


def model_inputs(batch: dict, frozen: FrozenModels, device: torch.device) -> dict[str, torch.Tensor]:
    """What the conditioned model reads: computed by the frozen models, or read from a precomputed batch."""
    if "features" in batch:  # stored in the frozen models' dtype by data.precompute
        return {k: v.to(device) for k, v in batch["features"].items()}
    return frozen.features(batch, device=device)


class Trainer:
    """One run: models, optimizers, stream and their state; `run()` trains to cfg.train.max_steps."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.accelerator = Accelerator(cpu=_use_cpu(cfg))
        if cfg.train.device == "cuda" and self.accelerator.device.type != "cuda":
            raise ConfigError("train.device: cuda requested but no CUDA device is visible")
        self.device = self.accelerator.device
        self.rank, self.world = dist_utils.rank(), dist_utils.world_size()
        from accelerate.utils import DistributedType

        self.parallelism = _check_layout(
            cfg, self.world, deepspeed_launch=self.accelerator.distributed_type == DistributedType.DEEPSPEED
        )
        self.run_dir = Path(cfg.train.output_dir or Path("runs") / cfg.train.name)
        try:
            shards = list_shards(cfg.data.shards)
        except FileNotFoundError as e:
            raise ConfigError(f"data.shards: {e}") from None
        self.config_hash = config_hash(cfg, exclude=RESUMABLE_CHANGES)
        self.resume_from = ckpt.find_resume(self.run_dir, cfg.train.resume, self.config_hash)
        if self.resume_from is None and ckpt.complete_checkpoints(self.run_dir):
            raise ConfigError(
                f"train.resume: {cfg.train.resume}, but {self.run_dir} holds checkpoints of an earlier run; a fresh "
                "run there would mix with them: remove them or choose another train.output_dir"
            )
        if self.rank == 0:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            dump_yaml(cfg, self.run_dir / "config.yaml")
            if self.resume_from is None:  # a fresh run: no records of an earlier attempt
                for old in [self.run_dir / "metrics.jsonl", *self.run_dir.glob("keys-rank-*.jsonl")]:
                    old.unlink(missing_ok=True)
        dist_utils.barrier()

        d = cfg.data
        self.stream = ShardStream(
            shards, batch_size=d.batch_size, seed=cfg.train.seed, num_frames=d.num_frames, height=d.height,
            width=d.width, fps=d.fps, rank=self.rank, world_size=self.world, num_workers=d.num_workers,
            shuffle=d.shuffle, chunk_size=d.chunk_size, max_bad_fraction=d.max_bad_fraction,
        )
        self.validator = None
        if cfg.eval.shards and cfg.eval.every_steps:
            from evaluation.validation import Validator

            self.validator = Validator(cfg.eval.shards, max_clips=cfg.eval.max_clips, steps=cfg.eval.steps,
                                       num_frames=d.num_frames, height=d.height, width=d.width, fps=d.fps,
                                       seed=cfg.train.seed)
        seed_everything(cfg.train.seed)  # the same on every rank: identical initial weights
        # Precomputed shards carry the frozen encoders' outputs: then only the backbone is loaded.
        encoders = self.stream.kind != "precomputed" or self.validator is not None  # validation reads raw clips
        self.model, self.frozen = build_models(cfg, self.device, encoders=encoders)
        m = cfg.model
        self.club = CLUBEstimator(x_dim=m.embed_dim, y_dim=m.embed_dim, hidden_dim=cfg.club.hidden_dim,
                                  standardize=cfg.club.standardize).to(self.device)
        self._club_batches: list[tuple[torch.Tensor, torch.Tensor]] = []  # this step's, for the estimator
        if self.parallelism == "fsdp":
            bf16_compute = self.device.type == "cuda" and m.backbone_dtype == "bfloat16"
            dist_utils.parallelize(self.model, device=self.device, bf16_compute=bf16_compute)
        dist_utils.broadcast_module(self.club)
        self.params = [p for _, p in self.model.trainable_named_parameters()]
        o = cfg.optim
        self.opt = torch.optim.AdamW(self.params, lr=o.lr, betas=o.betas, weight_decay=o.weight_decay)
        self.club_opt = torch.optim.AdamW(self.club.parameters(), lr=cfg.club.lr, weight_decay=cfg.club.weight_decay)
        total = cfg.train.max_steps
        self.sched = torch.optim.lr_scheduler.LambdaLR(
            self.opt, lr_lambda(warmup_steps=o.warmup_steps, total_steps=total, schedule=o.schedule)
        )
        self.club_sched = torch.optim.lr_scheduler.LambdaLR(
            self.club_opt, lr_lambda(warmup_steps=cfg.club.warmup_steps, total_steps=total, schedule="constant")
        )
        self.engine = None
        if self.parallelism == "deepspeed":
            self.engine = dist_utils.init_deepspeed(self.model, self.opt, cfg, self.accelerator)
        # Noise and sigmas are drawn per sample from (seed, step, index in the global batch):
        # the same for any split of the global batch over ranks, and reproduced exactly on resume.
        # The global RNGs (anything else random) are reseeded per rank and checkpointed.
        torch.manual_seed(cfg.train.seed * 1_000_003 + self.rank)
        self._flops_per_sample: float | None = None  # from train/flops.py, at the first batch's shapes
        self._tokens_per_sample: int | None = None  # latent tokens the DiT attends over, likewise
        self._data_wait_s = 0.0  # host time blocked on the data stream since the last log
        self.peak_tflops = cfg.train.peak_tflops or (
            flop_model.peak_tflops_of(torch.cuda.get_device_name(self.device)) if self.device.type == "cuda" else None
        )
        self._pending_save = None
        self._async_group = None
        if cfg.checkpoint.async_save and self.world > 1:
            import torch.distributed as dist

            self._async_group = dist.new_group(backend="gloo")  # the writer thread's own collectives
        self.step = 0
        self.num_nonfinite = self.num_skipped = 0
        self.wandb_id = None
        if self.resume_from is not None:
            self._load(self.resume_from)

    # ------------------------------------------------------------------ state
    def _load(self, path: Path) -> None:
        meta = ckpt.load(path, model=self.model, opt=self.opt, club=self.club, club_opt=self.club_opt,
                         engine=self.engine)
        self.sched.load_state_dict(meta["schedulers"]["main"])
        self.club_sched.load_state_dict(meta["schedulers"]["club"])
        self.stream.load_state_dict(meta["stream"])
        self.step = meta["step"]
        self.num_skipped = meta["counters"]["skipped_steps"]
        self.num_nonfinite = meta["counters"]["nonfinite_in_a_row"]
        self.wandb_id = meta.get("wandb_id")
        if meta["world_size"] != self.world:  # global RNG states could not be restored: derive them from the step
            torch.manual_seed(self.cfg.train.seed * 1_000_003 + self.rank + 7919 * self.step)
        if self.rank == 0:
            print(f"resumed from {path} at step {self.step}", flush=True)

    def save(self, *, wait: bool = True) -> Path:
        """Checkpoint the current step; with checkpoint.async_save and not `wait`, the write finishes later."""
        ckpt.finish(self._pending_save)
        self._pending_save = None
        stream_state = self.stream.state_dict()  # a collective: every rank's position
        meta = dict(
            samples_seen=self.step * self.cfg.data.batch_size * self.world * self.cfg.train.grad_accum,
            schedulers=dict(main=self.sched.state_dict(), club=self.club_sched.state_dict()),
            stream=stream_state,
            counters=dict(skipped_steps=self.num_skipped, nonfinite_in_a_row=self.num_nonfinite),
            wandb_id=self.wandb_id,
            config_hash=self.config_hash,
        )
        result = ckpt.save(self.run_dir, self.step, model=self.model, opt=self.opt, club=self.club,
                           club_opt=self.club_opt, meta=meta, keep=self.cfg.checkpoint.keep, engine=self.engine,
                           config_yaml=yaml_text(self.cfg), async_group=None if wait else self._async_group)
        if isinstance(result, Path):
            path = result
        else:
            self._pending_save, path = result, result.final
        if self.cfg.checkpoint.export_every_save:
            self.export(self.run_dir / "exports" / path.name)
        return path

    def export(self, out_dir: Path) -> Path:
        weights = ckpt.full_trainable_weights(self.model, engine=self.engine)  # a collective under FSDP2
        if self.rank == 0:
            m = self.cfg.model
            write_export(
                out_dir, model=self.model, club=self.club, weights=weights,
                backbone=dict(preset=m.preset, pretrained=m.pretrained, image_encoder=m.image_encoder, seed=m.seed,
                              max_text_len=self.frozen.max_text_len),
                training=dict(num_steps=self.step, skipped_steps=self.num_skipped, run_dir=os.fspath(self.run_dir),
                              world_size=self.world),
            )
        dist_utils.barrier()
        return out_dir

    # ------------------------------------------------------------------ loop
    def run(self, preemption: PreemptionFlag | None = None) -> TrainResult:
        """Train to cfg.train.max_steps; `preemption`, a flag installed earlier (train/main.py installs one at
        start-up, so a signal during model loading is not lost), or one installed for the loop."""
        with contextlib.ExitStack() as stack:
            flag = preemption if preemption is not None else stack.enter_context(PreemptionFlag())
            return self._run(flag)

    def _run(self, flag: PreemptionFlag) -> TrainResult:
        cfg = self.cfg
        progress = Progress(total=cfg.train.max_steps, initial=self.step, enabled=self.rank == 0 and cfg.logging.progress)
        log = MetricsLog(self.run_dir, cfg, enabled=self.rank == 0, resume_id=self.wandb_id, echo=progress.write)
        self.wandb_id = self.wandb_id or log.run_id
        n = sum(p.numel() for p in self.params)  # a DTensor's numel is its global size
        if self.rank == 0:
            progress.write(f"run directory: {self.run_dir}  trainable parameters: {n:,}  device: {self.device}  "
                           f"processes: {self.world} ({self.parallelism})")
        batches = iter(self.stream)
        self.model.train()
        metrics: dict = {}
        start = self.step
        t_last, step_last = time.perf_counter(), self.step - 1
        self._data_wait_s = 0.0
        stopped, checkpoint = False, None
        last_save = time.monotonic()
        with contextlib.closing(progress):  # the bar ends before any error is shown
            while self.step < cfg.train.max_steps:
                step_metrics = self.train_step(batches)
                self.step += 1
                step = self.step - 1
                if step % cfg.logging.every == 0 or self.step == cfg.train.max_steps:
                    now = time.perf_counter()
                    metrics = self._log_metrics(step_metrics, elapsed=now - t_last, steps=step - step_last)
                    t_last, step_last = now, step
                    log.log(step, metrics)
                    progress.update(self.step, loss=metrics["loss"], samples_per_s=metrics["samples_per_s"])
                else:
                    progress.update(self.step)
                if self.validator is not None and self.step % cfg.eval.every_steps == 0:
                    model = self.engine.module if self.engine is not None else self.model
                    e, t_val = cfg.eval, time.perf_counter()
                    val = self.validator.run(model, self.frozen, self.club, self.device, videos=e.videos, plots=e.plots,
                                             media_dir=self.run_dir / "media" / f"step-{step:08d}", fps=cfg.data.fps)
                    log.log(step, val.metrics)
                    log.log_media(step, {f"val/{k}": v for k, v in val.images.items()},
                                  {f"val/{k}": v for k, v in val.videos.items()})
                    t_last += time.perf_counter() - t_val  # validation time is not training throughput
                # One all-reduce: a signal on any rank, and rank 0's clock for timed checkpoints.
                minutes = cfg.checkpoint.every_minutes
                time_due = self.rank == 0 and minutes > 0 and time.monotonic() - last_save >= minutes * 60
                preempted, time_due = dist_utils.any_true_each([flag.requested, time_due], self.device)
                every = cfg.checkpoint.every_steps
                stop_here = cfg.train.stop_after_steps is not None and self.step - start >= cfg.train.stop_after_steps
                final = preempted or stop_here or self.step == cfg.train.max_steps
                if final or time_due or (every and self.step % every == 0):
                    checkpoint = self.save(wait=final)
                    last_save = time.monotonic()
                if preempted or (stop_here and self.step < cfg.train.max_steps):
                    stopped = True
                    if self.rank == 0:
                        reason = f"signal {flag.signal}" if preempted else "train.stop_after_steps"
                        (self.run_dir / "preempted.json").write_text(json.dumps(
                            dict(step=self.step, checkpoint=str(checkpoint), reason=reason)))
                        progress.write(f"stopped at step {self.step} ({reason}); checkpoint: {checkpoint}")
                    break
        ckpt.finish(self._pending_save)
        self._pending_save = None
        log.close()
        export_dir = None
        if not stopped:
            if self.rank == 0:
                (self.run_dir / "preempted.json").unlink(missing_ok=True)
            export_dir = self.export(self.run_dir / "export")
        return TrainResult(run_dir=self.run_dir, export_dir=export_dir, num_steps=self.step, metrics=metrics,
                           stopped_early=stopped, checkpoint=checkpoint)

    def _log_metrics(self, step_metrics: dict, *, elapsed: float, steps: int) -> dict[str, float]:
        """The logged scalars of the step just done, plus throughput over the `steps` since the last log
        (collectives: every rank calls this on the same steps)."""
        cfg = self.cfg
        step_metrics = dict(step_metrics, data_wait_fraction=self._data_wait_s / max(elapsed, 1e-9))
        self._data_wait_s = 0.0
        metrics = dist_utils.mean_across_ranks(step_metrics, self.device)
        metrics.update(dist_utils.max_across_ranks(dict(peak_memory_gib=peak_memory_gib(self.device)), self.device))
        for space in ("task", "emb"):
            # Counts over the globally gathered embeddings: the same on every rank, so the mean is the value.
            hits, anchors = metrics.pop(f"top1_{space}_hits"), metrics.pop(f"top1_{space}_anchors")
            if anchors > 0:
                metrics[f"infonce_top1_{space}"] = hits / anchors
        # The estimator's mean log q(z_emb | z_task) of the true pairs, in nats (its loss drops the constant).
        metrics["club_log_likelihood"] = -metrics["club_learning_loss"] - cfg.model.embed_dim / 2 * math.log(2 * math.pi)
        step_time = elapsed / steps
        samples = cfg.data.batch_size * cfg.train.grad_accum  # per device
        tflops = (self._flops_per_sample or 0.0) * samples / step_time / 1e12
        if self.peak_tflops:
            metrics["mfu"] = tflops / self.peak_tflops
        metrics.update(
            tflops_per_device=tflops, samples_per_s=samples * self.world / step_time,
            latent_tokens_per_s=(self._tokens_per_sample or 0) * samples * self.world / step_time,
            gate_abs_mean=self.gate_abs_mean(), lr=self.sched.get_last_lr()[0], club_lr=self.club_sched.get_last_lr()[0],
            step_time_s=step_time, skipped_steps=self.num_skipped, epoch=self.stream.epoch,
            bad_samples=self.stream.stats.bad, bad_shards=self.stream.stats.bad_shards,
        )
        return metrics

    def _next_batch(self, batches) -> dict:
        t = time.perf_counter()
        batch = next(batches)
        self._data_wait_s += time.perf_counter() - t
        return batch

    def train_step(self, batches) -> dict:
        """One optimizer step of both optimizers over grad_accum micro-batches; returns float metrics."""
        cfg, lc = self.cfg, self.cfg.loss
        accum = cfg.train.grad_accum
        apply_dis = lc.lambda_dis > 0 and self.step % cfg.club.main_every == 0
        if self.engine is not None:
            return self._deepspeed_step(batches, apply_dis)
        self.opt.zero_grad(set_to_none=True)
        self.club_opt.zero_grad(set_to_none=True)
        totals: dict[str, torch.Tensor] = {}
        self._club_batches = []
        for micro in range(accum):
            batch = self._next_batch(batches)
            self._record_keys(batch, micro)
            parts = self.micro_step(batch, apply_dis=apply_dis, scale=1.0 / accum, micro=micro)
            for k, v in parts.items():  # kept on the device: no host sync until the step's one check
                totals[k] = totals.get(k, 0.0) + v / accum
        dist_utils.average_gradients(self.club)
        clip = cfg.optim.grad_clip if cfg.optim.grad_clip > 0 else float("inf")
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, clip)
        grad_norm = grad_norm.full_tensor() if hasattr(grad_norm, "full_tensor") else grad_norm
        # The step's one host sync: were the losses and the gradient norm finite on every rank?
        finite = torch.stack([torch.isfinite(v).all() for v in totals.values()] + [torch.isfinite(grad_norm)]).all()
        applied = dist_utils.all_true(bool(finite), self.device)
        if applied:
            self.opt.step()
            self.club_opt.step()
            self._more_estimator_steps()
        self._after_step(applied)
        return dict(totals, grad_norm=grad_norm.detach(), disentangle_applied=float(apply_dis), applied=float(applied))

    def _more_estimator_steps(self) -> None:
        """The estimator's steps 2..club.estimator_steps, on the embeddings its first step learned from
        (each micro-batch weighted 1 / grad_accum, as in the first)."""
        for _ in range(self.cfg.club.estimator_steps - 1):
            self.club_opt.zero_grad(set_to_none=True)
            for z_task, z_emb in self._club_batches:
                (self.club.learning_loss(z_task, z_emb) / len(self._club_batches)).backward()
            dist_utils.average_gradients(self.club)
            self.club_opt.step()

    def _after_step(self, applied: bool) -> None:
        cfg = self.cfg
        if applied:
            self.sched.step()
            self.club_sched.step()
            self.num_nonfinite = 0
        else:
            self.num_nonfinite += 1
            self.num_skipped += 1
            if self.rank == 0:
                print(f"step {self.step}: non-finite loss or gradient on some rank, step skipped on all "
                      f"({self.num_nonfinite} in a row)", flush=True)
            if self.num_nonfinite >= cfg.train.max_nonfinite:
                raise TrainingError(
                    f"{self.num_nonfinite} consecutive non-finite steps (train.max_nonfinite={cfg.train.max_nonfinite}); "
                    "lower optim.lr or check the data"
                )

    def _deepspeed_step(self, batches, apply_dis: bool) -> dict:
        """The DeepSpeed engine's step: it reduces, clips and applies the gradients itself, so a
        non-finite loss (checked on every rank first) skips the backward and the step altogether."""
        batch = self._next_batch(batches)
        self._record_keys(batch, 0)
        self.club_opt.zero_grad(set_to_none=True)
        self._club_batches = []
        parts, loss = self.forward_losses(batch, apply_dis=apply_dis, micro=0)
        applied = dist_utils.all_true(all(bool(torch.isfinite(v)) for v in parts.values()), self.device)
        grad_norm = float("nan")
        if applied:
            self.engine.backward(loss)
            self.engine.step()
            grad_norm = float(self.engine.get_global_grad_norm() or 0.0)
            applied = bool(getattr(self.engine, "was_step_applied", lambda: True)())
        if applied:
            dist_utils.average_gradients(self.club)
            self.club_opt.step()
            self._more_estimator_steps()
        self._after_step(applied)
        return dict(parts, grad_norm=grad_norm, disentangle_applied=float(apply_dis), applied=float(applied))

    def _record_keys(self, batch: dict, micro: int) -> None:
        if self.cfg.train.record_keys:
            with (self.run_dir / f"keys-rank-{self.rank}.jsonl").open("a") as f:
                f.write(json.dumps(dict(step=self.step, micro=micro, keys=batch["key"])) + "\n")

    def gate_abs_mean(self) -> float:
        """Mean |gate| of the decoupled cross-attentions (a collective under FSDP2: call on every rank)."""
        gates = [a.gate.detach() for a in self.model.cond_attn]
        gates = [g.full_tensor() if hasattr(g, "full_tensor") else g for g in gates]
        return float(torch.cat([g.abs().reshape(-1) for g in gates]).mean())

    def _count_flops(self, latents: torch.Tensor, inputs: dict) -> flop_model.Dims:
        """The FLOP model's dimensions at this batch's shapes (video tokens included)."""
        model = self.engine.module if self.engine is not None else self.model
        return flop_model.dims_from_model(
            model, latent_frames=latents.shape[2], latent_height=latents.shape[3], latent_width=latents.shape[4],
            text_tokens=inputs["text_features"].shape[1], image_tokens=inputs["image_features"].shape[1],
            motion_tokens=inputs["motion"].shape[1] * inputs["motion"].shape[2],
            object_tokens=inputs["objects"].shape[1] * inputs["objects"].shape[2], club_hidden=self.cfg.club.hidden_dim,
            club_steps=self.cfg.club.estimator_steps,
        )

    def noise_and_sigmas(self, latents: torch.Tensor, micro: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample noise and sigma from (seed, step, the sample's index in the step's global batch), the
        index counting micro-batch by micro-batch, rank by rank: one process with batch 4, or 2 micro-batches
        of 2, or 2 ranks of 2, draw the same noise for the same position."""
        lc, b = self.cfg.loss, latents.shape[0]
        noises, sigmas = [], []
        first = (micro * self.world + self.rank) * b
        for i in range(b):
            words = np.random.SeedSequence([self.cfg.train.seed, self.step, first + i]).generate_state(2)
            g = torch.Generator(device=self.device).manual_seed(int(words[0]) << 32 | int(words[1]))
            sigmas.append(losses.sample_sigmas(1, shift=lc.sigma_shift, density=lc.sigma_density,
                                               logit_mean=lc.logit_mean, logit_std=lc.logit_std, generator=g,
                                               device=self.device))
            noises.append(torch.randn((1, *latents.shape[1:]), generator=g, device=self.device, dtype=latents.dtype))
        return torch.cat(noises), torch.cat(sigmas)

    def micro_step(self, batch: dict, *, apply_dis: bool, scale: float, micro: int = 0) -> dict[str, torch.Tensor]:
        """Forward and backward of one micro-batch (gradients accumulate); returns its detached losses."""
        parts, loss = self.forward_losses(batch, apply_dis=apply_dis, micro=micro, club_scale=scale)
        (loss * scale).backward()
        return parts

    def forward_losses(self, batch: dict, *, apply_dis: bool, micro: int, club_scale: float = 1.0):
        """(detached losses, the main loss) of one micro-batch; the estimator's own loss is back-propagated here."""
        lc, device = self.cfg.loss, self.device
        inputs = model_inputs(batch, self.frozen, device)
        latents = inputs.pop("latents")
        if self._flops_per_sample is None:
            dims = self._count_flops(latents, inputs)
            self._flops_per_sample, self._tokens_per_sample = flop_model.step_flops(dims).model, dims.tokens
        noise, sigmas = self.noise_and_sigmas(latents, micro)
        # A bf16 backbone runs under autocast: float32 trainable weights are cast per op; their gradients
        # and optimizer state stay float32.
        bf16 = self.cfg.model.backbone_dtype == "bfloat16"
        model = self.engine if self.engine is not None else self.model
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            out = model(latents=losses.add_noise(latents, noise, sigmas), timestep=sigmas * 1000, **inputs)

        z_task, z_emb = dist_utils.gather_with_grad(out.z_task), dist_utils.gather_with_grad(out.z_emb)
        # The estimator's learning signal: the same gathered embeddings, detached, the batch the bound sees
        # (its standardisation uses the batch's statistics); every rank computes the same loss.
        club_batch = (z_task.detach(), z_emb.detach())
        self._club_batches.append(club_batch)
        club_loss = self.club.learning_loss(*club_batch)
        (club_loss * club_scale).backward()
        task_labels = dist_utils.gather(batch["task_label"].to(device))
        emb_labels = dist_utils.gather(batch["embodiment_label"].to(device))
        fm = losses.flow_matching_loss(out.pred, losses.flow_matching_target(latents, noise))
        task_c = losses.supcon_loss(z_task, task_labels, temperature=lc.temperature)
        emb_c = losses.supcon_loss(z_emb, emb_labels, temperature=lc.temperature)
        with torch.set_grad_enabled(apply_dis):
            dis = self.club.bound(z_task, z_emb)
        loss = fm + lc.lambda_task * task_c + lc.lambda_emb * emb_c
        if apply_dis:
            # A negative bound means the estimator, frozen for this step, predicts worse than the marginal:
            # its gradient would push z_task to anti-predict z_emb, not to forget it (club.hinge).
            loss = loss + lc.lambda_dis * (dis.clamp(min=0) if self.cfg.club.hinge else dis)
        parts = dict(loss=loss.detach(), loss_fm=fm.detach(), loss_task_contrast=task_c.detach(),
                     loss_emb_contrast=emb_c.detach(), loss_disentangle=dis.detach(),
                     club_learning_loss=club_loss.detach())
        for space, z, labels in (("task", z_task, task_labels), ("emb", z_emb, emb_labels)):
            # Counts (always finite): summed over micro-batches like the losses (then / accum), ratio unchanged.
            parts[f"top1_{space}_hits"], parts[f"top1_{space}_anchors"] = losses.contrastive_top1(z.detach(), labels)
        return parts, loss


def peak_memory_gib(device: torch.device) -> float:
    """Peak memory of this process: allocated CUDA memory on a GPU, the peak resident set size on a CPU."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**30
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def train(cfg: Config, preemption: PreemptionFlag | None = None) -> TrainResult:
    return Trainer(cfg).run(preemption)
