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
the VAE decodes. A prepared batch can be sampled towards several targets (evaluation.evaluate does). Each clip's
noise comes from its own seed, so a clip's result does not depend on the batch
it is in beyond float rounding.
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from diffusers import WanVACETransformer3DModel

from checkpoints.export import export_hash, export_model_config, load_exported, read_export_config
from core.cli import UserError
from core.clip_shape import shape_problem
from core.config import SamplerConfig
from data.embodiment_image import DEFAULT_BACKGROUND, conversion_line, load_image, to_rgb8
from data.prompts import AGENT_WORDS, neutral_prompt
from inference.sampler import SCHEDULERS, clip_noise, sample_latents
from model import build
from model.conditioned import ConditionedVACE
from model.frozen import FrozenModels, cast_frozen, conditioning_video, pixels


@dataclass(kw_only=True)
class Settings(SamplerConfig):
    """How a clip is sampled: core.config.SamplerConfig (its defaults are diffusers' WanVACEPipeline's; an export
    records its own) and the scale of the adapter's hints."""

    vace_scale: float = 1.0

    def __post_init__(self):
        if self.steps < 1:
            raise UserError(f"steps: {self.steps} (needs at least 1)")
        if self.scheduler not in SCHEDULERS:
            raise UserError(f"scheduler: {self.scheduler!r} is not one of {', '.join(SCHEDULERS)}")
        if self.shift <= 0:
            raise UserError(f"shift: {self.shift} (needs > 0)")
        if self.agent_words not in AGENT_WORDS:
            raise UserError(f"agent_words: {self.agent_words!r} is not one of {', '.join(AGENT_WORDS)}")
        if self.guidance_scale < 0:
            raise UserError(f"guidance_scale: {self.guidance_scale} (needs >= 0; <= 1 turns guidance off)")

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
        _cast_adapter(model, dtype)
        cast_frozen(model.backbone, dtype)
        cast_frozen(frozen.text_encoder, dtype)
        cast_frozen(frozen.image_encoder, dtype)
    model.to(device).eval()
    frozen.to(device=device)
    return Pipeline(model, frozen, settings=Settings(**config["sampler"]), export_dir=export_dir,
                    sources=(pretrained, image_encoder))


def _cast_adapter(model: ConditionedVACE, dtype: torch.dtype) -> None:
    """The adapter (VACE branch and decoupled cross-attentions) in `dtype`, Wan's float32 modules kept."""
    keep = tuple(WanVACETransformer3DModel._keep_in_fp32_modules)
    for part in (model.vace_patch_embedding, model.vace_blocks, model.cond_attn):
        cast_frozen(part, dtype, keep=keep)


def vace_only(pipe: "Pipeline") -> "Pipeline":
    """The backbone alone, as published: its own VACE branch, read again from the backbone the export names (the
    conditioned model dropped it from its copy; the trained adapter is left out), the injection closed, so that it
    samples exactly as WanVACEPipeline (tests/test_inference.py); the loaded backbone and the frozen encoders are
    shared with `pipe` (the transformer is read once more on the CPU, and all but its VACE branch let go). The
    paper's VACE baseline takes the target robot's image as VACE's reference image (`reference_images`)."""
    if pipe.export_dir is None:
        raise ValueError("vace_only: the pipeline has no export to name its backbone (use inference.load)")
    m = pipe.model
    config = export_model_config(read_export_config(pipe.export_dir), pretrained=pipe.sources[0],
                                 image_encoder=pipe.sources[1])
    fresh, _ = build.frozen_models(config, torch.device("cpu"), encoders=False)
    with torch.random.fork_rng(devices=[]):  # the unused encoders' init leaves the caller's random state alone
        model = build.conditioned_model(dataclasses.replace(config, vace_scale=1.0), fresh, pipe.frozen,
                                        torch.device("cpu"))
    model.backbone = m.backbone  # the loaded one (cast, on the device); the fresh copy goes
    dtype = m.vace_patch_embedding.weight.dtype
    if dtype != torch.float32:
        _cast_adapter(model, dtype)
    return Pipeline(model.to(pipe.device).eval(), pipe.frozen, settings=pipe.settings.replace(vace_scale=1.0),
                    export_dir=pipe.export_dir, sources=pipe.sources)


def read_image(path: str | Path, *, background=DEFAULT_BACKGROUND) -> np.ndarray:
    """An image file -> uint8 [h, w, 3] RGB, as the catalogues read theirs (data.embodiment_image.load_image): a
    16-bit image scaled to 8 bits, an alpha channel composited on `background` (white; "none" refuses
    transparency), each said in one line on stderr. FileNotFoundError, or ValueError naming the file."""
    image, note = load_image(path, background=background)
    if note is not None:
        print(conversion_line(str(path), note), file=sys.stderr, flush=True)
    return image


class Pipeline:
    """The loaded model and frozen encoders, with default Settings; edits one clip (`edit`) or a batch (`generate`)."""

    def __init__(self, model: ConditionedVACE, frozen: FrozenModels, *, settings: Settings | None = None,
                 export_dir: str | Path | None = None, sources: tuple[str | None, str | None] = (None, None)):
        self.model, self.frozen = model.eval(), frozen
        self.sources = sources  # (pretrained, image_encoder) given to `load` in place of the export's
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
    def prepare(self, batch: dict, *, settings: Settings | None = None,
                reference_images: list[list[np.ndarray]] | None = None,
                vace_context: torch.Tensor | None = None) -> dict:
        """What sampling a batch needs besides the target embodiment, computed once however often it is sampled: the
        backbone's text features (per `settings.agent_words`), z_task, the VACE context of the source with the agent
        masked out. `batch` is in data.collate's format (video uint8 [B, F, H, W, 3], mask bool [B, F, H, W],
        motion, objects, prompt). `reference_images`, per clip the same number of uint8 [h, w, 3] images, go before
        the clip in the VACE context as WanVACEPipeline puts them (`with_references`). `vace_context`: the batch's
        context when the caller holds it already (FrozenModels.features computes the same), not encoded again."""
        s = settings or self.settings
        b, f, h, w, _ = batch["video"].shape
        self.check_size(f, h, w)
        device, model = self.device, self.model
        text_features, text_mask = self.frozen.encode_text(list(batch["prompt"]))
        z_task = model.task_encoder(text_features=text_features.float(), text_mask=text_mask,
                                    motion=batch["motion"].to(device).float(),
                                    objects=batch["objects"].to(device).float())
        if s.agent_words == "neutral":  # what the backbone reads; z_task keeps the prompt as it is
            text_features = self.frozen.encode_text([neutral_prompt(p) for p in batch["prompt"]])[0]
        if vace_context is None:
            video, mask = pixels(batch, device=device, dtype=self.frozen.vae.dtype)
            vace_context = self.frozen.vace_context(conditioning_video(video, mask), mask)
        prepared = dict(text_features=text_features, z_task=z_task, vace_context=vace_context, clips=b, references=0)
        return prepared if reference_images is None else self.with_references(prepared, reference_images)

    @torch.no_grad()
    def with_references(self, prepared: dict, images: list[list[np.ndarray]]) -> dict:
        """A prepared batch (without references) with R reference images per clip put before the clips in the VACE
        context, as WanVACEPipeline puts them: each image scaled (bilinear) to fit the clip's frame, centred on a
        white canvas, VAE-encoded as a one-frame video; the reactive part and the mask zero there. The clips' own
        context is not computed again (the VACE baseline samples one prepared clip towards several images)."""
        if prepared["references"]:
            raise ValueError("the prepared batch holds reference images already")
        if len({len(r) for r in images}) > 1:
            raise ValueError(f"reference_images: every clip needs the same number, got {[len(r) for r in images]}")
        if not images or not images[0]:
            return prepared
        context = prepared["vace_context"]
        height, width = (side * self.frozen.latent_stride[1] for side in context.shape[-2:])
        device, dtype = self.device, self.frozen.vae.dtype
        clips = []
        for refs in images:
            frames = []
            for image in refs:
                image = _rgb_array(image, "reference image")
                x = torch.from_numpy(image).to(device).permute(2, 0, 1)[None].float() / 127.5 - 1.0
                scale = min(height / x.shape[2], width / x.shape[3])
                size = (int(x.shape[2] * scale), int(x.shape[3] * scale))
                x = torch.nn.functional.interpolate(x, size=size, mode="bilinear", align_corners=False)[0]
                canvas = torch.ones(3, height, width, device=device)
                top, left = (height - size[0]) // 2, (width - size[1]) // 2
                canvas[:, top:top + size[0], left:left + size[1]] = x
                latent = self.frozen.encode_video(canvas[None, :, None].to(dtype))  # [1, 16, 1, H', W']
                frames.append(torch.cat([latent, torch.zeros_like(latent)], 1))
            refs_context = torch.cat(frames[::-1], 2)  # each image goes before those already placed, as diffusers does
            mask = refs_context.new_zeros(1, self.frozen.latent_stride[1] ** 2, *refs_context.shape[2:])
            clips.append(torch.cat([refs_context, mask], 1))
        return dict(prepared, vace_context=torch.cat([torch.cat(clips), context], 2), references=len(images[0]))

    def latent_shape(self, prepared: dict) -> tuple[int, ...]:
        """[C, T', H', W'] of one clip's latents (reference frames included)."""
        return (self.model.backbone.config.in_channels, *prepared["vace_context"].shape[2:])

    def target_embedding(self, b: int, *, z_emb: torch.Tensor | None = None, embodiment_image=None) -> torch.Tensor:
        """z_emb [B, E] from `z_emb` ([1 or B, E]) or `embodiment_image` (one image, or a list of B: one per clip)."""
        if (z_emb is None) == (embodiment_image is None):
            raise ValueError("give the target embodiment as exactly one of z_emb or embodiment_image")
        if z_emb is None:
            images = embodiment_image if isinstance(embodiment_image, (list, tuple)) else [embodiment_image]
            if len(images) not in (1, b):
                raise ValueError(f"{len(images)} embodiment images for a batch of {b} clips (give 1 or {b})")
            z_emb = torch.cat([self.embodiment_embedding(_rgb_array(i, "embodiment image")) for i in images])
        if z_emb.shape[0] not in (1, b):
            raise ValueError(f"z_emb of {z_emb.shape[0]} rows for a batch of {b} clips (give 1 or {b})")
        return z_emb.to(device=self.device, dtype=torch.float32).expand(b, -1)

    @torch.no_grad()
    def sample(self, prepared: dict, *, seeds: list[int] | None = None, z_emb: torch.Tensor | None = None,
               embodiment_image=None, settings: Settings | None = None, noise: torch.Tensor | None = None,
               callback=None, decode: str | None = "uint8") -> dict:
        """A prepared batch (`prepare`) sampled towards a target embodiment (`target_embodiment`), each clip's noise
        from its seed (or `noise` [B, C, T', H', W'] given) -> {latents [B, 16, T', H', W'] float32 (reference frames
        included), frames (CPU): uint8 [B, F, H, W, 3] (decode "uint8"), the VAE's float video [B, 3, F, H, W] in
        about [-1, 1] ("float") or none (None)}. `callback(i, t, latents)` runs after every step."""
        s = settings or self.settings
        b, device, model = prepared["clips"], self.device, self.model
        if (seeds is None) == (noise is None):
            raise ValueError("give each clip's noise as exactly one of seeds or noise")
        if seeds is not None and len(seeds) != b:
            raise ValueError(f"{len(seeds)} seeds for a batch of {b} clips")
        z_emb = self.target_embedding(b, z_emb=z_emb, embodiment_image=embodiment_image)
        shape = self.latent_shape(prepared)
        if noise is None:
            noise = clip_noise(shape, seeds)
        elif tuple(noise.shape) != (b, *shape):
            raise ValueError(f"latents: expected shape {[b, *shape]}, got {list(noise.shape)}")
        guided = s.guidance_scale > 1
        latents = sample_latents(
            model, vace_context=prepared["vace_context"], text_features=prepared["text_features"],
            z_task=prepared["z_task"], z_emb=z_emb, steps=s.steps, scheduler=s.scheduler, shift=s.shift,
            vace_scale=s.vace_scale, guidance=s.guidance_scale,
            negative_text_features=self._negative_features(s.negative_prompt) if guided else None,
            noise=noise.to(device, non_blocking=True), callback=callback)
        out = dict(latents=latents.cpu())
        if decode is not None:
            kept = latents[:, :, prepared.get("references", 0):]
            out["frames"] = (self.frozen.decode_video(kept) if decode == "uint8"
                             else self.frozen.decode_pixels(kept)).cpu()
        return out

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

    @torch.no_grad()
    def __call__(self, video, mask, prompt, motion, objects, embodiment_image=None, *, z_emb=None,
                 reference_images=None, negative_prompt: str | None = None, height: int | None = None,
                 width: int | None = None, num_frames: int | None = None, num_inference_steps: int | None = None,
                 guidance_scale: float | None = None, conditioning_scale: float | None = None,
                 num_videos_per_prompt: int = 1, generator=None, latents: torch.Tensor | None = None,
                 output_type: str = "np", return_dict: bool = True, callback_on_step_end=None,
                 callback_on_step_end_tensor_inputs=("latents",)):
        """Edit clips as diffusers' WanVACEPipeline is called (docs/inference.md, "The diffusers-style call").

        video uint8 [F, H, W, 3] RGB for one clip, or a list of them (or [B, F, H, W, 3]); mask, motion [F, hands,
        10], objects [F, objects, 9] and prompt alike; embodiment_image one target image for all clips or a list, one
        per clip (or z_emb [1 or B, E]). Each clip is cut to `num_frames` and resized to height x width (default: its
        own), rounded down to the shape the model takes (`valid_size`: 4k+1 frames, sides multiples of 16).
        reference_images: an image, a list of images (for every clip) or a list of lists (per clip), put before the
        clip in the VACE context as WanVACEPipeline does. generator: one torch.Generator for the batch or one per
        output video; latents: the initial noise instead; without either the noise is random. The other settings
        are the export's unless given (negative_prompt None: the export's, Wan's published one).
        output_type: "np" float32 [B, F, H, W, 3] in [0, 1]; "pt" float32 [B, F, 3, H, W] in [0, 1]; "pil" a list
        per video of PIL images; "latent" the latents [B, 16, R + T', H', W'] (R reference frames first).
        callback_on_step_end(pipe, i, t, {"latents": ...}) after each step may return {"latents": new}.
        Returns PipelineOutput(frames=...) or, with return_dict=False, (frames,)."""
        from diffusers.utils.torch_utils import randn_tensor

        if output_type not in OUTPUT_TYPES:
            raise ValueError(f"output_type: {output_type!r} is not one of {', '.join(OUTPUT_TYPES)}")
        unknown = [k for k in callback_on_step_end_tensor_inputs if k not in CALLBACK_TENSOR_INPUTS]
        if unknown:
            raise ValueError(
                f"callback_on_step_end_tensor_inputs: {unknown}; the pipeline passes {list(CALLBACK_TENSOR_INPUTS)}")
        if num_videos_per_prompt < 1:
            raise ValueError(f"num_videos_per_prompt: {num_videos_per_prompt} (needs at least 1)")
        videos = _clips_of(video, "video", batched_ndim=5)
        b = len(videos)
        masks = _clips_of(mask, "mask", b, batched_ndim=4)
        motions = _clips_of(motion, "motion", b, batched_ndim=4)
        objects_ = _clips_of(objects, "objects", b, batched_ndim=4)
        prompts = _clips_of(prompt, "prompt", b)
        f0, h0, w0 = np.asarray(videos[0]).shape[:3]
        t, s = self.frozen.latent_stride
        size = valid_size(num_frames or f0, height or h0, width or w0, time_stride=t,
                          multiple=s * self.model.backbone.config.patch_size[1])
        if min(size) < 1 or any(np.asarray(v).shape[0] < size[0] for v in videos):
            raise ValueError(f"clips of {[np.asarray(v).shape[0] for v in videos]} frames cannot give {size[0]} "
                             f"frames at {size[1]}x{size[2]}")
        cut = [_resized(v, m, size) for v, m in zip(videos, masks)]
        batch = dict(video=torch.from_numpy(np.stack([v for v, _ in cut])),
                     mask=torch.from_numpy(np.stack([m for _, m in cut])),
                     motion=torch.from_numpy(np.stack([np.asarray(x, np.float32)[:size[0]] for x in motions])),
                     objects=torch.from_numpy(np.stack([np.asarray(x, np.float32)[:size[0]] for x in objects_])),
                     prompt=prompts)
        settings = self.settings.replace(steps=num_inference_steps, guidance_scale=guidance_scale,
                                         negative_prompt=negative_prompt, vace_scale=conditioning_scale)
        if reference_images is None:
            references = None
        elif (isinstance(reference_images, (list, tuple)) and reference_images
              and isinstance(reference_images[0], (list, tuple))):
            references = _clips_of(reference_images, "reference_images", b)
        else:
            references = [_clips_of(reference_images, "reference_images")] * b
        prepared = self.prepare(batch, settings=settings, reference_images=references)
        n = num_videos_per_prompt
        target = self.target_embedding(b, z_emb=z_emb, embodiment_image=embodiment_image)
        if n > 1:
            prepared = {k: v.repeat_interleave(n, 0) if torch.is_tensor(v) else v for k, v in prepared.items()}
            prepared["clips"], target = b * n, target.repeat_interleave(n, 0)
        shape = (b * n, *self.latent_shape(prepared))
        if latents is not None:
            noise = latents.to(torch.float32)
        elif isinstance(generator, (list, tuple)):
            if len(generator) != b * n:
                raise ValueError(
                    f"generator: {len(generator)} generators for {b * n} videos (clips x num_videos_per_prompt)")
            noise = randn_tensor(shape, generator=list(generator), dtype=torch.float32)
        else:
            noise = randn_tensor(shape, generator=generator, dtype=torch.float32)

        def callback(i, timestep, current):
            outputs = callback_on_step_end(self, i, timestep, {k: current for k in callback_on_step_end_tensor_inputs})
            return (outputs or {}).get("latents")

        out = self.sample(prepared, noise=noise, z_emb=target, settings=settings,
                          callback=None if callback_on_step_end is None else callback,
                          decode=None if output_type == "latent" else "float")
        if output_type == "latent":
            frames = out["latents"]
        else:
            video01 = (out["frames"] / 2 + 0.5).clamp(0, 1)  # [B, 3, F, H, W], as diffusers' VideoProcessor
            if output_type == "pt":
                frames = video01.permute(0, 2, 1, 3, 4)
            elif output_type == "np":
                frames = video01.permute(0, 2, 3, 4, 1).numpy()
            else:
                from PIL import Image

                uint8 = (video01.permute(0, 2, 3, 4, 1).numpy() * 255).round().astype(np.uint8)
                frames = [[Image.fromarray(frame) for frame in clip] for clip in uint8]
        return PipelineOutput(frames=frames) if return_dict else (frames,)

    def edit(self, *, video: np.ndarray, mask: np.ndarray, motion: np.ndarray, objects: np.ndarray, prompt: str,
             embodiment_image: np.ndarray | None = None, z_emb: torch.Tensor | None = None, seed: int = 0,
             **settings) -> np.ndarray:
        """One clip: video uint8 [F, H, W, 3] RGB, agent mask [F, H, W], hand motion [F, hands, 10], object
        trajectories [F, objects, 9], a prompt, and the target embodiment -> generated frames uint8 [F, H, W, 3].
        Keyword settings (steps=, guidance_scale=, scheduler=, shift=, vace_scale=, negative_prompt=, agent_words=)
        override the pipeline's for this call."""
        batch = dict(video=torch.from_numpy(np.ascontiguousarray(video, dtype=np.uint8))[None],
                     mask=torch.from_numpy(np.asarray(mask) > 0.5)[None],
                     motion=torch.from_numpy(np.asarray(motion, dtype=np.float32))[None],
                     objects=torch.from_numpy(np.asarray(objects, dtype=np.float32))[None], prompt=[prompt])
        out = self.generate(batch, seeds=[seed], z_emb=z_emb, embodiment_image=embodiment_image,
                            settings=self.settings.replace(**settings))
        return out["frames"][0].numpy()


@dataclass
class PipelineOutput:
    """What `Pipeline.__call__` returns (as diffusers' WanPipelineOutput): `frames` in the `output_type` asked."""

    frames: object


OUTPUT_TYPES = ("np", "pt", "pil", "latent")
CALLBACK_TENSOR_INPUTS = ("latents",)


def valid_size(frames: int, height: int, width: int, *, time_stride: int = 4,
               multiple: int = 16) -> tuple[int, int, int]:
    """The largest clip shape at most (frames, height, width) the model takes: frames 4k+1 (the VAE's time stride),
    height and width multiples of `multiple` (the VAE's 8 x the patch's 2), as WanVACEPipeline rounds the size down."""
    return ((frames - 1) // time_stride * time_stride + 1, height // multiple * multiple, width // multiple * multiple)


def _clips_of(value, name: str, count: int | None = None, *, batched_ndim: int | None = None) -> list:
    """One per clip: a list (or tuple) is per clip, and so is an array of `batched_ndim` dimensions (a batch);
    anything else is one clip."""
    listed = isinstance(value, (list, tuple))
    items = list(value) if listed or (batched_ndim is not None and np.ndim(value) == batched_ndim) else [value]
    if count is not None and len(items) != count:
        raise ValueError(f"{name}: {len(items)} for {count} clips")
    return items


def _resized(video: np.ndarray, mask: np.ndarray, size: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The clip's first `frames` frames at height x width (video: area filter down, linear up; mask: nearest)."""
    import cv2

    frames, height, width = size
    video, mask = np.asarray(video)[:frames], np.asarray(mask)[:frames] > 0.5
    if video.shape[1:3] != (height, width):
        area = height * width <= video.shape[1] * video.shape[2]
        video = np.stack([cv2.resize(f, (width, height), interpolation=cv2.INTER_AREA if area else cv2.INTER_LINEAR)
                          for f in video])
    if mask.shape[1:3] != (height, width):
        mask = np.stack([cv2.resize(m.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST)
                         for m in mask]) > 0
    return np.ascontiguousarray(video, dtype=np.uint8), mask


def _rgb_array(image, what: str) -> np.ndarray:
    """A uint8 [h, w, 3] RGB array from an array or a PIL image (one with alpha composited on white, a 16-bit one
    scaled to 8 bits, as `read_image` does, said on stderr); ValueError naming `what` otherwise."""
    if hasattr(image, "convert") and hasattr(image, "size"):  # a PIL image
        if image.mode.startswith("I;16"):
            pixels = np.asarray(image).astype(np.uint16)
        elif image.mode in ("RGBA", "LA", "PA") or "transparency" in image.info:
            pixels = np.asarray(image.convert("RGBA"))
        else:
            pixels = np.asarray(image.convert("RGB"))
        image, note = to_rgb8(pixels, what=what)
        if note is not None:
            print(conversion_line(f"({what})", note), file=sys.stderr, flush=True)
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(
            f"{what}: expected uint8 [h, w, 3] RGB (or a PIL image), got {image.dtype} {list(image.shape)}")
    return np.ascontiguousarray(image)


def image_hash(image_hwc: np.ndarray) -> str:
    """sha256 of an image's pixels (its shape included): part of a translation's identity."""
    image = np.ascontiguousarray(image_hwc)
    return "sha256:" + hashlib.sha256(f"{list(image.shape)}:".encode() + image.tobytes()).hexdigest()
