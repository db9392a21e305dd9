"""A resumable, keyed training loop: one stage of the backbone's pretraining."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from core.atomic import atomic_file


class Stage:
    """`module` and its AdamW (a linear warmup over `warmup` steps, then a cosine to a tenth of `lr`) trained for
    `steps` steps of `loss_of(step)`, the gradient norm clipped at 1. The state (weights, optimizer, schedule, step)
    is saved with the stage's `key` under work/<name>.pt every `save_every` steps and at the end; a stage built
    again with the same key continues from there (each step's batch and noise come from the step alone, so the
    result is the uninterrupted one), and a state saved under another key is ignored."""

    def __init__(self, name: str, module: torch.nn.Module, *, steps: int, lr: float, work: Path, save_every: int,
                 key: str, warmup: int = 50):
        self.name, self.module, self.steps, self.key = name, module, steps, key
        self.path, self.save_every = work / f"{name}.pt", save_every
        self.opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=lr, weight_decay=0.0)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lambda s: min(1.0, (s + 1) / warmup) * (
            0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(s, steps) / max(steps, 1)))))
        self.step = 0
        if self.path.is_file():
            state = torch.load(self.path, weights_only=True)
            if state.get("key") == key:
                module.load_state_dict(state["module"])
                self.opt.load_state_dict(state["opt"])
                self.sched.load_state_dict(state["sched"])
                self.step = state["step"]

    def save(self) -> None:
        with atomic_file(self.path) as tmp:
            torch.save(dict(module=self.module.state_dict(), opt=self.opt.state_dict(), sched=self.sched.state_dict(),
                            step=self.step, key=self.key), tmp)

    def run(self, loss_of, *, progress: bool = True) -> list[float]:
        """Steps to `steps`; returns the losses of this call (for the report)."""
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
