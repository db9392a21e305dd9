"""Export format for inference packages, and the loader that rebuilds the model from it.

An export is a directory:
    model.safetensors   trainable weights of the conditioned model. The parts copied from VACE keep
                        diffusers' names (`vace_blocks.N.*`, `vace_patch_embedding.*`) and load into
                        a plain `WanVACETransformer3DModel`; the new parts sit under `cond_attn.*`,
                        `cond_tokens.*`, `task_encoder.*`, `embodiment_encoder.*`.
    club.safetensors    the CLUB estimator q(z_emb | z_task) (diagnostics: the MI bound).
    config.json         format version, the backbone (preset, path, its diffusers config), the image
                        encoder path, every dimension and setting needed to rebuild, training summary.
Written into a temporary sibling directory and renamed when complete, so a reader never sees half.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from train.club import CLUBEstimator
from train.frozen import FrozenModels, build_frozen, cast_frozen
from train.model import ConditionedVACE

FORMAT = "xembody-export"
FORMAT_VERSION = 1


def model_settings(model: ConditionedVACE) -> dict:
    """The constructor arguments of a ConditionedVACE, read back from the module."""
    return dict(
        text_dim=model.task_encoder.text.proj.in_features,
        image_dim=model.embodiment_encoder.encoder.proj.in_features,
        embed_dim=model.cond_tokens.task.in_features,
        encoder_heads=model.task_encoder.text.layer.self_attn.num_heads,
        num_cond_tokens=model.cond_tokens.num_tokens,
        vace_scale=model.vace_scale,
    )


def _public_config(config) -> dict:
    """A diffusers config without its private entries (`_name_or_path`, `_class_name`, ...), JSON-ready."""
    return json.loads(json.dumps({k: v for k, v in dict(config).items() if not k.startswith("_")}, default=list))


def write_export(
    out_dir: str | Path,
    *,
    model: ConditionedVACE,
    club: CLUBEstimator,
    backbone: dict,
    training: dict,
) -> Path:
    """Write an export; `backbone` holds preset, pretrained, image_encoder, seed, max_text_len."""
    out_dir = Path(out_dir)
    tmp = out_dir.with_name(out_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    weights = {k: v.detach().float().contiguous().cpu() for k, v in model.trainable_state_dict().items()}
    save_file(weights, tmp / "model.safetensors", metadata={"format": FORMAT})
    club_weights = {k: v.detach().float().contiguous().cpu() for k, v in club.state_dict().items()}
    save_file(club_weights, tmp / "club.safetensors", metadata={"format": FORMAT})
    config = dict(
        format=FORMAT,
        format_version=FORMAT_VERSION,
        backbone=dict(backbone, transformer_config=_public_config(model.backbone.config)),
        model=model_settings(model),
        club=dict(x_dim=club.mu[0].in_features, y_dim=club.mu[-1].out_features, hidden_dim=club.mu[0].out_features),
        training=training,
    )
    (tmp / "config.json").write_text(json.dumps(config, indent=2, default=str))
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)
    return out_dir


def read_export_config(export_dir: str | Path) -> dict:
    path = Path(export_dir) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{export_dir}: not an export (no config.json)")
    config = json.loads(path.read_text())
    if config.get("format") != FORMAT:
        raise ValueError(f"{path}: format {config.get('format')!r} is not {FORMAT!r}")
    if config.get("format_version", 0) > FORMAT_VERSION:
        raise ValueError(f"{path}: format_version {config['format_version']} is newer than this package reads")
    return config


def load_export(
    export_dir: str | Path,
    *,
    pretrained: str | None = None,
    image_encoder: str | None = None,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
) -> tuple[ConditionedVACE, CLUBEstimator, FrozenModels]:
    """Rebuild (conditioned model, CLUB estimator, frozen encoders) from an export plus the backbone.

    `pretrained` / `image_encoder` default to the paths recorded at export time; a tiny-preset export
    rebuilds its backbone from the recorded seed.
    """
    export_dir = Path(export_dir)
    config = read_export_config(export_dir)
    bb = config["backbone"]
    backbone, frozen = build_frozen(
        preset=bb["preset"],
        pretrained=pretrained or bb.get("pretrained"),
        image_encoder=image_encoder or bb.get("image_encoder"),
        max_text_len=bb.get("max_text_len"),
        seed=bb.get("seed", 0),
    )
    expected, actual = bb["transformer_config"], _public_config(backbone.config)
    diff = sorted(k for k in expected.keys() | actual.keys() if expected.get(k) != actual.get(k))
    if diff:
        raise ValueError(f"{export_dir}: the backbone differs from the one trained against in {diff}")
    model = ConditionedVACE(backbone, **config["model"])
    weights = load_file(export_dir / "model.safetensors")
    expected_keys = set(model.trainable_state_dict())
    missing, unexpected = sorted(expected_keys - set(weights)), sorted(set(weights) - expected_keys)
    if missing or unexpected:
        raise ValueError(f"{export_dir}/model.safetensors: missing {missing[:5]}, unexpected {unexpected[:5]}")
    model.load_state_dict(weights, strict=False)
    club = CLUBEstimator(**config["club"])
    club.load_state_dict(load_file(export_dir / "club.safetensors"))
    cast_frozen(model.backbone, dtype)
    frozen.to(device=device, dtype=dtype)
    return model.to(device), club.to(device), frozen
