"""Where the frozen models come from: model references resolved to directories and checked from their configs.

`checked_sources` turns the model config's references (local directories or hub ids, model/hub.py) into
the directories the loaders read, and checks everything that can be checked without reading a weight:

- `model.pretrained`: a diffusers Wan2.1-VACE directory (Wan-AI/Wan2.1-VACE-1.3B-diffusers: model_index.json,
  transformer/, vae/, text_encoder/, tokenizer/, scheduler/); transformer/, vae/ and text_encoder/ hold a
  config.json and weights, tokenizer/ its files;
- the backbone's dimensions (transformer/config.json) equal the preset's (model/presets.py), field by field,
  and the text encoder's width is the backbone's text_dim;
- `model.image_encoder`: a CLIPVisionModel directory with its own preprocessor_config.json, the
  image_encoder/ folder of a diffusers image-to-video pipeline (Wan-AI/Wan2.1-I2V-14B-480P-Diffusers keeps
  the processor in the sibling image_processor/), or that pipeline's root; `model.image_processor` overrides
  where the processor config is read from.

Every problem is a ConfigError of one line naming the key, the directory and what is wrong.
"""

from __future__ import annotations

import inspect
import json
from dataclasses import dataclass
from pathlib import Path

from core.config_io import ConfigError
from model import hub, presets

# What a run reads of each repository when it is fetched online (not the 14B transformer of an I2V repo).
VACE_FILES = ["model_index.json", "transformer/*", "vae/*", "text_encoder/*", "tokenizer/*", "scheduler/*"]
CLIP_FILES = ["config.json", "preprocessor_config.json", "model*.safetensors", "model.safetensors.index.json",
              "model_index.json", "image_encoder/*", "image_processor/*"]
PROCESSOR_CONFIG = "preprocessor_config.json"
WEIGHTS = ("*.safetensors", "*.bin")
TOKENIZER_FILES = ("tokenizer.json", "spiece.model", "tokenizer.model", "vocab.json")
# Fields of transformer/config.json that fix the backbone's structure and parameter shapes.
DIM_FIELDS = ("patch_size", "num_attention_heads", "attention_head_dim", "in_channels", "out_channels", "text_dim",
              "freq_dim", "ffn_dim", "num_layers", "cross_attn_norm", "qk_norm", "image_dim", "added_kv_proj_dim",
              "vace_layers", "vace_in_channels")
BACKBONE_CLASS = "WanVACETransformer3DModel"


@dataclass(frozen=True)
class Sources:
    """The directories the frozen models load from."""

    root: Path  # the diffusers Wan2.1-VACE directory
    image_encoder: Path  # a CLIPVisionModel directory (config.json + weights)
    image_processor: Path  # the directory holding preprocessor_config.json

    @property
    def transformer(self) -> Path:
        return self.root / "transformer"

    @property
    def vae(self) -> Path:
        return self.root / "vae"

    @property
    def text_encoder(self) -> Path:
        return self.root / "text_encoder"

    @property
    def tokenizer(self) -> Path:
        return self.root / "tokenizer"


def read_json(path: Path, what: str) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{what}: {path} is missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{what}: {path} is not readable JSON ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{what}: {path} is not a JSON object")
    return data


def _has_weights(folder: Path) -> bool:
    return any(any(folder.glob(pattern)) for pattern in WEIGHTS)


def check_vace_layout(root: Path, what: str = "model.pretrained") -> None:
    """The folders and files of a diffusers Wan2.1-VACE directory a run loads (no file is opened)."""
    for sub in ("transformer", "vae", "text_encoder", "tokenizer"):
        if not (root / sub).is_dir():
            raise ConfigError(f"{what}: {root} has no {sub}/ (a diffusers Wan2.1-VACE directory has transformer/, "
                              "vae/, text_encoder/, tokenizer/)")
    for sub in ("transformer", "vae", "text_encoder"):
        if not (root / sub / "config.json").is_file():
            raise ConfigError(f"{what}: {root / sub} has no config.json")
        if not _has_weights(root / sub):
            raise ConfigError(f"{what}: {root / sub} holds no weights ({' or '.join(WEIGHTS)})")
    if not any((root / "tokenizer" / name).is_file() for name in TOKENIZER_FILES):
        raise ConfigError(f"{what}: {root / 'tokenizer'} holds none of {', '.join(TOKENIZER_FILES)}")


def _normalise(value):
    return [_normalise(v) for v in value] if isinstance(value, (list, tuple)) else value


def check_backbone_dims(config: dict, preset: str, where: Path | str) -> None:
    """transformer/config.json against the preset's dimensions: one line naming every field that differs."""
    from diffusers import WanVACETransformer3DModel

    name = config.get("_class_name", BACKBONE_CLASS)
    if name != BACKBONE_CLASS:
        raise ConfigError(f"model.pretrained: {where} is a {name}, not a {BACKBONE_CLASS} (a Wan2.1-VACE backbone)")
    defaults = {k: p.default for k, p in inspect.signature(WanVACETransformer3DModel.__init__).parameters.items()
                if p.default is not inspect.Parameter.empty}
    expected = presets.transformer_config(preset)
    found = {**defaults, **config}
    wrong = [f"{k} {_normalise(found.get(k))!r} (preset {_normalise(expected[k])!r})" for k in DIM_FIELDS
             if _normalise(found.get(k)) != _normalise(expected[k])]
    if wrong:
        raise ConfigError(f"model.pretrained: {where} does not have the dimensions of model.preset={preset}: "
                          + "; ".join(wrong))


def backbone_config(root: Path, preset: str) -> dict:
    """transformer/config.json of a checked layout, its dimensions checked against the preset."""
    path = root / "transformer" / "config.json"
    config = read_json(path, "model.pretrained")
    check_backbone_dims(config, preset, path)
    return config


def clip_vision_config(encoder: Path) -> dict:
    """The vision config of a CLIP directory (a CLIPVisionModel's, or the vision part of a CLIPModel's)."""
    config = read_json(encoder / "config.json", "model.image_encoder")
    kind = config.get("model_type")
    if kind == "clip":
        return config.get("vision_config") or {}
    if kind != "clip_vision_model":
        raise ConfigError(f"model.image_encoder: {encoder / 'config.json'} is model_type {kind!r}, not a CLIP vision "
                          "model (clip_vision_model)")
    return config


def _encoder_dir(root: Path) -> Path:
    """The CLIPVisionModel folder of an image-encoder reference: itself, or its image_encoder/ (a pipeline root)."""
    for folder in (root, root / "image_encoder"):
        if (folder / "config.json").is_file():
            if not _has_weights(folder):
                raise ConfigError(f"model.image_encoder: {folder} holds no weights ({' or '.join(WEIGHTS)})")
            return folder
    raise ConfigError(f"model.image_encoder: {root} holds no CLIPVisionModel (config.json) nor an image_encoder/ "
                      "folder (a diffusers image-to-video pipeline)")


def _processor_dir(encoder: Path, override: str | None) -> Path:
    """Where preprocessor_config.json is: `model.image_processor`, else the encoder's folder or its sibling
    image_processor/ (diffusers' image-to-video layout)."""
    if override:
        given = hub.resolve(override, what="model.image_processor", allow_patterns=CLIP_FILES)
        for folder in (given, given / "image_processor"):
            if (folder / PROCESSOR_CONFIG).is_file():
                return folder
        raise ConfigError(f"model.image_processor: {given} holds no {PROCESSOR_CONFIG} (nor image_processor/)")
    near = (encoder, encoder.parent / "image_processor")
    for folder in near:
        if (folder / PROCESSOR_CONFIG).is_file():
            return folder
    raise ConfigError(f"model.image_encoder: no image processor config near {encoder}: no {PROCESSOR_CONFIG} in "
                      f"{near[0]} nor in {near[1]}; set model.image_processor to a CLIPImageProcessor directory")


def image_encoder_sources(ref: str, *, revision: str | None = None, processor: str | None = None) -> tuple[Path, Path]:
    """(CLIPVisionModel directory, image processor directory) of `model.image_encoder` (see the module doc)."""
    root = hub.resolve(ref, what="model.image_encoder", revision=revision, allow_patterns=CLIP_FILES)
    encoder = _encoder_dir(root)
    clip_vision_config(encoder)
    return encoder, _processor_dir(encoder, processor)


def checked_sources(*, preset: str, pretrained: str, image_encoder: str, image_processor: str | None = None,
                    pretrained_revision: str | None = None, image_encoder_revision: str | None = None) -> Sources:
    """The model config's references resolved to directories, their layout and the backbone's dimensions
    checked from the config files alone (no weight is read)."""
    root = hub.resolve(pretrained, what="model.pretrained", revision=pretrained_revision, allow_patterns=VACE_FILES)
    check_vace_layout(root)
    config = backbone_config(root, preset)
    text = read_json(root / "text_encoder" / "config.json", "model.pretrained")
    if text.get("d_model") != config.get("text_dim", presets.WAN_VACE_1_3B["text_dim"]):
        raise ConfigError(f"model.pretrained: text_encoder/ of {root} is d_model {text.get('d_model')}, the backbone "
                          f"reads text_dim {config.get('text_dim')}")
    encoder, processor = image_encoder_sources(image_encoder, revision=image_encoder_revision,
                                               processor=image_processor)
    return Sources(root=root, image_encoder=encoder, image_processor=processor)
