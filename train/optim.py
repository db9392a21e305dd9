"""The main optimizer and the learning-rate schedules (the CLUB estimator's own AdamW is train/objective.py's).

AdamW over the trainable parameters only (the frozen backbone has none), float32 state; the schedule is a
linear warm-up then constant or cosine, per optimizer step.
"""

from __future__ import annotations

import math

import torch

from core.config import OptimConfig


def lr_lambda(*, warmup_steps: int, total_steps: int, schedule: str):
    def factor(step: int) -> float:
        if warmup_steps and step < warmup_steps:
            return (step + 1) / warmup_steps
        if schedule == "cosine":
            progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
            return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
        return 1.0

    return factor


def lr_schedule(opt: torch.optim.Optimizer, *, warmup_steps: int, total_steps: int,
                schedule: str) -> torch.optim.lr_scheduler.LambdaLR:
    return torch.optim.lr_scheduler.LambdaLR(
        opt, lr_lambda(warmup_steps=warmup_steps, total_steps=total_steps, schedule=schedule))


def main_optimizer(params: list[torch.nn.Parameter], o: OptimConfig, *,
                   total_steps: int) -> tuple[torch.optim.AdamW, torch.optim.lr_scheduler.LambdaLR]:
    opt = torch.optim.AdamW(params, lr=o.lr, betas=o.betas, weight_decay=o.weight_decay)
    return opt, lr_schedule(opt, warmup_steps=o.warmup_steps, total_steps=total_steps, schedule=o.schedule)
