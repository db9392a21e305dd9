"""Model repositories laid out as they are published, and a hub cache written as `snapshot_download` writes it.

- `real_config_layout`: Wan2.1-VACE-1.3B-diffusers and Wan2.1-I2V-14B-480P-Diffusers (image_encoder/ +
  image_processor/) with the published configs at the real dimensions and *placeholder* weight files (bytes
  that no loader accepts): what a dry run reads, and proof that it reads no weight.
- `into_hub_cache`: a folder copied into HF_HOME/hub as huggingface_hub leaves a download:
  models--ORG--NAME/blobs/<sha256>, snapshots/<commit>/<path> -> ../../blobs/<sha256> (relative symlinks),
  refs/main holding the commit.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

from model import presets

PLACEHOLDER = b"placeholder weights: a dry run must never open this file\n"


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")


def _real_transformer(folder: Path) -> None:
    config = {"_class_name": "WanVACETransformer3DModel", "_diffusers_version": "0.35.0.dev0",
              **{k: list(v) if isinstance(v, tuple) else v for k, v in presets.WAN_VACE_1_3B.items()},
              "pos_embed_seq_len": None}
    _write_json(folder / "config.json", config)
    (folder / "diffusion_pytorch_model-00001-of-00002.safetensors").write_bytes(PLACEHOLDER)
    (folder / "diffusion_pytorch_model-00002-of-00002.safetensors").write_bytes(PLACEHOLDER)


def _real_text_encoder(folder: Path) -> None:
    from transformers import UMT5Config

    UMT5Config(vocab_size=256384, d_model=4096, d_kv=64, d_ff=10240, num_layers=24, num_heads=64,
               relative_attention_num_buckets=32, relative_attention_max_distance=128, feed_forward_proj="gated-gelu",
               architectures=["UMT5EncoderModel"]).save_pretrained(folder)
    (folder / "model-00001-of-00005.safetensors").write_bytes(PLACEHOLDER)


def _real_clip(i2v: Path) -> None:
    from transformers import CLIPVisionConfig

    CLIPVisionConfig(hidden_size=1280, intermediate_size=5120, num_hidden_layers=32, num_attention_heads=16,
                     image_size=224, patch_size=14, projection_dim=1024, hidden_act="gelu",
                     architectures=["CLIPVisionModel"]).save_pretrained(i2v / "image_encoder")
    (i2v / "image_encoder" / "model.safetensors").write_bytes(PLACEHOLDER)
    presets.CLIPImageProcessor(size={"shortest_edge": 224}, crop_size={"height": 224, "width": 224}).save_pretrained(
        i2v / "image_processor")


def real_config_layout(root: Path) -> tuple[Path, Path]:
    """Both published repositories at the real dimensions, configs only (placeholder weights); their roots."""
    from diffusers import UniPCMultistepScheduler

    vace, i2v = root / presets.VACE_REPO, root / presets.I2V_REPO
    _real_transformer(vace / "transformer")
    _real_vae(vace / "vae")
    _real_text_encoder(vace / "text_encoder")
    presets.tiny_tokenizer().save_pretrained(vace / "tokenizer")  # its files; the real one is UMT5's 256k vocabulary
    UniPCMultistepScheduler(prediction_type="flow_prediction", use_flow_sigmas=True, flow_shift=3.0).save_pretrained(
        vace / "scheduler")
    _real_clip(i2v)
    _write_json(vace / "model_index.json", presets.VACE_INDEX)
    _write_json(i2v / "model_index.json", presets.I2V_INDEX)
    return vace, i2v


def _real_vae(folder: Path) -> None:
    """AutoencoderKLWan's defaults are the published Wan2.1 VAE's config (written without building it)."""
    import inspect

    from diffusers import AutoencoderKLWan

    params = inspect.signature(AutoencoderKLWan.__init__).parameters
    _write_json(folder / "config.json", {"_class_name": "AutoencoderKLWan", "_diffusers_version": "0.35.0.dev0", **{
        k: p.default for k, p in params.items() if p.default is not inspect.Parameter.empty}})
    (folder / "diffusion_pytorch_model.safetensors").write_bytes(PLACEHOLDER)


def into_hub_cache(folder: Path, hf_home: Path, repo_id: str, *, commit: str | None = None,
                   ref: str = "main", not_fetched: dict[str, int] | None = None) -> Path:
    """Copy `folder` into HF_HOME/hub as a snapshot of `repo_id` (see the module doc); the snapshot directory.

    With `not_fetched` ({path in the repository: size}), the repository's tree listing is cached too, as
    huggingface_hub >= 2 caches it (trees/<commit>.json), naming files the download left out: a partial
    download, as `hf download ID --include ...` makes."""
    commit = commit or hashlib.sha1(repo_id.encode()).hexdigest()
    repo = hf_home / "hub" / f"models--{repo_id.replace('/', '--')}"
    snapshot = repo / "snapshots" / commit
    if not_fetched is not None:
        from huggingface_hub._tree_cache import TreeCacheEntry, write_tree_cache

        listed = {str(p.relative_to(folder)): p.stat().st_size for p in folder.rglob("*") if p.is_file()}
        write_tree_cache(str(repo), commit,
                         {path: TreeCacheEntry(size=size, blob_id=hashlib.sha1(path.encode()).hexdigest())
                          for path, size in {**listed, **not_fetched}.items()})
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        data = path.read_bytes()
        blob = repo / "blobs" / hashlib.sha256(data).hexdigest()
        blob.parent.mkdir(parents=True, exist_ok=True)
        blob.write_bytes(data)
        link = snapshot / path.relative_to(folder)
        link.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(os.path.relpath(blob, link.parent), link)
    (repo / "refs").mkdir(parents=True, exist_ok=True)
    (repo / "refs" / ref).write_text(commit)
    return snapshot


def copy_tree(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst
