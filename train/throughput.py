"""The logged scalars of a step: losses averaged over the ranks, contrastive top-1, the estimator's
likelihood, throughput (samples and latent tokens per second, TFLOP/s per device, MFU), peak memory and
the share of time spent waiting for data. A collective: every rank calls it on the same steps."""

from __future__ import annotations

import resource

import torch

from core import distributed as dist_utils
from model import flops as flop_model
from train.objective import Objective
from train.optim import group_lrs
from train.step import TrainStep


def peak_memory_gib(device: torch.device) -> float:
    """Peak memory of this process: allocated CUDA memory on a GPU, the peak resident set size on a CPU."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**30
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def gate_abs_mean(model) -> float | None:
    """Mean |gate| of the decoupled cross-attentions, None for an injection without gates (a collective under
    FSDP2: call on every rank)."""
    gates = [a.gate.detach() for a in model.cond_attn if hasattr(a, "gate")]
    if not gates:
        return None
    gates = [g.full_tensor() if hasattr(g, "full_tensor") else g for g in gates]
    return float(torch.cat([g.abs().reshape(-1) for g in gates]).mean())


def step_metrics(step_metrics: dict, stepper: TrainStep, *, elapsed_s: float, steps: int,
                 peak_tflops: float | None) -> dict[str, float]:
    """The logged scalars of the step just done, with throughput over the `steps` since the last log."""
    cfg, device, stats = stepper.cfg, stepper.device, stepper.stats
    step_metrics = dict(step_metrics, data_wait_fraction=stats.data_wait_s / max(elapsed_s, 1e-9))
    stats.data_wait_s = 0.0
    metrics = dist_utils.mean_across_ranks(step_metrics, device)
    metrics.update(dist_utils.max_across_ranks(dict(peak_memory_gib=peak_memory_gib(device)), device))
    for space in ("task", "emb"):
        # Counts over the globally gathered embeddings: the same on every rank, so the mean is the value.
        hits, anchors = metrics.pop(f"top1_{space}_hits"), metrics.pop(f"top1_{space}_anchors")
        if anchors > 0:
            metrics[f"infonce_top1_{space}"] = hits / anchors
    metrics["club_log_likelihood"] = Objective.log_likelihood(metrics["club_learning_loss"], cfg.model.embed_dim)
    step_time = elapsed_s / steps
    world = dist_utils.world_size()
    samples = cfg.data.batch_size * cfg.train.grad_accum  # per device
    flops_per_s = (stats.flops_per_sample or 0.0) * samples / step_time
    if peak_tflops:
        metrics["mfu"] = flop_model.mfu(flops_per_s, peak_tflops)
    lrs = stepper.sched.get_last_lr()
    metrics.update(
        tflops_per_device=flops_per_s / 1e12, samples_per_s=samples * world / step_time,
        latent_tokens_per_s=(stats.tokens_per_sample or 0) * samples * world / step_time,
        lr=cfg.optim.lr * lrs[0] / stepper.sched.base_lrs[0],  # optim.lr times the schedule's factor
        club_lr=stepper.objective.sched.get_last_lr()[0], step_time_s=step_time,
        **group_lrs(stepper.opt, stepper.sched),
    )
    gates = gate_abs_mean(stepper.model)
    if gates is not None:
        metrics["gate_abs_mean"] = gates
    return metrics
