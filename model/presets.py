"""Model presets: the real Wan2.1-VACE-1.3B dimensions and a `tiny` twin built from the same classes.

The tiny preset is what the tests and the demo run: every frozen part is the real class
(`WanVACETransformer3DModel`, `AutoencoderKLWan`, `UMT5EncoderModel`, `CLIPVisionModel`), only
small, with seeded random weights and a word-level tokenizer built in code, so that nothing is
downloaded. `save_tiny_pretrained` writes it in the published on-disk layout (a diffusers
directory with transformer/, vae/, text_encoder/, tokenizer/, and a separate CLIPVisionModel
directory), which is how the tests exercise the same loading path users take with real weights.
"""

from __future__ import annotations

from pathlib import Path

import torch
from diffusers import AutoencoderKLWan, WanVACETransformer3DModel
from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors
from transformers import (
    CLIPVisionConfig,
    CLIPVisionModel,
    PreTrainedTokenizerFast,
    UMT5Config,
    UMT5EncoderModel,
)

try:  # transformers >= 5: the PIL/numpy processor (same pixels with or without torchvision)
    from transformers import CLIPImageProcessorPil as CLIPImageProcessor
except ImportError:  # transformers 4.x: CLIPImageProcessor is that processor
    from transformers import CLIPImageProcessor

from core.config import PRESETS, REAL_PRESET, SYNTHETIC_PRESET, TINY_PRESET  # noqa: F401 (re-exported)

# Wan-AI/Wan2.1-VACE-1.3B-diffusers transformer/config.json.
WAN_VACE_1_3B = dict(
    patch_size=(1, 2, 2),
    num_attention_heads=12,
    attention_head_dim=128,
    in_channels=16,
    out_channels=16,
    text_dim=4096,
    freq_dim=256,
    ffn_dim=8960,
    num_layers=30,
    cross_attn_norm=True,
    qk_norm="rms_norm_across_heads",
    eps=1e-6,
    image_dim=None,
    added_kv_proj_dim=None,
    rope_max_seq_len=1024,
    vace_layers=list(range(0, 30, 2)),
    vace_in_channels=96,
)

# Same structure, small widths. z_dim stays 16 so the VACE context keeps its 96 channels
# (16 inactive + 16 reactive + 64 mask), exactly as in the real model.
TINY_TRANSFORMER = dict(
    WAN_VACE_1_3B,
    num_attention_heads=2,
    attention_head_dim=16,
    text_dim=32,
    freq_dim=32,
    ffn_dim=64,
    num_layers=4,
    rope_max_seq_len=64,
    vace_layers=[0, 2],
)
TINY_VAE = dict(base_dim=8, z_dim=16, dim_mult=[1, 1, 1, 1], num_res_blocks=1, temperal_downsample=[False, True, True])
TINY_CLIP = dict(
    hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2, image_size=32, patch_size=8
)
TINY_MAX_TEXT_LEN = 16
REAL_MAX_TEXT_LEN = 512  # Wan's training length for UMT5 prompts

# The synthetic benchmark's backbone (bench/backbone/ pretrains it; its weights are a directory in the published
# layout, loaded through model.pretrained): Wan2.1-VACE's structure at a width that learns the synthetic world on a
# CPU. 64x64 clips give 8x8 latents, 4x4 tokens a frame: the agent (its dilated mask ~9% of the frame) spans
# several tokens. The text and image encoders are the tiny preset's, frozen and random, as UMT5 and CLIP are frozen.
SYNTHETIC_TRANSFORMER = dict(
    WAN_VACE_1_3B,
    num_attention_heads=4,
    attention_head_dim=32,
    text_dim=TINY_TRANSFORMER["text_dim"],
    freq_dim=64,
    ffn_dim=512,
    num_layers=6,
    rope_max_seq_len=64,
    vace_layers=[0, 2, 4],
)
SYNTHETIC_VAE = dict(base_dim=24, z_dim=16, dim_mult=[1, 2, 2, 2], num_res_blocks=1,
                     temperal_downsample=[False, True, True])

TRANSFORMERS = {REAL_PRESET: WAN_VACE_1_3B, TINY_PRESET: TINY_TRANSFORMER, SYNTHETIC_PRESET: SYNTHETIC_TRANSFORMER}
MAX_TEXT_LEN = {REAL_PRESET: REAL_MAX_TEXT_LEN, TINY_PRESET: TINY_MAX_TEXT_LEN, SYNTHETIC_PRESET: TINY_MAX_TEXT_LEN}


def transformer_config(preset: str) -> dict:
    """The backbone dimensions of a preset (transformer/config.json's structural fields)."""
    return TRANSFORMERS[preset]

# A closed vocabulary for the tiny tokenizer: manipulation prompts of the synthetic set and PH2D-like
# descriptions. Unknown words map to <unk>; ids 0/1/2 match UMT5's pad/eos/unk.
_TINY_WORDS = (
    "a an the to of on in into onto from with and or up down left right forward backward over under "
    "pick picking place placing put push pushing pull pulling lift lifting rotate rotating turn turning "
    "carry carrying move moving slide sliding grasp grasping hold holding open close pour pouring drop "
    "stack insert shelf table box block cube cup bottle bowl plate can lid drawer towel ball toy object "
    "red green blue yellow black white orange purple grey gray small large plastic arc along in place "
    "hand robot gripper arm human it its then back across around side top bottom"
).split()


def tiny_tokenizer() -> PreTrainedTokenizerFast:
    vocab = {"<pad>": 0, "</s>": 1, "<unk>": 2}
    for word in _TINY_WORDS:
        vocab.setdefault(word, len(vocab))
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="</s>", unk_token="<unk>")


def tiny_components(*, seed: int = 0) -> dict:
    """The tiny preset in memory: every part of a Wan2.1-VACE directory plus a CLIP vision tower."""
    tokenizer = tiny_tokenizer()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        transformer = WanVACETransformer3DModel(**TINY_TRANSFORMER)
        vae = AutoencoderKLWan(**TINY_VAE)
        text_encoder = UMT5EncoderModel(
            UMT5Config(
                vocab_size=len(tokenizer),
                d_model=TINY_TRANSFORMER["text_dim"],
                d_kv=8,
                d_ff=64,
                num_layers=2,
                num_heads=4,
                relative_attention_num_buckets=8,
            )
        )
        image_encoder = CLIPVisionModel(CLIPVisionConfig(**TINY_CLIP))
    size = TINY_CLIP["image_size"]
    image_processor = CLIPImageProcessor(size={"shortest_edge": size}, crop_size={"height": size, "width": size})
    return dict(
        transformer=transformer.eval(),
        vae=vae.eval(),
        text_encoder=text_encoder.eval(),
        tokenizer=tokenizer,
        image_encoder=image_encoder.eval(),
        image_processor=image_processor,
    )


def save_tiny_pretrained(root: str | Path, *, seed: int = 0) -> tuple[Path, Path]:
    """Write the tiny preset as <root>/wan (diffusers layout) and <root>/clip; return both paths."""
    root = Path(root)
    parts = tiny_components(seed=seed)
    wan, clip = root / "wan", root / "clip"
    parts["transformer"].save_pretrained(wan / "transformer")
    parts["vae"].save_pretrained(wan / "vae")
    parts["text_encoder"].save_pretrained(wan / "text_encoder")
    parts["tokenizer"].save_pretrained(wan / "tokenizer")
    parts["image_encoder"].save_pretrained(clip)
    parts["image_processor"].save_pretrained(clip)
    return wan, clip


# The published repositories the tiny twins are laid out as (their model_index.json, as diffusers writes it).
VACE_REPO, I2V_REPO = "Wan2.1-VACE-1.3B-diffusers", "Wan2.1-I2V-14B-480P-Diffusers"
VACE_INDEX = {"_class_name": "WanVACEPipeline", "_diffusers_version": "0.35.0.dev0",
              "scheduler": ["diffusers", "UniPCMultistepScheduler"],
              "text_encoder": ["transformers", "UMT5EncoderModel"],
              "tokenizer": ["transformers", "PreTrainedTokenizerFast"],  # T5TokenizerFast in the published one
              "transformer": ["diffusers", "WanVACETransformer3DModel"], "vae": ["diffusers", "AutoencoderKLWan"]}
I2V_INDEX = {"_class_name": "WanImageToVideoPipeline", "_diffusers_version": "0.33.0.dev0",
             "image_encoder": ["transformers", "CLIPVisionModel"],
             "image_processor": ["transformers", "CLIPImageProcessor"],
             "scheduler": ["diffusers", "UniPCMultistepScheduler"],
             "text_encoder": ["transformers", "UMT5EncoderModel"],
             "tokenizer": ["transformers", "T5TokenizerFast"], "transformer": ["diffusers", "WanTransformer3DModel"],
             "vae": ["diffusers", "AutoencoderKLWan"]}


def save_tiny_published(root: str | Path, *, seed: int = 0) -> tuple[Path, Path]:
    """Write the tiny preset as the published repositories are laid out: <root>/Wan2.1-VACE-1.3B-diffusers
    (model_index.json, transformer/, vae/, text_encoder/, tokenizer/, scheduler/) and
    <root>/Wan2.1-I2V-14B-480P-Diffusers with its CLIP as two sibling folders, image_encoder/ (CLIPVisionModel)
    and image_processor/ (preprocessor_config.json), as diffusers' WanImageToVideoPipeline has them (its
    14B transformer, VAE and text encoder are left out). Returns both roots."""
    import json

    from diffusers import UniPCMultistepScheduler

    root = Path(root)
    parts = tiny_components(seed=seed)
    vace, i2v = root / VACE_REPO, root / I2V_REPO
    for name in ("transformer", "vae", "text_encoder", "tokenizer"):
        parts[name].save_pretrained(vace / name)
    UniPCMultistepScheduler(prediction_type="flow_prediction", use_flow_sigmas=True, flow_shift=3.0).save_pretrained(
        vace / "scheduler")
    parts["image_encoder"].save_pretrained(i2v / "image_encoder")
    parts["image_processor"].save_pretrained(i2v / "image_processor")
    for folder, index in ((vace, VACE_INDEX), (i2v, I2V_INDEX)):
        (folder / "model_index.json").write_text(json.dumps(index, indent=2) + "\n")
    return vace, i2v


def random_backbone(preset: str = REAL_PRESET, device: str | torch.device = "meta") -> WanVACETransformer3DModel:
    """The backbone at a preset's dimensions with random weights made on `device` (no download); on `meta`
    nothing is allocated (parameter counts, FLOPs, FSDP plans)."""
    config = transformer_config(preset)
    with torch.device(device):
        return WanVACETransformer3DModel(**config)


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="Write the tiny preset in the published on-disk layout.")
    parser.add_argument("--out", required=True, help=f"directory to create (gets wan/ and clip/, or with --published "
                                                     f"{VACE_REPO}/ and {I2V_REPO}/)")
    parser.add_argument("--published", action="store_true", help="lay it out as the published repositories are")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    save = save_tiny_published if args.published else save_tiny_pretrained
    wan_dir, clip_dir = save(args.out, seed=args.seed)
    print(f"model.preset=tiny model.pretrained={wan_dir} model.image_encoder={clip_dir}")
