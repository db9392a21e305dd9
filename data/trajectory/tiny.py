"""Tiny random-weight twins of the three models, in their published on-disk layout.

The real classes (`GroundingDinoForObjectDetection` with a BERT text tower and a Swin backbone,
`Sam2VideoModel`, `DepthAnythingForDepthEstimation` on DINOv2) at a few thousand to a few hundred
thousand parameters, seeded, with a word-level BERT-style tokenizer built in code, saved with
`save_pretrained` so that the pipeline loads them through the same `from_pretrained` path as real
checkpoints. Nothing is downloaded. Their outputs are arbitrary (random weights): they exercise the
code paths and the shapes, not the accuracy.

    python -m data.trajectory.tiny --out DIR     # writes DIR/grounding-dino, DIR/sam2, DIR/depth-anything
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors

IMAGE_SIZE = 64  # SAM2 input side (a multiple of 16); Grounding DINO sees twice that (its 4th level needs 2x2)
# Grounding DINO hard-codes BERT's ids of [CLS], [SEP], "." and "?" (modeling_grounding_dino.SPECIAL_TOKENS).
BERT_IDS = {"[PAD]": 0, "[UNK]": 100, "[CLS]": 101, "[SEP]": 102, "[MASK]": 103, ".": 1012, "?": 1029}
WORDS = ("a an the red green blue yellow black white box block cube nut can cup bottle bowl plate lid towel ball "
         "object hand hands robot gripper arm pick up push rotate carry lift move place put").split()


def tiny_bert_tokenizer():
    """A BERT-style word-level tokenizer with BERT's special-token ids (the rest of 0..1029 unused)."""
    from transformers import PreTrainedTokenizerFast

    vocab = {f"[unused{i}]": i for i in range(max(BERT_IDS.values()) + 1) if i not in BERT_IDS.values()}
    vocab.update(BERT_IDS)
    for word in WORDS:
        vocab.setdefault(word, len(vocab))
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="[UNK]"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.BertPreTokenizer()
    tok.post_processor = processors.TemplateProcessing(
        single="[CLS] $A [SEP]", pair="[CLS] $A [SEP] $B:1 [SEP]:1", special_tokens=[("[CLS]", 101), ("[SEP]", 102)])
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="[PAD]", unk_token="[UNK]", cls_token="[CLS]",
                                   sep_token="[SEP]", mask_token="[MASK]",
                                   model_input_names=["input_ids", "token_type_ids", "attention_mask"])


def save_grounding_dino(path: Path, *, seed: int = 0) -> Path:
    from transformers import (GroundingDinoConfig, GroundingDinoForObjectDetection, GroundingDinoImageProcessorPil,
                              GroundingDinoProcessor, SwinConfig)

    tokenizer = tiny_bert_tokenizer()
    config = GroundingDinoConfig(
        d_model=32, encoder_layers=1, decoder_layers=2, encoder_attention_heads=2, decoder_attention_heads=2,
        encoder_ffn_dim=32, decoder_ffn_dim=32, num_queries=10, num_feature_levels=4, encoder_n_points=2,
        decoder_n_points=2, max_text_len=32, use_timm_backbone=False,
        backbone_config=SwinConfig(window_size=7, embed_dim=8, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1],
                                   image_size=IMAGE_SIZE, out_indices=[2, 3, 4]),
        text_config=dict(model_type="bert", hidden_size=16, num_hidden_layers=1, num_attention_heads=2,
                         intermediate_size=16, max_position_embeddings=64, vocab_size=len(tokenizer)))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = GroundingDinoForObjectDetection(config).eval()
    model.save_pretrained(path)
    image_processor = GroundingDinoImageProcessorPil(size={"shortest_edge": 2 * IMAGE_SIZE,
                                                           "longest_edge": 3 * IMAGE_SIZE})
    GroundingDinoProcessor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(path)
    return path


def save_sam2(path: Path, *, seed: int = 0) -> Path:
    from transformers import Sam2VideoConfig, Sam2VideoMaskDecoderConfig, Sam2VideoModel, Sam2VideoPromptEncoderConfig

    s = IMAGE_SIZE
    vision = dict(
        model_type="sam2_vision_model", fpn_hidden_size=128, backbone_channel_list=[64, 32, 16, 8],
        backbone_feature_sizes=[[s // 4, s // 4], [s // 8, s // 8], [s // 16, s // 16]],
        backbone_config=dict(model_type="sam2_hiera_det_model", hidden_size=8, num_attention_heads=1, image_size=[s, s],
                             blocks_per_stage=[1, 1, 2, 1], embed_dim_per_stage=[8, 16, 32, 64],
                             num_attention_heads_per_stage=[1, 1, 1, 1], window_size_per_stage=[4, 2, 2, 1],
                             global_attention_blocks=[3], window_positional_embedding_background_size=[2, 2]))
    # The memory width stays 64 (the memory attention hard-codes kv_in_dim=64) and the model width is a larger
    # multiple of it (transformers 5.27 mis-shapes the object pointers when the two are equal). The sub-configs
    # are passed built: transformers 5.17.0 builds a mask decoder dict as a prompt encoder config (track.py).
    config = Sam2VideoConfig(
        vision_config=vision, image_size=s,
        prompt_encoder_config=Sam2VideoPromptEncoderConfig(hidden_size=128, image_size=s, patch_size=16,
                                                           mask_input_channels=4),
        mask_decoder_config=Sam2VideoMaskDecoderConfig(hidden_size=128, mlp_dim=32, num_attention_heads=2,
                                                       iou_head_hidden_dim=16),
        memory_attention_hidden_size=128, memory_attention_num_layers=1, memory_attention_feed_forward_hidden_size=32,
        memory_attention_rope_feat_sizes=[s // 16, s // 16], memory_encoder_hidden_size=128,
        memory_encoder_output_channels=64, mask_downsampler_embed_dim=128, memory_fuser_embed_dim=128,
        memory_fuser_intermediate_dim=32, num_maskmem=3, max_object_pointers_in_encoder=4)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Sam2VideoModel(config).eval()
    model.save_pretrained(path)
    return path


def save_depth_anything(path: Path, *, seed: int = 0) -> Path:
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessorPil

    config = DepthAnythingConfig(
        backbone_config=Dinov2Config(image_size=28, patch_size=14, hidden_size=8, num_hidden_layers=2,
                                     num_attention_heads=2, intermediate_size=16, out_indices=[1, 2],
                                     reshape_hidden_states=False),
        reassemble_hidden_size=8, patch_size=14, neck_hidden_sizes=[4, 4], fusion_hidden_size=8, head_hidden_size=8)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = DepthAnythingForDepthEstimation(config).eval()
    model.save_pretrained(path)
    DPTImageProcessorPil(size={"height": 28, "width": 28}, keep_aspect_ratio=True, ensure_multiple_of=14,
                         do_pad=False).save_pretrained(path)
    return path


def save_tiny_models(root: str | Path, *, seed: int = 0) -> dict[str, Path]:
    """Write the three tiny models under root; returns {config section: model directory}."""
    root = Path(root)
    return {"detection": save_grounding_dino(root / "grounding-dino", seed=seed),
            "tracking": save_sam2(root / "sam2", seed=seed),
            "depth": save_depth_anything(root / "depth-anything", seed=seed)}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Write tiny random-weight Grounding DINO, SAM2 and Depth Anything.")
    parser.add_argument("--out", required=True)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    paths = save_tiny_models(args.out, seed=args.seed)
    print(" ".join(f"{section}.model={path}" for section, path in paths.items()))
