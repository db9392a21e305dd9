"""The preflight of a run: `python train/main.py --config FILE --dry-run [--world-size N]` (also under
`accelerate launch`, where every process checks and rank 0 prints).

It checks what a run would meet before its first step, without reading a weight, and prints the plan:

1. every model reference resolves (local directories or hub ids through the hub cache, offline with
   HF_HUB_OFFLINE=1) and has the published layout; the backbone's dimensions (transformer/config.json)
   are the preset's (model/sources.py);
2. the shard set lists, every shard is indexed (sample counts from the tar headers) and one sample is read
   and decoded as the stream would (raw: cut and resized; precomputed: its clip settings and widths);
3. processes x data.batch_size x train.grad_accum fits data.global_batch_size and the shard set (at least
   one global batch); no more processes on this node than visible GPUs when training on CUDA; the shard set is
   one the method can learn from (data/provenance.py: tracked agent masks, object trajectories, several images
   per embodiment) or data.allow_departures names what it lacks;
4. the conditioned model is built on the meta device from the configs (the frozen encoders too, to count
   them), and the plan is printed: parameters, latent tokens per sample, FLOPs per step (model/flops.py),
   memory per GPU (model/memory.py), steps per epoch and time per epoch at `MFU` of the device's peak
   (of an H100's when no GPU is visible: a login node).

The world size is the launcher's (WORLD_SIZE), or `--world-size N` to plan an N-process run from one
process. Exit 0 when the run would start; 2 with the first problem in one line.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
import torch

from core.config import Config
from core.config_io import ConfigError
from data import training_set
from data.clips import cut_clip
from data.schema import SampleError, decode_precomputed, decode_sample, is_precomputed
from data.stream import ShardStream
from data.tarindex import iter_raw_samples, read_sample
from model import flops as flop_model
from model import build, memory, presets, sources
from model.conditioned import ConditionedVACE
from model.frozen import FrozenModels
from train import optim, setup

# The utilisation the time estimate assumes (the target: 50% at the paper's shape, docs/benchmarks.md, Targets).
MFU = 0.40
FALLBACK_DEVICE = "H100"  # whose peak the estimate uses when no GPU is visible


@dataclass
class Host:
    world_size: int  # processes of the run
    local_processes: int  # processes launched on this node
    rank: int
    visible_gpus: int
    gpu_name: str | None


def visible_gpus() -> tuple[int, str | None]:
    if not torch.cuda.is_available():
        return 0, None
    count = torch.cuda.device_count()
    return count, torch.cuda.get_device_name(0) if count else None


def host(world_size: int | None = None) -> Host:
    """This process's view of the launch: the launcher's env (torchrun / accelerate launch) or one process."""
    launched = int(os.environ.get("WORLD_SIZE", 1))
    gpus, name = visible_gpus()
    return Host(world_size=world_size or launched, local_processes=int(os.environ.get("LOCAL_WORLD_SIZE", 1)),
                rank=int(os.environ.get("RANK", 0)), visible_gpus=gpus, gpu_name=name)


@dataclass
class ModelFacts:
    """What the configs say about the models (no weights): the backbone config and the encoders' widths."""

    transformer: dict
    vae: dict
    text_dim: int
    image_dim: int
    image_tokens: int
    where: str
    src: sources.Sources | None = None


def model_facts(cfg: Config) -> ModelFacts:
    """Resolve and check the model references (model/sources.py), or the tiny preset built in code."""
    m = cfg.model
    if not m.pretrained:
        if m.preset != presets.TINY_PRESET:
            raise ConfigError(f"model.pretrained: required for preset {m.preset!r}")
        clip = presets.TINY_CLIP
        return ModelFacts(dict(presets.TINY_TRANSFORMER), dict(presets.TINY_VAE), presets.TINY_TRANSFORMER["text_dim"],
                          clip["hidden_size"], (clip["image_size"] // clip["patch_size"]) ** 2 + 1,
                          "tiny preset (built in code)")
    src = sources.checked_sources(preset=m.preset, pretrained=m.pretrained, image_encoder=m.image_encoder,
                                  image_processor=m.image_processor, pretrained_revision=m.pretrained_revision,
                                  image_encoder_revision=m.image_encoder_revision)
    clip = sources.clip_vision_config(src.image_encoder)
    text = sources.read_json(src.text_encoder / "config.json", "model.pretrained")
    image_tokens = (clip.get("image_size", 224) // clip.get("patch_size", 32)) ** 2 + 1
    return ModelFacts(sources.backbone_config(src.root, m.preset),
                      sources.read_json(src.vae / "config.json", "model.pretrained"),
                      text["d_model"], clip["hidden_size"], image_tokens, str(src.root), src)


@dataclass
class SampleFacts:
    kind: str  # raw | precomputed
    key: str
    latent: tuple[int, int, int] | None  # (frames, height, width) of a precomputed sample's latents
    text_tokens: int | None
    motion_tokens: int
    object_tokens: int
    image_tokens: int | None = None


def _first_raw(stream: ShardStream) -> dict:
    for url in stream.urls:
        index = stream.indexes.get(url)
        if index is not None and len(index):
            return read_sample(index, 0)
        if index is None:
            for _, raw in iter_raw_samples(url, 0, 1):
                return raw
    raise ConfigError(f"data.shards: none of the {len(stream.urls)} shards holds a sample")


def read_one_sample(stream: ShardStream, cfg: Config, facts: ModelFacts) -> SampleFacts:
    """The first sample of the shard set, decoded as the stream decodes it; its widths checked against the model."""
    raw, d = _first_raw(stream), cfg.data
    try:
        if not is_precomputed(raw):
            clip = cut_clip(decode_sample(raw), num_frames=d.num_frames, fps=d.fps, height=d.height, width=d.width,
                             rng=np.random.default_rng(0))
            return SampleFacts("raw", clip["key"], None, None, int(np.prod(clip["motion"].shape[:2])),
                               int(np.prod(clip["objects"].shape[:2])))
        sample = decode_precomputed(raw)
    except SampleError as e:
        raise ConfigError(f"data.shards: the first sample does not decode: {e}") from None
    return _precomputed_facts(sample, cfg, facts)


def _precomputed_facts(sample: dict, cfg: Config, facts: ModelFacts) -> SampleFacts:
    want = dict(num_frames=cfg.data.num_frames, height=cfg.data.height, width=cfg.data.width, fps=cfg.data.fps)
    clip = sample["meta"]["clip"]
    if {k: clip.get(k) for k in want} != want:
        raise ConfigError(f"data.shards: {sample['key']} was precomputed for {clip}, the config asks {want}")
    f, t = sample["features"], facts.transformer
    widths = {"latents": (f["latents"].shape[0], t["in_channels"]),
              "vace_context": (f["vace_context"].shape[0], t["vace_in_channels"]),
              "text_features": (f["text_features"].shape[-1], facts.text_dim),
              "image_features": (f["image_features"].shape[-1], facts.image_dim)}
    for name, (got, need) in widths.items():
        if got != need:
            raise ConfigError(f"data.shards: {sample['key']}: {name} is {got} wide, the models read {need} "
                              "(precomputed with other frozen models)")
    return SampleFacts("precomputed", sample["key"], tuple(f["latents"].shape[1:]), f["text_features"].shape[0],
                       int(np.prod(f["motion"].shape[:2])), int(np.prod(f["objects"].shape[:2])),
                       f["image_features"].shape[0])


def meta_model(cfg: Config, facts: ModelFacts) -> ConditionedVACE:
    """The conditioned model at the configs' dimensions on the meta device (nothing allocated, nothing read)."""
    from diffusers import WanVACETransformer3DModel

    meta = torch.device("meta")
    with meta:
        backbone = WanVACETransformer3DModel.from_config(facts.transformer)
        widths = FrozenModels.widths_only(text_dim=facts.text_dim, image_dim=facts.image_dim, max_text_len=0)
        return build.conditioned_model(cfg.model, backbone, widths, meta)  # as training builds it


def encoder_parameters(facts: ModelFacts) -> dict[str, int]:
    """Parameters of the frozen encoders, built from their configs on the meta device."""
    from diffusers import AutoencoderKLWan
    from transformers import CLIPVisionConfig, CLIPVisionModel, UMT5Config, UMT5EncoderModel

    if facts.src is None:
        parts = presets.tiny_components(seed=0)
        return {k: sum(p.numel() for p in parts[k].parameters()) for k in ("vae", "text_encoder", "image_encoder")}
    with torch.device("meta"):
        models = dict(vae=AutoencoderKLWan.from_config(facts.vae),
                      text_encoder=UMT5EncoderModel(UMT5Config.from_pretrained(facts.src.text_encoder)),
                      image_encoder=CLIPVisionModel(CLIPVisionConfig.from_pretrained(facts.src.image_encoder)))
    return {k: sum(p.numel() for p in v.parameters()) for k, v in models.items()}


@dataclass
class Plan:
    world: int
    parallelism: str
    global_batch: int
    shards: int
    samples: int
    sample: SampleFacts
    model_from: str
    trainable: int
    frozen_backbone: int
    encoders: dict[str, int]  # frozen encoder parameters (loaded only for raw shards or validation)
    encoders_loaded: bool
    latent: tuple[int, int, int]
    tokens: int
    text_tokens: int
    flops: flop_model.StepFlops  # per sample
    memory: memory.MemoryEstimate
    steps_per_epoch: float
    peak_tflops: float
    peak_of: str
    notes: list[str]
    groups: list[tuple[str, int, float, float]] = field(default_factory=list)  # name, parameters, lr, weight decay

    @property
    def step_seconds(self) -> float:
        """Time per optimizer step at MFU: every GPU runs its batch x accumulation samples."""
        return self.global_batch / self.world * self.flops.model / (self.peak_tflops * 1e12 * MFU)


def latent_shape(cfg: Config, facts: ModelFacts, sample: SampleFacts) -> tuple[int, int, int]:
    """(frames, height, width) of the latents: a precomputed sample's, or the VAE's strides applied to the clip."""
    if sample.latent is not None:
        return sample.latent
    down = list(facts.vae.get("temperal_downsample", [False, True, True]))
    t, s = 2 ** sum(map(bool, down)), 2 ** len(down)
    return (cfg.data.num_frames - 1) // t + 1, cfg.data.height // s, cfg.data.width // s


def _largest_unit(model: ConditionedVACE) -> int:
    units = [*model.vace_blocks, *model.cond_attn, model.vace_patch_embedding, model.cond_tokens, model.task_encoder,
             model.embodiment_encoder]
    return max(sum(p.numel() for p in u.parameters()) for u in units)


def _cost(cfg: Config, model: ConditionedVACE, facts: ModelFacts, sample: SampleFacts, latent, *, world: int,
          parallelism: str, encoders: int) -> tuple[flop_model.StepFlops, memory.MemoryEstimate, int]:
    """(FLOPs per sample, memory per GPU, text tokens) of the planned step."""
    text_tokens = sample.text_tokens or cfg.model.max_text_len or presets.MAX_TEXT_LEN[cfg.model.preset]
    dims = flop_model.dims_from_model(
        model, latent_frames=latent[0], latent_height=latent[1], latent_width=latent[2], text_tokens=text_tokens,
        image_tokens=sample.image_tokens or facts.image_tokens, motion_tokens=sample.motion_tokens,
        object_tokens=sample.object_tokens, club_hidden=cfg.club.hidden_dim, club_steps=cfg.club.estimator_steps)
    policy = cfg.model.activation_checkpointing
    shape = memory.ActivationShape(tokens=dims.tokens, text_tokens=text_tokens, batch=cfg.data.batch_size,
                                   dim=dims.dim, ffn=dims.ffn, dit_backprop=dims.layers - min(dims.vace_layers) - 1,
                                   adapter_blocks=len(dims.vace_layers))
    estimate = memory.estimate_memory(
        frozen_params=sum(p.numel() for p in model.backbone.parameters()), encoder_params=encoders,
        trainable_params=sum(p.numel() for _, p in model.trainable_named_parameters()),
        largest_unit_params=_largest_unit(model), world=world, parallelism=parallelism,
        frozen_bytes=2 if cfg.model.backbone_dtype == "bfloat16" else 4, shape=shape, policy=policy)
    return flop_model.step_flops(dims, checkpointing=policy != "none"), estimate, text_tokens


def _peak(cfg: Config, h: Host, notes: list[str]) -> tuple[float, str]:
    if cfg.train.peak_tflops:
        return cfg.train.peak_tflops, "train.peak_tflops"
    found = flop_model.peak_tflops_of(h.gpu_name) if h.gpu_name else None
    if found:
        return found, h.gpu_name
    notes.append(f"{'no GPU visible here' if not h.gpu_name else f'unknown GPU {h.gpu_name}'}: "
                 f"times assume an {FALLBACK_DEVICE}'s peak")
    return flop_model.PEAK_TFLOPS[FALLBACK_DEVICE], f"{FALLBACK_DEVICE} (assumed)"


def make_plan(cfg: Config, h: Host, *, deepspeed_launch: bool = False) -> Plan:
    """Every check of the module doc, in order; the first problem raises ConfigError."""
    notes: list[str] = []
    setup.check_devices(cfg, local_processes=h.local_processes, visible_gpus=h.visible_gpus)
    if cfg.train.device == "cuda" and not h.visible_gpus:
        notes.append("train.device is cuda and no GPU is visible here: the GPU count is checked where the run starts")
    parallelism = setup.choose_parallelism(cfg, h.world_size, deepspeed_launch=deepspeed_launch)
    facts = model_facts(cfg)
    data = training_set.open_training_set(cfg, h.world_size)
    stream, samples, steps_per_epoch = data.stream, sum(data.stream.counts), data.steps_per_epoch
    notes += [f"warning: {line}" for line in setup.unpaired_losses(cfg, h.world_size, data).values()]
    sample = read_one_sample(stream, cfg, facts)
    model = meta_model(cfg, facts)
    groups = [(g["name"], sum(p.numel() for p in g["params"]), g["lr"], g["weight_decay"])
              for g in optim.param_groups(model.trainable_named_parameters(), cfg.optim)]  # refuses empty groups
    loaded = sample.kind == "raw" or bool(cfg.eval.shards and cfg.eval.every_steps)
    encoders = encoder_parameters(facts)
    latent = latent_shape(cfg, facts, sample)
    flops, estimate, text_tokens = _cost(cfg, model, facts, sample, latent, world=h.world_size,
                                         parallelism=parallelism, encoders=sum(encoders.values()) if loaded else 0)
    peak, peak_of = _peak(cfg, h, notes)
    c = facts.transformer
    tokens = latent[0] // c["patch_size"][0] * (latent[1] // c["patch_size"][1]) * (latent[2] // c["patch_size"][2])
    return Plan(world=h.world_size, parallelism=parallelism, global_batch=training_set.global_batch(cfg, h.world_size),
                shards=len(stream.urls), samples=samples, sample=sample, model_from=facts.where,
                trainable=sum(p.numel() for _, p in model.trainable_named_parameters()),
                frozen_backbone=sum(p.numel() for p in model.backbone.parameters()), encoders=encoders,
                encoders_loaded=loaded, latent=latent, tokens=tokens, text_tokens=text_tokens, flops=flops,
                memory=estimate, steps_per_epoch=steps_per_epoch, peak_tflops=peak, peak_of=peak_of, notes=notes,
                groups=groups)


def _b(n: float) -> str:
    return f"{n / 1e9:.3f} B" if n >= 1e8 else f"{n / 1e6:.2f} M" if n >= 1e4 else f"{n:g}"


def _flop(n: float) -> str:
    unit, scale = next(((u, k) for u, k in (("PFLOP", 1e15), ("TFLOP", 1e12), ("GFLOP", 1e9)) if n >= k),
                       ("MFLOP", 1e6))
    return f"{n / scale:.3g} {unit}"


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**28 else f"{n / 2**20:.1f} MiB"


def _duration(seconds: float) -> str:
    for unit, scale in (("h", 3600), ("min", 60), ("s", 1)):
        if seconds >= scale:
            return f"{seconds / scale:.1f} {unit}"
    return f"{seconds * 1e3:.0f} ms"


def format_plan(p: Plan, cfg: Config) -> list[str]:
    """The plan as printed lines."""
    e, f, s = p.memory, p.flops, p.sample
    enc = ", ".join(f"{k} {_b(v)}" for k, v in p.encoders.items())
    lines = [
        "dry run: the run would start (configs read, no weights; the model built on the meta device)",
        f"  models      {cfg.model.preset} from {p.model_from}",
        f"  optimizer   AdamW, injection {cfg.model.injection}; groups "
        + ", ".join(f"{n} {_b(k)} lr {lr:g} wd {wd:g}" for n, k, lr, wd in p.groups),
        f"  parameters  trainable {_b(p.trainable)}; frozen backbone {_b(p.frozen_backbone)}; frozen encoders {enc} "
        f"({'loaded' if p.encoders_loaded else 'not loaded: precomputed shards'})",
        f"  data        {p.samples} samples in {p.shards} shards ({s.kind}); read {s.key}: motion {s.motion_tokens} "
        f"tokens, objects {s.object_tokens}",
        f"  batch       {cfg.data.batch_size} per process x {p.world} processes x {cfg.train.grad_accum} "
        "accumulation = "
        f"{p.global_batch} per step ({p.parallelism}); {p.steps_per_epoch:g} steps per epoch; train.max_steps "
        f"{cfg.train.max_steps} = {cfg.train.max_steps / p.steps_per_epoch:.2f} epochs",
        f"  tokens      {p.tokens} latent tokens per sample ({p.latent[0]}x{p.latent[1]}x{p.latent[2]} latents), "
        f"{p.text_tokens} text tokens",
        f"  FLOPs       {_flop(f.model)} per sample (model FLOPs; {_flop(f.hardware)} executed with recompute), "
        f"{_flop(f.model * p.global_batch)} per step",
        f"  memory      ~{_gib(e.total)} per GPU: frozen backbone {_gib(e.frozen_backbone)} (replicated), frozen "
        f"encoders {_gib(e.frozen_encoders)}, trainable weights+grads+AdamW {_gib(e.trainable_state)} ({p.parallelism} "
        f"over {p.world}), buffers {_gib(e.buffers)}, activations {_gib(e.activations)} "
        f"({cfg.model.activation_checkpointing} checkpointing, {cfg.data.batch_size} x {p.tokens} tokens); "
        "model/memory.py",
        f"  time        at {MFU:.0%} MFU of {p.peak_of} ({p.peak_tflops:g} TFLOP/s dense bf16): "
        f"{_duration(p.step_seconds)} per step, {_duration(p.step_seconds * p.steps_per_epoch)} per epoch, "
        f"{_duration(p.step_seconds * cfg.train.max_steps)} for train.max_steps",
    ]
    return lines + [f"  note        {n}" for n in p.notes]


def dry_run(cfg: Config, *, world_size: int | None = None) -> Plan:
    """Check and plan (make_plan) and print the plan on rank 0."""
    h = host(world_size)
    deepspeed = os.environ.get("ACCELERATE_USE_DEEPSPEED", "").lower() == "true"
    plan = make_plan(cfg, h, deepspeed_launch=deepspeed)
    if h.rank == 0:
        print("\n".join(format_plan(plan, cfg)), flush=True)
    return plan
