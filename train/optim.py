"""The main optimizer and the learning-rate schedules (the CLUB estimator's own AdamW is train/objective.py's).

AdamW over the trainable parameters only (the frozen backbone has none), float32 state, one AdamW parameter
group per group of model.conditioned.PARAM_GROUPS that the model has (in that order), each at optim.lr times
its lr_scale and with its weight decay (OptimConfig.group_settings: optim.groups.<name>, else the group's
default); the schedule (a linear warm-up then constant or
cosine, per optimizer step) scales every group alike.
"""

from __future__ import annotations

import math

import torch

from core.config import OptimConfig
from core.config_io import ConfigError
from model.conditioned import PARAM_GROUPS, param_group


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


def param_groups(named: list[tuple[str, torch.nn.Parameter]], o: OptimConfig) -> list[dict]:
    """AdamW parameter groups of the named trainable parameters: {"name", "params", "lr", "weight_decay"}.
    A group named in optim.groups that holds no parameter of this model is a ConfigError."""
    members: dict[str, list] = {name: [] for name in PARAM_GROUPS}
    for n, p in named:
        members[param_group(n)].append(p)
    empty = sorted(name for name in o.groups if not members[name])
    if empty:
        raise ConfigError(f"optim.groups: {', '.join(empty)} holds no parameter of this model "
                          f"({'; '.join(f'{n}: {PARAM_GROUPS[n]}' for n in empty)})")
    groups = []
    for name, params in members.items():
        if params:
            scale, decay = o.group_settings(name)
            groups.append(dict(name=name, params=params, lr=o.lr * scale, weight_decay=decay))
    return groups


def main_optimizer(named: list[tuple[str, torch.nn.Parameter]], o: OptimConfig, *,
                   total_steps: int) -> tuple[torch.optim.AdamW, torch.optim.lr_scheduler.LambdaLR]:
    opt = torch.optim.AdamW(param_groups(named, o), lr=o.lr, betas=o.betas, weight_decay=o.weight_decay)
    return opt, lr_schedule(opt, warmup_steps=o.warmup_steps, total_steps=total_steps, schedule=o.schedule)


def group_lrs(opt: torch.optim.Optimizer, sched: torch.optim.lr_scheduler.LRScheduler) -> dict[str, float]:
    """The current learning rate of each named parameter group: {"lr/<group>": lr}."""
    return {f"lr/{g.get('name', i)}": lr for i, (g, lr) in enumerate(zip(opt.param_groups, sched.get_last_lr()))}
