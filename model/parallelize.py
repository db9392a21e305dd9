"""Parallelism of the conditioned model, applied in one place and one order (torchtitan's):
activation checkpointing -> compile -> cast of the frozen backbone -> FSDP2 or DeepSpeed.

- FSDP2: `fully_shard` on each adapter block and each decoupled cross-attention, then on the VACE patch
  embedding, the condition tokens and each encoder, then one root that ignores the frozen backbone.
  Parameters stay float32 (master weights; AdamW state is float32 too); on CUDA the compute copies are
  bf16 and gradients are reduced in float32 (`MixedPrecisionPolicy(bf16, fp32)`). accelerate's FSDP
  plugin does not apply on CPU, so this function of our own is what lets the CPU tests run the same
  sharding code as the GPUs.
- The frozen backbone is not sharded: it is replicated in bf16, has no gradients and no optimizer state.
- DeepSpeed ZeRO wraps the model and its AdamW (`init_deepspeed`); the CLUB estimator stays outside.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
from torch import nn

from core import distributed as dist_utils
from core.config import ModelConfig

def parallelize(model: nn.Module, m: ModelConfig, *, device: torch.device, fsdp: bool, bf16_compute: bool) -> nn.Module:
    """Apply `model.activation_checkpointing`, `model.compile` and (with `fsdp`, in a process group) FSDP2
    to a ConditionedVACE in place, in that order."""
    model.activation_checkpointing = m.activation_checkpointing
    if m.compile:
        model.compile_blocks()
    if fsdp and dist_utils.is_distributed():
        fully_shard_model(model, device=device, bf16_compute=bf16_compute)
    return model


def fully_shard_model(model: nn.Module, *, device: torch.device, bf16_compute: bool) -> nn.Module:
    """FSDP2 over the trainable parts of a ConditionedVACE (see the module doc)."""
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    mesh = dist.device_mesh.init_device_mesh(device.type, (dist.get_world_size(),))
    policy = MixedPrecisionPolicy(
        param_dtype=torch.bfloat16 if bf16_compute else torch.float32, reduce_dtype=torch.float32
    )
    # Each adapter block and each decoupled cross-attention is a unit (the cross-attention is called
    # from inside its block's forward, so it gathers and reshards within it); then the small parts.
    units = [m for pair in zip(model.cond_attn, model.vace_blocks) for m in pair]
    units += [model.vace_patch_embedding, model.cond_tokens, model.task_encoder, model.embodiment_encoder]
    for unit in units:
        fully_shard(unit, mesh=mesh, mp_policy=policy, reshard_after_forward=True)
    # One root over them all, owning no parameters of its own (the frozen backbone is ignored: replicated),
    # so that forward, backward and their collectives run in one order on every rank. Without it each
    # unit would be a root of its own and the ranks' backward collectives could interleave differently.
    fully_shard(model, mesh=mesh, mp_policy=policy, ignored_params=set(model.backbone.parameters()))
    return model



def init_deepspeed(model: nn.Module, optimizer: torch.optim.Optimizer, cfg, accelerator):
    """Wrap the conditioned model and its AdamW in a DeepSpeed ZeRO engine (stage 2 unless the launch
    config's DeepSpeed plugin says otherwise). Only the trainable parameters are in the optimizer; the
    frozen backbone rides along in the module. The CLUB estimator stays outside (replicated, see above),
    which is what keeps its own optimizer. Its checkpoints resume on the same number of ranks only (FSDP2's
    resume on any)."""
    import deepspeed

    plugin = getattr(accelerator.state, "deepspeed_plugin", None)
    stage = int(getattr(plugin, "zero_stage", None) or 2)
    bf16 = accelerator.device.type == "cuda" and cfg.model.backbone_dtype == "bfloat16"
    config = {
        "train_micro_batch_size_per_gpu": cfg.data.batch_size,
        "gradient_accumulation_steps": 1,
        "gradient_clipping": cfg.optim.grad_clip if cfg.optim.grad_clip > 0 else 0.0,
        # Not elastic: DeepSpeed's elastic ZeRO-1/2 restore asserts a "step" in the param groups, which
        # torch's AdamW keeps per parameter; a DeepSpeed checkpoint resumes on the same number of ranks.
        "zero_optimization": {"stage": stage, "elastic_checkpoint": False,
                              "overlap_comm": accelerator.device.type == "cuda"},
        "bf16": {"enabled": bf16},
        "steps_per_print": 10**12,
        "wall_clock_breakdown": False,
    }
    engine, _, _, _ = deepspeed.initialize(model=model, optimizer=optimizer, config=config,
                                           dist_init_required=False)
    return engine
