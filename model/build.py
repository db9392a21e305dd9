"""One way to build the model from its config: the frozen models, the conditioned model, the CLUB estimator.

Training, precompute, the export loader and the benchmark all build through here, so the frozen parts
are loaded, frozen and cast in one place:

- the frozen encoders (VAE, UMT5, CLIP) are frozen and cast to `model.backbone_dtype` on the device;
- the conditioned model copies the trainable parts from the backbone in float32 (master weights), then
  the backbone alone is cast down (keeping Wan's float32 modules, `cast_frozen`);
- parallelism (activation checkpointing, compile, FSDP2 / DeepSpeed) is applied afterwards, by
  model/parallelize.py.
"""

from __future__ import annotations

import hashlib

import torch

from core.config import ClubConfig, ModelConfig
from core.config_io import ConfigError
from model.club import CLUBEstimator
from model.conditioned import ConditionedVACE
from model.frozen import FrozenModels, build_frozen, cast_frozen, freeze


# The model settings the frozen models (backbone, text and image encoders) are built from: what they are.
FROZEN_SETTINGS = ("preset", "pretrained", "pretrained_revision", "image_encoder", "image_encoder_revision",
                   "image_processor", "max_text_len", "seed")


def frozen_models(m: ModelConfig, device: torch.device, *,
                  encoders: bool = True) -> tuple[torch.nn.Module, FrozenModels]:
    """(backbone in float32 on the CPU, frozen encoders frozen and cast on `device`); without `encoders`
    only the backbone is loaded (training from precomputed shards)."""
    backbone, frozen = build_frozen(**{k: getattr(m, k) for k in FROZEN_SETTINGS}, encoders=encoders)
    for module in frozen.modules().values():
        freeze(module)
    frozen.to(device=device, dtype=getattr(torch, m.backbone_dtype))
    return backbone, frozen


def conditioned_model(m: ModelConfig, backbone: torch.nn.Module, frozen: FrozenModels,
                      device: torch.device) -> ConditionedVACE:
    """The conditioned model around `backbone`: trainable parts float32, the backbone cast to its dtype."""
    model = ConditionedVACE(backbone, text_dim=frozen.text_dim, image_dim=frozen.image_dim, embed_dim=m.embed_dim,
                            encoder_heads=m.encoder_heads, num_cond_tokens=m.num_cond_tokens, vace_scale=m.vace_scale,
                            injection=m.injection)
    if m.attention_backend:
        try:
            model.set_attention_backend(m.attention_backend)
        except ValueError as e:
            raise ConfigError(f"model.attention_backend: {e}") from None
    cast_frozen(model.backbone, getattr(torch, m.backbone_dtype))
    return model.to(device)


def build(m: ModelConfig, device: torch.device, *, encoders: bool = True) -> tuple[ConditionedVACE, FrozenModels]:
    """The conditioned model and the frozen encoders of a model config (not loaded without `encoders`)."""
    backbone, frozen = frozen_models(m, device, encoders=encoders)
    return conditioned_model(m, backbone, frozen, device), frozen


def club_estimator(m: ModelConfig, c: ClubConfig) -> CLUBEstimator:
    """The CLUB estimator q(z_emb | z_task) of a config (float32, on the CPU)."""
    return CLUBEstimator(x_dim=m.embed_dim, y_dim=m.embed_dim, hidden_dim=c.hidden_dim, standardize=c.standardize)


def weights_hash(module: torch.nn.Module) -> str:
    """sha256 of a module's weights (names, shapes and values, in name order), the backbone's identity in an export.

    Values are hashed as bfloat16, so that the same published weights give the same hash whether the backbone
    was loaded in float32 or cast to bfloat16 for training (Wan keeps some modules float32 in a bf16
    backbone); backbones that differ only below bfloat16's precision hash alike.
    """
    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        t = tensor.detach()
        if t.is_floating_point():
            t = t.to(torch.bfloat16)
        t = t.cpu().contiguous()
        digest.update(f"{name}:{list(t.shape)}:{str(t.dtype).removeprefix('torch.')};".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return "sha256:" + digest.hexdigest()
