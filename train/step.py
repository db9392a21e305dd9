"""One optimizer step: the function the trainer runs and the benchmark (bench/train.py) times.

Per optimizer step, over `train.grad_accum` micro-batches of `data.batch_size` clips on each rank: the
frozen features (or the precomputed ones), noise and sigmas per sample, the conditioned model, the
objective (train/objective.py), backward; then the step's one host synchronisation (core/distributed.py
`agree`): every rank's finiteness of its losses and gradient norm, the loop's flags (a preemption signal, a
timed checkpoint due: `TrainStep.loop`) and the logged scalars, gathered in one small tensor and read once; then
the main AdamW step and the CLUB estimator's steps -- or, when anything was not finite on any rank, no step at
all on any rank. The returned metrics are floats, averaged over the ranks (`agreement` holds the rest).

With gradient accumulation FM adds up to exactly the larger batch's; the contrastive losses, the bound
and the estimator's likelihood are computed per micro-batch (over all ranks), so their batch is
data.batch_size x processes, not the accumulated global batch. How the main model backpropagates, agrees and
steps is its backend's (train/backend.py: FSDP2 or one process, or a DeepSpeed engine that agrees before its
backward); the step is the same code for both.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import torch

from core import distributed as dist_utils
from core import watchdog
from core.config import Config
from model import flops as flop_model
from model.conditioned import ConditionedVACE
from model.frozen import FrozenModels
from train import losses
from train.backend import Backend
from train.objective import UNPAIRED, Objective


@dataclass
class StepStats:
    """What the logs need besides the losses: data-wait time since the last log, FLOPs and tokens per sample
    (from the first batch's shapes)."""

    data_wait_s: float = 0.0
    flops_per_sample: float | None = None
    tokens_per_sample: int | None = None


@dataclass
class TrainStep:
    """Everything one optimizer step touches. `__call__(batches, step)` runs it and returns its metrics
    (device tensors and floats; `applied` says whether the optimizers stepped; `unpaired`, the names of
    train.objective.UNPAIRED that some micro-batch of the step met, is not a metric)."""

    cfg: Config
    model: ConditionedVACE
    frozen: FrozenModels
    objective: Objective
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LRScheduler
    device: torch.device
    backend: Backend  # how `model` and `opt` backpropagate, step and are checkpointed (train/backend.py)
    on_batch: Callable[[dict, int, int], None] | None = None  # sees (batch, step, micro) as it is read
    # The loop's part of the step's agreement, asked for just before it: (flags, means, maxima) of this rank.
    loop: Callable[[], tuple[dict, dict, dict]] | None = None
    stats: StepStats = field(default_factory=StepStats)

    def __post_init__(self):
        self.params = [p for _, p in self.model.trainable_named_parameters()]

    def __call__(self, batches, step: int) -> dict:
        accum = self.cfg.train.grad_accum
        apply_dis = self.objective.applies_disentangle(step)
        self.backend.zero_grad()
        self.objective.begin_step()
        totals: dict[str, torch.Tensor] = {}
        for micro in range(accum):
            parts, loss = self.forward(self.next_batch(batches, step, micro), step=step, micro=micro,
                                       apply_dis=apply_dis)
            self.backend.backward(loss, 1.0 / accum)
            for k, v in parts.items():  # kept on the device: no host sync until the step's one check
                totals[k] = totals.get(k, 0.0) + v / accum
        agreement, applied, grad_norm = self.backend.step(totals, self.agree)
        self._after(applied)
        return dict(self._metrics(agreement, apply_dis), grad_norm=grad_norm, applied=float(applied))

    def agree(self, finite: torch.Tensor, values: dict) -> dist_utils.Agreement:
        """The step's one host sync: finiteness, the loop's flags and every logged scalar of every rank."""
        flags, means, maxima = self.loop() if self.loop is not None else ({}, {}, {})
        watchdog.mark("agreeing on the step")
        # Whose own samples gave a non-finite loss: FM is per sample, unlike the terms over the gathered global batch
        # and the gradient norm, which a rank's bad sample makes non-finite on every rank.
        own = values["loss_fm"] if "loss_fm" in values else finite
        agreement = dist_utils.agree(finite=finite, flags=flags, means={**values, **means}, maxima=maxima,
                                     device=self.device, per_rank=dict(own_finite=torch.isfinite(own).all()))
        watchdog.mark("optimizer step")
        return agreement

    @staticmethod
    def _metrics(agreement: dist_utils.Agreement, apply_dis: bool) -> dict:
        return dict(agreement.means, **agreement.maxima, disentangle_applied=float(apply_dis),
                    applied=float(agreement.finite), agreement=agreement,
                    unpaired=tuple(k for k in UNPAIRED if agreement.means.get(k, 0.0) > 0))

    def _after(self, applied: bool) -> None:
        if applied:
            self.sched.step()
        self.objective.estimator_steps(applied)

    def next_batch(self, batches, step: int, micro: int) -> dict:
        watchdog.mark(f"reading its batch (micro-batch {micro})")
        t = time.perf_counter()
        batch = next(batches)
        self.stats.data_wait_s += time.perf_counter() - t
        watchdog.mark(f"forward and backward (micro-batch {micro})")
        if self.on_batch is not None:
            self.on_batch(batch, step, micro)
        return batch

    def forward(self, batch: dict, *, step: int, micro: int, apply_dis: bool) -> tuple[dict, torch.Tensor]:
        """(detached losses, the main loss) of one micro-batch: frozen features, noise, model, objective."""
        inputs = self.frozen.inputs(batch, self.device)
        latents = inputs.pop("latents")
        if self.stats.flops_per_sample is None:
            dims = self.flop_dims(latents, inputs)
            self.stats.flops_per_sample, self.stats.tokens_per_sample = flop_model.step_flops(dims).model, dims.tokens
        noise, sigmas = self.objective.noise_and_sigmas(latents, step=step, micro=micro)
        # A bf16 backbone runs under autocast: float32 trainable weights are cast per op; their gradients
        # and optimizer state stay float32.
        bf16 = self.cfg.model.backbone_dtype == "bfloat16"
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=bf16):
            out = self.backend.module(latents=losses.add_noise(latents, noise, sigmas), timestep=sigmas * 1000,
                                      **inputs)
        return self.objective.losses(out, latents=latents, noise=noise, batch=batch, apply_dis=apply_dis, step=step,
                                     micro=micro)

    def flop_dims(self, latents: torch.Tensor, inputs: dict) -> flop_model.Dims:
        """The FLOP model's dimensions at this batch's shapes (video tokens included)."""
        return flop_model.dims_from_model(
            self.model, latent_frames=latents.shape[2], latent_height=latents.shape[3], latent_width=latents.shape[4],
            text_tokens=inputs["text_features"].shape[1], image_tokens=inputs["image_features"].shape[1],
            motion_tokens=inputs["motion"].shape[1] * inputs["motion"].shape[2],
            object_tokens=inputs["objects"].shape[1] * inputs["objects"].shape[2],
            club_hidden=self.cfg.club.hidden_dim, club_steps=self.cfg.club.estimator_steps,
        )
