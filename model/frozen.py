"""The frozen models and what they compute: prompt features, CLIP patch features, video latents, VACE context.

Everything here runs under `torch.no_grad()` and follows the published recipes, so that the
backbone sees inputs the way it was trained to see them:
- prompts: UMT5 last hidden state, cut to each prompt's length and zero-padded to `max_text_len`
  (diffusers' `WanPipeline._get_t5_prompt_embeds`);
- images: CLIP vision tower, penultimate hidden state (Wan I2V), after the CLIP image processor; every image is
  first letterboxed (model/image_input.py: scaled to fit, padded black) to the processor's crop size, so no part of a
  non-square robot photo is cropped away and training's images (letterboxed at ingest, data/embodiment_image.py)
  and a raw photo at inference take the same path: bit for bit when the shards' image size is the crop size
  (224, data.ingest's default, for the real CLIP), else with one more resampling;
- video: `AutoencoderKLWan` posterior mode, normalised per channel with the VAE config's
  `latents_mean` / `latents_std` (diffusers' `WanVACEPipeline.prepare_video_latents`);
- VACE context: inactive = video * (1 - m), reactive = video * m, each VAE-encoded and
  normalised, mask binarised at 0.5, pixel-unshuffled 8x8 to 64 channels and resampled
  (nearest-exact) to the latent frame count: 96 channels (`prepare_masks`). The conditioning
  video has the agent removed (pixels set to 0, i.e. mid-grey), so the agent region is what the
  model must redraw.
"""

from __future__ import annotations

import html
import re
from dataclasses import dataclass

import ftfy
import torch
import torch.nn.functional as F
from diffusers import AutoencoderKLWan, WanVACETransformer3DModel
from transformers import AutoTokenizer, CLIPVisionModel, UMT5EncoderModel

from core.config_io import ConfigError
from model import presets, sources
from model.image_input import letterbox
from model.presets import CLIPImageProcessor
from model.sources import Sources


def _clean_prompt(text: str) -> str:
    # diffusers' Wan `prompt_clean`: ftfy, HTML unescaped twice, whitespace collapsed.
    text = html.unescape(html.unescape(ftfy.fix_text(text))).strip()
    return re.sub(r"\s+", " ", text).strip()


@dataclass
class FrozenModels:
    """The frozen encoders a training step needs besides the backbone.

    Training from precomputed shards needs none of them: then they are None (not loaded, so the GPUs do
    not hold UMT5-XXL) and only their output widths, `text_dim` and `image_dim`, are known.
    """

    vae: AutoencoderKLWan | None
    text_encoder: UMT5EncoderModel | None
    tokenizer: object
    image_encoder: CLIPVisionModel | None
    image_processor: CLIPImageProcessor | None
    max_text_len: int
    text_dim: int = 0
    image_dim: int = 0

    def __post_init__(self):
        if self.text_encoder is not None:
            self.text_dim = self.text_encoder.config.d_model
        if self.image_encoder is not None:
            self.image_dim = self.image_encoder.config.hidden_size

    @classmethod
    def widths_only(cls, *, text_dim: int, image_dim: int, max_text_len: int) -> "FrozenModels":
        """No encoders loaded, only their output widths (training from precomputed features, benchmarks)."""
        return cls(vae=None, text_encoder=None, tokenizer=None, image_encoder=None, image_processor=None,
                   max_text_len=max_text_len, text_dim=text_dim, image_dim=image_dim)

    @property
    def loaded(self) -> bool:
        return self.vae is not None

    def modules(self) -> dict[str, torch.nn.Module]:
        parts = {"vae": self.vae, "text_encoder": self.text_encoder, "image_encoder": self.image_encoder}
        return {k: v for k, v in parts.items() if v is not None}

    def to(self, device=None, dtype=None) -> "FrozenModels":
        for module in self.modules().values():
            module.to(device=device)
            if dtype is not None:
                cast_frozen(module, dtype)
        return self

    @property
    def device(self) -> torch.device:
        return next(self.vae.parameters()).device

    @property
    def latent_stride(self) -> tuple[int, int]:
        """(temporal, spatial) compression of the VAE."""
        return 2 ** sum(self.vae.temperal_downsample), 2 ** len(self.vae.temperal_downsample)

    @torch.no_grad()
    def encode_text(self, prompts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (features [B, L, text_dim] zero beyond each prompt, mask [B, L] bool)."""
        tokens = self.tokenizer(
            [_clean_prompt(p) for p in prompts],
            padding="max_length",
            max_length=self.max_text_len,
            truncation=True,
            add_special_tokens=True,
            return_attention_mask=True,
            return_tensors="pt",
        )
        device = self.text_encoder.device
        ids, mask = tokens.input_ids.to(device), tokens.attention_mask.to(device)
        hidden = self.text_encoder(ids, mask).last_hidden_state
        keep = mask.bool()
        return hidden * keep.unsqueeze(-1).to(hidden.dtype), keep

    @torch.no_grad()
    def encode_image(self, images_bhwc: torch.Tensor) -> torch.Tensor:
        """uint8 [B, h, w, 3] end-effector images -> CLIP patch features [B, N, D] (penultimate layer), each image
        letterboxed to the processor's crop size first (the module docstring). The channels are said to be last:
        the processor would guess channels-first for an image 3 or 4 pixels high."""
        side = int(self.image_processor.crop_size["height"])  # a dict, or transformers 5's SizeDict
        images = [letterbox(image, side) for image in images_bhwc.cpu().numpy()]
        pixels = self.image_processor(images=images, return_tensors="pt",
                                      input_data_format="channels_last").pixel_values
        pixels = pixels.to(self.image_encoder.device, self.image_encoder.dtype)
        return self.image_encoder(pixel_values=pixels, output_hidden_states=True).hidden_states[-2]

    def _latent_norm(self, device) -> tuple[torch.Tensor, torch.Tensor]:
        shape = (1, self.vae.config.z_dim, 1, 1, 1)
        mean = torch.tensor(self.vae.config.latents_mean, device=device, dtype=torch.float32).view(shape)
        inv_std = 1.0 / torch.tensor(self.vae.config.latents_std, device=device, dtype=torch.float32).view(shape)
        return mean, inv_std

    @torch.no_grad()
    def encode_video(self, video_bcthw: torch.Tensor) -> torch.Tensor:
        """Video in [-1, 1] -> normalised latents [B, 16, (T+3)//4, H/8, W/8] (float32)."""
        mean, inv_std = self._latent_norm(video_bcthw.device)
        latents = self.vae.encode(video_bcthw.to(self.vae.dtype)).latent_dist.mode()
        return (latents.float() - mean) * inv_std

    @torch.no_grad()
    def vace_context(self, video_bcthw: torch.Tensor, mask_b1thw: torch.Tensor) -> torch.Tensor:
        """VACE context [B, 96, T', H', W'] from a conditioning video in [-1, 1] and an agent mask."""
        mask = (mask_b1thw > 0.5).to(video_bcthw.dtype)
        inactive = self.encode_video(video_bcthw * (1 - mask))
        reactive = self.encode_video(video_bcthw * mask)
        return torch.cat([inactive, reactive, self.mask_latents(mask_b1thw)], dim=1)

    @torch.no_grad()
    def encoder_inputs(self, batch: dict, *, device: torch.device) -> dict[str, torch.Tensor]:
        """What the task and embodiment encoders read of a raw batch, without the VAE: text_features [B,L,D]
        + text_mask [B,L], image_features [B,N,D'], motion, objects."""
        if not self.loaded:
            raise RuntimeError("a raw batch, but the frozen encoders were not loaded (the shards were taken for "
                               "precomputed ones); a shard set must be all raw or all precomputed")
        text_features, text_mask = self.encode_text(batch["prompt"])
        return dict(text_features=text_features, text_mask=text_mask,
                    image_features=self.encode_image(batch["embodiment_image"]),
                    motion=batch["motion"].to(device), objects=batch["objects"].to(device))

    @torch.no_grad()
    def features(self, batch: dict, *, device: torch.device) -> dict[str, torch.Tensor]:
        """A raw batch (data.collate's format) -> what the conditioned model reads: latents [B,16,T',H',W'] (the
        reconstruction target), vace_context [B,96,T',H',W'] and the encoders' inputs (`encoder_inputs`)."""
        encoders = self.encoder_inputs(batch, device=device)
        video, mask = pixels(batch, device=device, dtype=self.vae.dtype)
        return dict(latents=self.encode_video(video),
                    vace_context=self.vace_context(conditioning_video(video, mask), mask),
                    **encoders)

    def inputs(self, batch: dict, device: torch.device) -> dict[str, torch.Tensor]:
        """What the conditioned model reads from a batch: read from a precomputed batch (stored in the frozen
        models' dtype by data.precompute), or computed here from a raw one (`features`)."""
        if "features" in batch:
            return {k: v.to(device) for k, v in batch["features"].items()}
        return self.features(batch, device=device)

    @torch.no_grad()
    def decode_pixels(self, latents: torch.Tensor) -> torch.Tensor:
        """Normalised latents -> the VAE's video [B, 3, F, H, W] (float32, about [-1, 1]; the inverse of
        `encode_video`)."""
        mean, inv_std = self._latent_norm(latents.device)
        return self.vae.decode((latents / inv_std + mean).to(self.vae.dtype)).sample.float()

    @torch.no_grad()
    def decode_video(self, latents: torch.Tensor) -> torch.Tensor:
        """Normalised latents -> uint8 video [B, F, H, W, 3]."""
        video = self.decode_pixels(latents)
        return ((video.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).permute(0, 2, 3, 4, 1)

    def mask_latents(self, mask_b1thw: torch.Tensor) -> torch.Tensor:
        """Binary mask [B, 1, T, H, W] -> [B, s*s, T', H/s, W/s]: 8x8 pixel-unshuffle, nearest-exact in time."""
        t_stride, s = self.latent_stride
        b, _, t, h, w = mask_b1thw.shape
        mask = (mask_b1thw[:, 0] > 0.5).float().view(b, t, h // s, s, w // s, s)
        mask = mask.permute(0, 3, 5, 1, 2, 4).reshape(b, s * s, t, h // s, w // s)
        return F.interpolate(mask, size=((t + t_stride - 1) // t_stride, h // s, w // s), mode="nearest-exact")


def pixels(batch: dict, *, device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch's uint8 [B, F, H, W, 3] video and bool [B, F, H, W] mask -> video [B, 3, F, H, W] in [-1, 1]
    and mask [B, 1, F, H, W] in {0, 1}, converted on `device` (the host copies only bytes)."""
    video = batch["video"].to(device, non_blocking=True).permute(0, 4, 1, 2, 3).float() / 127.5 - 1.0
    mask = batch["mask"].to(device, non_blocking=True).unsqueeze(1)
    return video.to(dtype), mask.to(dtype)


def conditioning_video(video_bcthw: torch.Tensor, mask_b1thw: torch.Tensor) -> torch.Tensor:
    """The source clip with the agent removed (set to 0 = mid-grey in [-1, 1]): what VACE is asked to edit."""
    return video_bcthw * (mask_b1thw <= 0.5).to(video_bcthw.dtype)


def load_pretrained(
    src: Sources, *, max_text_len: int, encoders: bool = True
) -> tuple[WanVACETransformer3DModel, FrozenModels]:
    """Load checked sources (model/sources.py: a diffusers Wan2.1-VACE directory with transformer/, vae/,
    text_encoder/, tokenizer/, and a CLIPVisionModel directory with its image processor) with the real
    classes, from directories only. Everything comes back in float32 on CPU; the caller copies what it
    trains before casting the frozen parts down."""
    kw = dict(torch_dtype=torch.float32)
    transformer = WanVACETransformer3DModel.from_pretrained(src.transformer, **kw)
    if not encoders:
        text_config = sources.read_json(src.text_encoder / "config.json", "model.pretrained")
        clip_config = sources.clip_vision_config(src.image_encoder)
        return transformer.eval(), FrozenModels.widths_only(
            text_dim=text_config["d_model"], image_dim=clip_config["hidden_size"], max_text_len=max_text_len)
    frozen = FrozenModels(
        vae=AutoencoderKLWan.from_pretrained(src.vae, **kw).eval(),
        text_encoder=UMT5EncoderModel.from_pretrained(src.text_encoder, **kw).eval(),
        tokenizer=AutoTokenizer.from_pretrained(src.tokenizer),
        image_encoder=CLIPVisionModel.from_pretrained(src.image_encoder, **kw).eval(),
        image_processor=CLIPImageProcessor.from_pretrained(src.image_processor),
        max_text_len=max_text_len,
    )
    return transformer.eval(), frozen


def build_frozen(
    *, preset: str, pretrained: str | None, image_encoder: str | None, max_text_len: int | None, seed: int,
    encoders: bool = True, image_processor: str | None = None, pretrained_revision: str | None = None,
    image_encoder_revision: str | None = None,
) -> tuple[WanVACETransformer3DModel, FrozenModels]:
    """The backbone and frozen encoders for a model config: from directories or hub ids when given (resolved
    and checked against the preset from their configs before any weight is read), else the tiny preset.
    Without `encoders` only the backbone is loaded (training from precomputed shards)."""
    if pretrained:
        if not image_encoder:
            raise ConfigError("model.image_encoder: a CLIPVisionModel directory or hub id is required with "
                              "model.pretrained")
        src = sources.checked_sources(preset=preset, pretrained=pretrained, image_encoder=image_encoder,
                                      image_processor=image_processor, pretrained_revision=pretrained_revision,
                                      image_encoder_revision=image_encoder_revision)
        return load_pretrained(src, max_text_len=max_text_len or presets.MAX_TEXT_LEN[preset], encoders=encoders)
    if preset != presets.TINY_PRESET:
        raise ConfigError(f"model.pretrained: preset {preset!r} has no built-in weights; give the Wan2.1-VACE "
                          "directory or hub id")
    parts = presets.tiny_components(seed=seed)
    transformer = parts.pop("transformer")
    frozen = FrozenModels(**parts, max_text_len=max_text_len or presets.TINY_MAX_TEXT_LEN)
    if not encoders:
        frozen = FrozenModels.widths_only(text_dim=frozen.text_dim, image_dim=frozen.image_dim,
                                          max_text_len=frozen.max_text_len)
    return transformer, frozen


def cast_frozen(module: torch.nn.Module, dtype: torch.dtype, *, keep: tuple[str, ...] | None = None) -> torch.nn.Module:
    """Cast a frozen module to `dtype`, keeping its class's `_keep_in_fp32_modules` in float32.

    The same rule diffusers' `from_pretrained(torch_dtype=...)` applies (a parameter stays float32
    when one of its dotted name parts is listed): Wan's rope, time embedder, modulation tables and
    norms stay float32 in a bf16 backbone, as in the published inference recipe. `keep` replaces the
    class's list (for a module that holds parts of such a class, e.g. the adapter's VACE blocks).
    """
    if dtype == torch.float32:
        return module.float()
    if keep is None:
        keep = tuple(getattr(module, "_keep_in_fp32_modules", None) or ())
    for name, tensor in list(module.named_parameters()) + list(module.named_buffers()):
        if not tensor.is_floating_point():
            continue
        target = torch.float32 if any(k in name.split(".") for k in keep) else dtype
        tensor.data = tensor.data.to(target)
    return module


def freeze(module: torch.nn.Module) -> torch.nn.Module:
    module.requires_grad_(False)
    return module.eval()
