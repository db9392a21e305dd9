"""Edit clips with a trained export: a human demonstration + a target robot's image -> a robot video.

    pipe = inference.load("export/")                       # CUDA (bf16) when present, else CPU (float32)
    frames = pipe.edit(video=v, mask=m, motion=h, objects=o, prompt="pick up the cup",
                       embodiment_image=robot_png, seed=0)  # uint8 [F, H, W, 3]

`load` rebuilds the conditioned model from the export and the backbone it names (checkpoints.export:
config, backbone weights hash, conditioning version), then casts for the device: on CUDA the backbone,
the adapter and the text and image encoders run in bf16 (Wan's float32 modules kept, as diffusers'
`from_pretrained(torch_dtype=bf16)` does) while the VAE stays float32 (as the published Wan examples load
it) and so do the small task and embodiment encoders.

One call of `generate` edits a batch: `prepare` computes the prompt's UMT5 features, the VACE context of the
source with the agent masked out and z_task once per clip; `sample` takes z_emb (from the target image's CLIP
features, or given), runs the sampler (inference/sampler.py) `steps` steps on the device without a host sync, and
the VAE decodes. A prepared batch can be sampled towards several targets (evaluation.evaluate does). Each clip's noise comes from its own seed, so a clip's result does not depend on the batch
it is in beyond float rounding.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from diffusers import WanVACETransformer3DModel

from checkpoints.export import SAMPLER_DEFAULTS, export_hash, load_exported, read_export_config, sampler_defaults
from core.clip_shape import shape_problem
from data.prompts import AGENT_WORDS, neutral_prompt
from inference.sampler import SCHEDULERS, clip_noise, sample_latents
from model.conditioned import ConditionedVACE
from model.frozen import FrozenModels, cast_frozen, conditioning_video, pixels


@dataclass(frozen=True, kw_only=True)
class Settings:
    """How a clip is sampled. The defaults are diffusers' WanVACEPipeline's (an export records its own)."""

    steps: int = SAMPLER_DEFAULTS["steps"]
    guidance_scale: float = SAMPLER_DEFAULTS["guidance_scale"]
    negative_prompt: str = SAMPLER_DEFAULTS["negative_prompt"]
    scheduler: str = SAMPLER_DEFAULTS["scheduler"]
    shift: float = SAMPLER_DEFAULTS["shift"]
    vace_scale: float = 1.0
    # keep: the backbone's text cross-attention reads the source prompt as it is; neutral: with its agent words
    # replaced by "the agent" (data.prompts), so that only z_emb names the embodiment (z_task reads it as it is)
    agent_words: str = SAMPLER_DEFAULTS["agent_words"]

    def __post_init__(self):
        if self.steps < 1:
            raise ValueError(f"steps: {self.steps} (needs at least 1)")
        if self.scheduler not in SCHEDULERS:
            raise ValueError(f"scheduler: {self.scheduler!r} is not one of {', '.join(SCHEDULERS)}")
        if self.shift <= 0:
            raise ValueError(f"shift: {self.shift} (needs > 0)")
        if self.agent_words not in AGENT_WORDS:
            raise ValueError(f"agent_words: {self.agent_words!r} is not one of {', '.join(AGENT_WORDS)}")
        if self.guidance_scale < 0:
            raise ValueError(f"guidance_scale: {self.guidance_scale} (needs >= 0; <= 1 turns guidance off)")

    def replace(self, **changes) -> "Settings":
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def load(export_dir: str | Path, *, device: str | torch.device | None = None, dtype: torch.dtype | None = None,
         pretrained: str | None = None, image_encoder: str | None = None) -> "Pipeline":
    """A Pipeline from an export: the backbone it names (or `pretrained` / `image_encoder` in its place), checked
    against its recorded config and weights hash. `device` defaults to CUDA when present, `dtype` to bf16 on CUDA
    and float32 on the CPU. FileNotFoundError / ValueError with one line naming what is wrong."""
    device = torch.device(device) if device is not None else default_device()
    dtype = dtype or (torch.bfloat16 if device.type == "cuda" else torch.float32)
    config = read_export_config(export_dir)
    model, _, frozen = load_exported(export_dir, pretrained=pretrained, image_encoder=image_encoder, device="cpu",
                                     dtype=torch.float32)
    if dtype != torch.float32:
        keep = tuple(WanVACETransformer3DModel._keep_in_fp32_modules)
        cast_frozen(model.backbone, dtype)
        for part in (model.vace_patch_embedding, model.vace_blocks, model.cond_attn):
            cast_frozen(part, dtype, keep=keep)
        cast_frozen(frozen.text_encoder, dtype)
        cast_frozen(frozen.image_encoder, dtype)
    model.to(device).eval()
    frozen.to(device=device)
    return Pipeline(model, frozen, settings=Settings(**sampler_defaults(config)), export_dir=export_dir)


def read_image(path: str | Path) -> np.ndarray:
    """An image file -> uint8 [h, w, 3] RGB; ValueError naming the file when it is not an image."""
    import cv2

    data = np.fromfile(str(path), dtype=np.uint8) if Path(path).is_file() else None
    if data is None:
        raise FileNotFoundError(f"{path}: no such image file")
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None:
        raise ValueError(f"{path}: not an image (OpenCV cannot decode it)")
    return np.ascontiguousarray(image[..., ::-1])


class Pipeline:
    """The loaded model and frozen encoders, with default Settings; edits one clip (`edit`) or a batch (`generate`)."""

    def __init__(self, model: ConditionedVACE, frozen: FrozenModels, *, settings: Settings | None = None,
                 export_dir: str | Path | None = None):
        self.model, self.frozen = model.eval(), frozen
        self.settings = settings or Settings(vace_scale=model.vace_scale)
        self.export_dir = Path(export_dir) if export_dir is not None else None
        self._export_hash: str | None = None
        self._negative: dict[str, torch.Tensor] = {}

    @property
    def device(self) -> torch.device:
        return self.frozen.device

    @property
    def export_hash(self) -> str | None:
        if self._export_hash is None and self.export_dir is not None:
            self._export_hash = export_hash(self.export_dir)
        return self._export_hash

    @torch.no_grad()
    def embodiment_embedding(self, image_hwc: np.ndarray) -> torch.Tensor:
        """z_emb [1, E] of a target end-effector image (uint8 [h, w, 3] RGB): CLIP patch features -> encoder."""
        image = np.asarray(image_hwc)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
            raise ValueError(f"embodiment image: expected uint8 [h, w, 3] RGB, got {image.dtype} {list(image.shape)}")
        features = self.frozen.encode_image(torch.from_numpy(image)[None])
        return self.model.embodiment_encoder(features.float())

    def _negative_features(self, prompt: str) -> torch.Tensor:
        if prompt not in self._negative:
            self._negative[prompt] = self.frozen.encode_text([prompt])[0]
        return self._negative[prompt]

    def check_size(self, frames: int, height: int, width: int) -> None:
        """ValueError unless the model takes clips of this shape (core/clip_shape.py, with its VAE's and patch's own
        strides)."""
        t, s = self.frozen.latent_stride
        patch = self.model.backbone.config.patch_size[1]  # Wan's patch, 1x2x2, is square in space
        problem = shape_problem(frames, height, width, time_stride=t, vae_stride=s, patch=patch)
        if problem:
            raise ValueError(f"clip of {frames} frames at {height}x{width}: {problem}")

    @torch.no_grad()
    def prepare(self, batch: dict, *, settings: Settings | None = None) -> dict:
        """What sampling a batch needs besides the target embodiment, computed once however often it is sampled: the
        backbone's text features (per `settings.agent_words`), z_task, the VACE context of the source with the agent
        masked out. `batch` is in data.collate's format (video uint8 [B, F, H, W, 3], mask bool [B, F, H, W],
        motion, objects, prompt)."""
        s = settings or self.settings
        b, f, h, w, _ = batch["video"].shape
        self.check_size(f, h, w)
        device, model = self.device, self.model
        text_features, text_mask = self.frozen.encode_text(list(batch["prompt"]))
        z_task = model.task_encoder(text_features=text_features.float(), text_mask=text_mask,
                                    motion=batch["motion"].to(device).float(), objects=batch["objects"].to(device).float())
        if s.agent_words == "neutral":  # what the backbone reads; z_task keeps the prompt as it is
            text_features = self.frozen.encode_text([neutral_prompt(p) for p in batch["prompt"]])[0]
        video, mask = pixels(batch, device=device, dtype=self.frozen.vae.dtype)
        vace_context = self.frozen.vace_context(conditioning_video(video, mask), mask)
        return dict(text_features=text_features, z_task=z_task, vace_context=vace_context, clips=b)

    @torch.no_grad()
    def sample(self, prepared: dict, *, seeds: list[int], z_emb: torch.Tensor | None = None,
               embodiment_image: np.ndarray | None = None, settings: Settings | None = None) -> dict:
        """A prepared batch (`prepare`) sampled towards a target embodiment, `z_emb` ([1 or B, E]) or
        `embodiment_image`, each clip's noise from its seed -> {latents [B, 16, T', H', W'] float32, frames uint8
        [B, F, H, W, 3] (CPU)}."""
        s = settings or self.settings
        b, device, model = prepared["clips"], self.device, self.model
        if len(seeds) != b:
            raise ValueError(f"{len(seeds)} seeds for a batch of {b} clips")
        if (z_emb is None) == (embodiment_image is None):
            raise ValueError("give the target embodiment as exactly one of z_emb or embodiment_image")
        if z_emb is None:
            z_emb = self.embodiment_embedding(embodiment_image)
        z_emb = z_emb.to(device=device, dtype=torch.float32).expand(b, -1)
        vace_context = prepared["vace_context"]
        noise = clip_noise((model.backbone.config.in_channels, *vace_context.shape[2:]), seeds)
        guided = s.guidance_scale > 1
        latents = sample_latents(
            model, vace_context=vace_context, text_features=prepared["text_features"], z_task=prepared["z_task"],
            z_emb=z_emb, steps=s.steps, scheduler=s.scheduler, shift=s.shift, vace_scale=s.vace_scale,
            guidance=s.guidance_scale, negative_text_features=self._negative_features(s.negative_prompt) if guided else None,
            noise=noise.to(device, non_blocking=True))
        frames = self.frozen.decode_video(latents)
        return dict(latents=latents.cpu(), frames=frames.cpu())

    def generate(self, batch: dict, *, seeds: list[int], z_emb: torch.Tensor | None = None,
                 embodiment_image: np.ndarray | None = None, settings: Settings | None = None) -> dict:
        """A batch in data.collate's format -> {latents, frames}: `prepare`, then `sample` towards the target
        embodiment (`z_emb` or `embodiment_image`); `seeds` gives each clip's noise seed."""
        if len(seeds) != len(batch["prompt"]):
            raise ValueError(f"{len(seeds)} seeds for a batch of {len(batch['prompt'])} clips")
        if (z_emb is None) == (embodiment_image is None):
            raise ValueError("give the target embodiment as exactly one of z_emb or embodiment_image")
        prepared = self.prepare(batch, settings=settings)
        return self.sample(prepared, seeds=seeds, z_emb=z_emb, embodiment_image=embodiment_image, settings=settings)

    def edit(self, *, video: np.ndarray, mask: np.ndarray, motion: np.ndarray, objects: np.ndarray, prompt: str,
             embodiment_image: np.ndarray | None = None, z_emb: torch.Tensor | None = None, seed: int = 0,
             **settings) -> np.ndarray:
        """One clip: video uint8 [F, H, W, 3] RGB, agent mask [F, H, W], hand motion [F, hands, 10], object
        trajectories [F, objects, 9], a prompt, and the target embodiment -> generated frames uint8 [F, H, W, 3].
        Keyword settings (steps=, guidance_scale=, scheduler=, shift=, vace_scale=, negative_prompt=, agent_words=) override the
        pipeline's for this call."""
        batch = dict(video=torch.from_numpy(np.ascontiguousarray(video, dtype=np.uint8))[None],
                     mask=torch.from_numpy(np.asarray(mask) > 0.5)[None],
                     motion=torch.from_numpy(np.asarray(motion, dtype=np.float32))[None],
                     objects=torch.from_numpy(np.asarray(objects, dtype=np.float32))[None], prompt=[prompt])
        out = self.generate(batch, seeds=[seed], z_emb=z_emb, embodiment_image=embodiment_image,
                            settings=self.settings.replace(**settings))
        return out["frames"][0].numpy()


def image_hash(image_hwc: np.ndarray) -> str:
    """sha256 of an image's pixels (its shape included): part of a translation's identity."""
    image = np.ascontiguousarray(image_hwc)
    return "sha256:" + hashlib.sha256(f"{list(image.shape)}:".encode() + image.tobytes()).hexdigest()
