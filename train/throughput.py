"""The logged scalars of a step: losses averaged over the ranks, contrastive top-1, the estimator's
likelihood, throughput (samples and latent tokens per second, TFLOP/s per device, MFU), peak memory and
the share of time spent waiting for data. No collective and no host sync here: what comes from every rank
(the losses, the data wait, the gates, peak memory) came in the step's one agreement (train/step.py)."""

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


def gate_sums(model) -> dict[str, torch.Tensor]:
    """Sum and count of |gate| over this rank's part of the decoupled cross-attentions' gates (none for an injection
    without gates), as device tensors: their means over the ranks give the mean |gate| (no collective, no sync)."""
    gates = [a.gate.detach() for a in model.cond_attn if hasattr(a, "gate")]
    if not gates:
        return {}
    local = torch.cat([(g.to_local() if hasattr(g, "to_local") else g).abs().reshape(-1).float() for g in gates])
    return dict(gate_abs_sum=local.sum(), gate_count=torch.tensor(float(local.numel()), device=local.device))


def step_metrics(step_metrics: dict, stepper: TrainStep, *, elapsed_s: float, steps: int,
                 peak_tflops: float | None) -> dict[str, float]:
    """The logged scalars of the step just done (the step's agreed floats: means over the ranks, and the maximum of
    peak memory), with throughput over the `steps` since the last log."""
    cfg, stats = stepper.cfg, stepper.stats
    metrics = {k: float(v) for k, v in step_metrics.items() if k != "agreement"}
    metrics["data_wait_fraction"] = metrics.pop("data_wait_s", stats.data_wait_s) / max(elapsed_s, 1e-9)
    stats.data_wait_s = 0.0
    gate_sum, gate_count = metrics.pop("gate_abs_sum", None), metrics.pop("gate_count", None)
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
    if gate_count:
        metrics["gate_abs_mean"] = gate_sum / gate_count
    return metrics
