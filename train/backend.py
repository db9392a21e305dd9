"""How the main model and its AdamW take a step and are checkpointed: one interface, two backends.

`TorchBackend` (FSDP2, or one process) backpropagates each micro-batch, clips the gradient, agrees and steps
the optimizer itself; its weights and optimizer state are DCP tensor parts of the checkpoint.
`DeepSpeedBackend` hands the model and its AdamW to a DeepSpeed ZeRO engine, which reduces, clips and applies
the gradients in its own backward and step: so the step's agreement comes before the backward, and a
non-finite loss (checked on every rank first) skips the backward and the step altogether. The engine writes
its model and optimizer itself (a native part of the checkpoint, `deepspeed/`), resumable on the same number
of ranks only.

Both give the step (train/step.py) and the checkpoints (checkpoints/state.py) the same calls: `module` (what
the forward runs), `zero_grad()`, `backward(loss, scale)`, `step(totals, agree)` with the step's one
agreement, `tensors()` and `native()` (the checkpoint's parts of the model and its optimizer), and
`full_weights()` (for an export).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import torch

from checkpoints import state as ckpt
from core import distributed as dist_utils
from core.config import Config
from model import parallelize

# The step's agreement (train/step.py TrainStep.agree): this rank's finiteness and scalars -> the agreement.
Agree = Callable[[torch.Tensor, dict], dist_utils.Agreement]


def _finite(values) -> list[torch.Tensor]:
    return [torch.isfinite(v).all() for v in values]


class TorchBackend:
    """FSDP2 or one process: the model and its AdamW as they are."""

    def __init__(self, cfg: Config, model, opt: torch.optim.Optimizer):
        self.cfg, self.model, self.opt = cfg, model, opt
        self.module = model
        self.params = [p for _, p in model.trainable_named_parameters()]

    def zero_grad(self) -> None:
        self.opt.zero_grad(set_to_none=True)

    def backward(self, loss: torch.Tensor, scale: float) -> None:
        (loss * scale).backward()

    def step(self, totals: dict, agree: Agree) -> tuple[dist_utils.Agreement, bool, torch.Tensor]:
        """Clip, agree on the losses and the gradient norm, step when every rank's were finite."""
        clip = self.cfg.optim.grad_clip if self.cfg.optim.grad_clip > 0 else float("inf")
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, clip)
        grad_norm = grad_norm.full_tensor() if hasattr(grad_norm, "full_tensor") else grad_norm
        finite = torch.stack(_finite(totals.values()) + [torch.isfinite(grad_norm)]).all()
        agreement = agree(finite, dict(totals, grad_norm=grad_norm))
        if agreement.finite:
            self.opt.step()
        return agreement, agreement.finite, agreement.means["grad_norm"]

    def tensors(self) -> dict:
        return {ckpt.MODEL: ckpt.TrainableWeights(self.model), ckpt.OPTIM: ckpt.OptimizerState(self.model, self.opt)}

    def native(self) -> None:
        return None

    def full_weights(self) -> dict[str, torch.Tensor]:
        return ckpt.full_trainable_weights(self.model)  # a collective under FSDP2


class DeepSpeedBackend:
    """A DeepSpeed ZeRO engine around the model and its AdamW (model/parallelize.py init_deepspeed); steps once per
    micro-batch (train.grad_accum 1)."""

    kind, name, reshards = "deepspeed", "DeepSpeed ZeRO", False
    weights = ("deepspeed/state/mp_rank_00_model_states.pt", "module")  # the engine's module weights

    def __init__(self, cfg: Config, model, engine):
        self.cfg, self.model, self.engine = cfg, model, engine
        self.module = engine
        self._loss = None

    def zero_grad(self) -> None:  # the engine zeroes its gradients in its step
        pass

    def backward(self, loss: torch.Tensor, scale: float) -> None:
        """Kept for `step`: the engine's backward reduces the gradients, and it runs only once all ranks agree."""
        self._loss = loss

    def step(self, totals: dict, agree: Agree) -> tuple[dist_utils.Agreement, bool, float]:
        loss, self._loss = self._loss, None
        agreement = agree(torch.stack(_finite(totals.values())).all(), totals)
        applied, grad_norm = agreement.finite, float("nan")
        if applied:
            self.engine.backward(loss)
            self.engine.step()
            grad_norm = float(self.engine.get_global_grad_norm() or 0.0)
            applied = bool(getattr(self.engine, "was_step_applied", lambda: True)())
        return agreement, applied, grad_norm

    def tensors(self) -> dict:
        return {}

    def native(self) -> "DeepSpeedBackend":
        return self

    def save(self, directory: Path) -> None:
        self.engine.save_checkpoint(str(directory / "deepspeed"), tag="state", save_latest=False,
                                    exclude_frozen_parameters=True)

    def load(self, directory: Path) -> None:
        self.engine.load_checkpoint(str(directory / "deepspeed"), tag="state", load_optimizer_states=True,
                                    load_lr_scheduler_states=False, load_module_strict=False)

    def full_weights(self) -> dict[str, torch.Tensor]:
        # ZeRO-2 keeps whole parameters on every rank; ZeRO-3 would gather them.
        return {k: v.detach().float().cpu() for k, v in self.model.trainable_state_dict().items()}


def make(cfg: Config, model, opt: torch.optim.Optimizer, *, parallelism: str, accelerator=None):
    """The backend of `parallelism` (fsdp | deepspeed | single) around a parallelized model and its AdamW."""
    if parallelism == "deepspeed":
        return DeepSpeedBackend(cfg, model, parallelize.init_deepspeed(model, opt, cfg, accelerator))
    return TorchBackend(cfg, model, opt)


Backend = TorchBackend | DeepSpeedBackend
