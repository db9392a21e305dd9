"""The run configuration: dataclass defaults <- YAML (`--config FILE`) <- `dotted.key=value` overrides.

Each field's help text is its documentation (`python train/main.py --help` lists them). Loading
and type checking live in `core/config_io.py`; this file is only the schema.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from core.clip_shape import shape_problem
from core.config_io import AT_LEAST_1, FINITE, NON_NEGATIVE, POSITIVE, SEED, UNIT, Domain, doc

# The model presets (model/presets.py holds their dimensions): the real ones, a tiny twin built in code, and the
# small backbone this package pretrains on the synthetic world for its benchmark (bench/backbone/).
REAL_PRESET = "wan2.1-vace-1.3b"
TINY_PRESET = "tiny"
SYNTHETIC_PRESET = "synthetic"
PRESETS = (TINY_PRESET, REAL_PRESET, SYNTHETIC_PRESET)
# The trainable parameters' groups (model.conditioned.PARAM_GROUPS says which parameters each holds).
PARAM_GROUP_NAMES = ("gate", "cond_attn", "cond_tokens", "encoders", "vace")
# A group's own defaults, where it is not optim.lr and optim.weight_decay: the injection gates learn 100x faster
# and are not decayed, so that a scalar gate can open at the paper's learning rate (docs/architecture.md,
# Conditioning injection; optim.groups.gate.lr_scale=1 is the paper's single rate).
GROUP_DEFAULTS = {"gate": dict(lr_scale=100.0, weight_decay=0.0)}


@dataclass(kw_only=True)
class ModelConfig:
    preset: Literal["tiny", "wan2.1-vace-1.3b", "synthetic"] = doc(
        "tiny", "model dimensions: 'tiny' (built in code), the real 1.3B, or 'synthetic' (the benchmark's pretrained "
        "small backbone, bench/backbone/; weights from model.pretrained)")
    pretrained: str | None = doc(
        None, "diffusers Wan2.1-VACE directory (transformer/, vae/, text_encoder/, tokenizer/) or hub id "
        "(Wan-AI/Wan2.1-VACE-1.3B-diffusers, read from the hub cache; offline with HF_HUB_OFFLINE=1); "
        "none = tiny preset"
    )
    pretrained_revision: str | None = doc(
        None, "hub revision (branch, tag or commit) of model.pretrained when it is a hub id; none = main "
        "(ID@REV says the same)")
    image_encoder: str | None = doc(
        None, "CLIPVisionModel directory or hub id: a CLIP vision model with its preprocessor_config.json, the "
        "image_encoder/ folder of a diffusers image-to-video pipeline (processor from its sibling image_processor/), "
        "or that pipeline's root (Wan-AI/Wan2.1-I2V-14B-480P-Diffusers); required with pretrained")
    image_encoder_revision: str | None = doc(
        None, "hub revision of model.image_encoder when it is a hub id; none = main")
    image_processor: str | None = doc(
        None, "CLIPImageProcessor directory or hub id (holds preprocessor_config.json); none = the one next to "
        "model.image_encoder")
    seed: int = doc(0, "seed of the tiny preset's random weights", domain=SEED)
    embed_dim: int = doc(64, "width of the task/embodiment encoders and of z_task, z_emb (paper: 64)",
                         domain=AT_LEAST_1)
    encoder_heads: int = doc(4, "attention heads of the encoders' self-attention layer", domain=AT_LEAST_1)
    num_cond_tokens: int = doc(4, "tokens per embedding fed to the adapter's decoupled cross-attention",
                               domain=AT_LEAST_1)
    vace_scale: float = doc(1.0, "scale of the adapter hints added to the DiT blocks (paper: 1.0)", domain=NON_NEGATIVE)
    injection: Literal["gate", "channel_gate", "zero_proj"] = doc(
        "gate", "how the decoupled cross-attention starts closed (the model is pretrained VACE) and opens: gate = its "
        "output times a zero-initialised scalar, channel_gate = one such gate per channel, zero_proj = a "
        "zero-initialised output projection (ControlNet); docs/architecture.md, Conditioning injection")
    max_text_len: int | None = doc(None, "UMT5 prompt length; none = 512 (real) or 16 (tiny)", domain=AT_LEAST_1)
    backbone_dtype: Literal["float32", "bfloat16"] = doc("float32", "dtype of the frozen backbone and encoders")
    activation_checkpointing: Literal["none", "full", "selective"] = doc(
        "none", "per block: full = recompute the whole block in backward; selective = keep the matmul and "
        "attention outputs, recompute the rest (norms, modulation, activations)")
    compile: bool = doc(False, "torch.compile each DiT block and each adapter block's attention and MLP")
    attention_backend: str | None = doc(
        None, "diffusers attention backend of every attention (e.g. _flash_3 for FlashAttention 3, _native_cudnn, "
        "flash); none = PyTorch SDPA, which picks its flash / cuDNN / efficient kernel itself")

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ValueError(f"model.preset: {self.preset!r} is not one of {PRESETS}")
        if self.preset != "tiny" and not self.pretrained:
            raise ValueError(f"model.pretrained: required for preset {self.preset!r} (the diffusers Wan2.1-VACE "
                             "directory or hub id)")
        if self.pretrained and not self.image_encoder:
            raise ValueError("model.image_encoder: required when model.pretrained is set (a CLIPVisionModel directory "
                             "or hub id)")
        if self.embed_dim % self.encoder_heads:
            raise ValueError(
                f"model.embed_dim: {self.embed_dim} is not divisible by encoder_heads={self.encoder_heads}")


@dataclass(kw_only=True)
class DataConfig:
    shards: str | None = doc("runs/demo-data", "shard directory, glob or brace pattern of WebDataset tars (required)")
    batch_size: int = doc(4, "clips per micro-batch on each process", domain=AT_LEAST_1)
    global_batch_size: int | None = doc(
        None, "clips per optimizer step over all processes; must equal batch_size x processes x train.grad_accum"
    , domain=AT_LEAST_1)
    shuffle: bool = doc(True, "shuffle shard order and samples (seeded by train.seed and the epoch)")
    num_frames: int = doc(17, "frames per clip; must be 4k+1 for the Wan VAE (paper: 81)", domain=AT_LEAST_1)
    height: int = doc(64, "clip height in pixels; a multiple of 16 (paper: 480)", domain=Domain(lo=16))
    width: int = doc(64, "clip width in pixels; a multiple of 16 (paper: 832)", domain=Domain(lo=16))
    fps: float = doc(15.0, "clip frame rate; stored clips are stepped down to it (paper: 15)", domain=POSITIVE)
    num_workers: int = doc(0, "loader worker processes per rank (0 = read in the training process)",
                           domain=NON_NEGATIVE)
    chunk_size: int = doc(64, "samples per shuffled read chunk (the in-shard shuffle window)", domain=AT_LEAST_1)
    max_bad_fraction: float = doc(0.05, "stop when more than this fraction of samples is bad", domain=UNIT)
    mask: Literal["tracked", "box", "frame_box", "fixed_box"] = doc(
        "tracked", "the agent mask the model redraws: tracked = as stored (its shape shows the agent); box = the box "
        "the agent sweeps over the clip; frame_box = each frame's box; fixed_box = a box of one size (half the "
        "frame's sides) centred on each frame's agent (data/masks.py)")
    allow_departures: list[Literal["all_ones_mask", "empty_mask", "no_objects", "one_embodiment_image"]] = doc(
        factory=list, help="train on a shard set the method cannot learn from as the paper does, naming what it lacks "
        "(refused otherwise, before a weight is read; data/fitness.py, the same names as the other commands' "
        "--allow-departures): all_ones_mask (clips whose agent mask is all ones: PH2D before data.trajectories), "
        "empty_mask (masks that cover no agent), no_objects (no object trajectories), one_embodiment_image (one image "
        "for all clips of an embodiment)")

    def __post_init__(self):
        if not self.shards:
            raise ValueError("data.shards: required (a shard directory, glob or brace pattern)")
        problem = shape_problem(self.num_frames, self.height, self.width,
                                names=("data.num_frames", "data.height", "data.width"))
        if problem:
            raise ValueError(problem)


@dataclass(kw_only=True)
class LossConfig:
    lambda_dis: float = doc(1.0, "weight of L_disentangle, the CLUB bound (paper: 1.0; 0 = ablation)",
                            domain=NON_NEGATIVE)
    lambda_task: float = doc(0.5, "weight of L_task_contrast (paper: 0.5)", domain=NON_NEGATIVE)
    lambda_emb: float = doc(0.5, "weight of L_emb_contrast (paper: 0.5)", domain=NON_NEGATIVE)
    contrast: Literal["supcon", "infonce"] = doc(
        "supcon", "the form of both contrastive losses: supcon = SupCon's L_out (every same-class sample a positive, "
        "all others in the denominator); infonce = the paper's Eq. 2 (one positive against the other classes' "
        "samples; with loss.temperature=1 its cosine similarity without temperature); train/losses.py")
    temperature: float = doc(0.1, "temperature of both contrastive losses (the paper's Eq. 2 has none: 1)",
                             domain=POSITIVE)
    sigma_shift: float = doc(5.0, "Wan's timestep shift of the sampled sigmas (5.0 at 480p)", domain=POSITIVE)
    sigma_density: Literal["uniform", "logit_normal"] = doc("uniform", "density of sigma before the shift")
    logit_mean: float = doc(0.0, "mean of the logit-normal density", domain=FINITE)
    logit_std: float = doc(1.0, "std of the logit-normal density", domain=POSITIVE)


@dataclass(kw_only=True)
class ClubConfig:
    lr: float = doc(1e-4, "AdamW learning rate of the CLUB estimator (paper: 1e-4)", domain=POSITIVE)
    weight_decay: float = doc(0.0, "AdamW weight decay of the estimator", domain=NON_NEGATIVE)
    hidden_dim: int = doc(128, "hidden width of the estimator's mean and log-variance heads", domain=AT_LEAST_1)
    main_every: int = doc(10, "the main model gets lambda_dis * L_disentangle every this many steps (paper: 10)",
                          domain=AT_LEAST_1)
    estimator_steps: int = doc(10, "AdamW steps of the estimator per training step, on the step's embeddings "
                                   "(the paper: 1; one is too few for the bound's gradient to remove anything, "
                                   "docs/architecture.md)", domain=AT_LEAST_1)
    standardize: bool = doc(True, "the estimator reads batch-standardised z_task and predicts L2-normalised z_emb, "
                                  "so the bound is scale-free; false = raw embeddings, as in the CLUB reference")
    hinge: bool = doc(True, "the main model minimises max(bound - margin, 0): no gradient from a bound within "
                            "the margin (docs/architecture.md, Departures from the paper); false = the bound itself, "
                            "as in the paper")
    null_margin: bool = doc(True, "with club.hinge, the margin follows the batch: the bound's 95th percentile over 16 "
                                  "shufflings of the gathered batch's (z_task, z_emb) pairs, its null "
                                  "(train/objective.py); false = the constant club.margin")
    margin: float = doc(0.2, "with club.hinge and club.null_margin=false, the constant margin: a bound at or below "
                             "it gives the main model no gradient; 0 = the plain hinge, max(bound, 0)",
                        domain=NON_NEGATIVE)
    warmup_steps: int = doc(0, "linear warm-up of the estimator's learning rate", domain=NON_NEGATIVE)


@dataclass(kw_only=True)
class ParamGroupConfig:
    lr_scale: float | None = doc(None, "the group's learning rate is optim.lr times this; none = the group's default "
                                       "(gate: 100, the others: 1)", domain=POSITIVE)
    weight_decay: float | None = doc(None, "the group's AdamW weight decay; none = the group's default (gate: 0, "
                                           "the others: optim.weight_decay)", domain=NON_NEGATIVE)


@dataclass(kw_only=True)
class OptimConfig:
    lr: float = doc(1e-5, "AdamW learning rate of encoders and adapter (paper: 1e-5)", domain=POSITIVE)
    weight_decay: float = doc(0.01, "AdamW weight decay", domain=NON_NEGATIVE)
    betas: tuple[float, float] = doc((0.9, 0.999), "AdamW betas", domain=Domain(lo=0, hi=1, hi_open=True))
    warmup_steps: int = doc(0, "linear learning-rate warm-up", domain=NON_NEGATIVE)
    schedule: Literal["constant", "cosine"] = doc("constant", "learning-rate schedule after warm-up")
    grad_clip: float = doc(1.0, "clip the global gradient norm; 0 = off", domain=NON_NEGATIVE)
    groups: dict[str, ParamGroupConfig] = doc(
        factory=dict, help="per parameter group (gate, cond_attn, cond_tokens, encoders, vace: "
        "model.conditioned.PARAM_GROUPS), its lr_scale and weight_decay, e.g. optim.groups.encoders.lr_scale=3; a "
        "group not named here has its defaults: the gates 100x optim.lr without decay, the others optim.lr and "
        "optim.weight_decay")

    def group_settings(self, name: str) -> tuple[float, float]:
        """(lr_scale, weight_decay) of a parameter group: optim.groups.<name>, else GROUP_DEFAULTS, else
        (1, optim's)."""
        given, default = self.groups.get(name), GROUP_DEFAULTS.get(name, {})
        scale = given.lr_scale if given and given.lr_scale is not None else default.get("lr_scale", 1.0)
        decay = given.weight_decay if given and given.weight_decay is not None else default.get(
            "weight_decay", self.weight_decay)
        return scale, decay

    def __post_init__(self):
        unknown = sorted(set(self.groups) - set(PARAM_GROUP_NAMES))
        if unknown:
            raise ValueError(f"optim.groups: {', '.join(unknown)} names no parameter group; the groups are "
                             f"{', '.join(PARAM_GROUP_NAMES)}")


@dataclass(kw_only=True)
class TrainRunConfig:
    name: str = doc("default", "run name; the run directory is output_dir or runs/<name> (configs/demo.yaml: demo)")
    output_dir: str | None = doc(None, "run directory (config, metrics, export); none = runs/<name>")
    max_steps: int = doc(40, "optimizer steps to run", domain=AT_LEAST_1)
    seed: int = doc(0, "seed of data order, noise and sigma sampling", domain=SEED)
    device: Literal["auto", "cpu", "cuda"] = doc("auto", "where to train; auto = cuda when available")
    max_nonfinite: int = doc(3, "stop after this many consecutive steps with a non-finite loss or gradient",
                             domain=AT_LEAST_1)
    grad_accum: int = doc(1, "micro-batches per optimizer step (gradient accumulation)", domain=AT_LEAST_1)
    resume: str = doc("auto", "auto = newest complete checkpoint of this run, never, or a checkpoint directory: one of "
                              "this run's, or another run's to continue in a new, empty output_dir (recorded there)")
    stop_after_steps: int | None = doc(None, "save and stop after this many steps of this invocation "
                                             "(time-limited jobs)", domain=AT_LEAST_1)
    peak_tflops: float | None = doc(None, "device peak (dense bf16 TFLOP/s) for the logged MFU; none = from the "
                                          "GPU's name", domain=POSITIVE)
    record_keys: bool = doc(False, "write each step's sample keys to <run>/keys-rank-N.jsonl (data-order audits)")
    parallelism: Literal["auto", "fsdp", "deepspeed", "single"] = doc(
        "auto", "fsdp = FSDP2 over the processes (auto: with several, unless launched with a DeepSpeed "
        "config), deepspeed = ZeRO via DeepSpeed, single = one process"
    )


@dataclass(kw_only=True)
class CheckpointConfig:
    every_steps: int = doc(0, "write a checkpoint every this many steps (0 = only at the end and on preemption)",
                           domain=NON_NEGATIVE)
    every_minutes: float = doc(0.0, "also write one when this many minutes passed since the last (0 = off)",
                               domain=NON_NEGATIVE)
    keep: int = doc(2, "complete checkpoints to keep (>= 2: the newest may be the one being replaced)",
                    domain=Domain(lo=2))
    async_save: bool = doc(False, "write checkpoints in a background thread (shorter stall; needs a process group)")
    export_every_save: bool = doc(False, "also write an export next to every checkpoint")


@dataclass(kw_only=True)
class CommConfig:
    """How long a rank may wait for the others (core/watchdog.py; docs/training.md, "When a rank fails"): a phase or a
    collective that lasts longer ends the whole job with one line naming the rank at fault. torchtitan's
    comm.init_timeout_seconds / comm.train_timeout_seconds."""

    init_timeout_s: float = doc(300.0, "seconds for start-up, the first step, each checkpoint write or load, "
                                       "validation and the export (raise it where checkpoints are slow to write)",
                                domain=POSITIVE)
    train_timeout_s: float = doc(100.0, "seconds for each phase of every later step (reading a batch, forward and "
                                        "backward, the step's agreement), a wait for the other ranks included",
                                 domain=POSITIVE)


# Wan's default negative prompt, in the English that diffusers' Wan pipeline examples pass (Wan's own
# `sample_neg_prompt` is the Chinese original of the same list).
WAN_NEGATIVE_PROMPT = (
    "Bright tones, overexposed, static, blurred details, subtitles, style, works, paintings, images, static, "
    "overall gray, worst quality, low quality, JPEG compression residue, ugly, incomplete, extra fingers, poorly "
    "drawn hands, poorly drawn faces, deformed, disfigured, misshapen limbs, fused fingers, still picture, messy "
    "background, three legs, many people in the background, walking backwards"
)


@dataclass(kw_only=True)
class SamplerConfig:
    """The sampler an export records as its default (inference.Pipeline and evaluation.evaluate use it), and the one
    place its defaults are written (inference.pipeline.Settings is this plus the model's vace_scale): diffusers'
    WanVACEPipeline's (50 steps, guidance 5.0) with its published UniPC scheduler at 480p (flow_prediction,
    use_flow_sigmas, flow_shift 3.0) and Wan's negative prompt."""

    scheduler: Literal["unipc", "euler"] = doc("unipc", "unipc = WanVACEPipeline's UniPCMultistepScheduler; euler = "
                                                        "FlowMatchEulerDiscreteScheduler")
    steps: int = doc(50, "denoising steps (paper: 50)", domain=AT_LEAST_1)
    guidance_scale: float = doc(5.0, "classifier-free guidance on the prompt (<= 1: off)", domain=NON_NEGATIVE)
    shift: float = doc(3.0, "the scheduler's flow shift (Wan: 3.0 at 480p, 5.0 at 720p)", domain=POSITIVE)
    negative_prompt: str = doc(WAN_NEGATIVE_PROMPT, "the prompt classifier-free guidance steers away from (Wan's)")
    agent_words: Literal["keep", "neutral"] = doc(
        "keep", "ours, not WanVACEPipeline's: keep = the backbone's text cross-attention reads the source prompt as it "
        "is; neutral = with its agent words replaced by 'the agent' (data.prompts), so that only z_emb names the "
        "embodiment (z_task reads it as it is)")


@dataclass(kw_only=True)
class EvalConfig:
    shards: str | None = doc(None, "held-out raw shards for periodic validation; none = no validation")
    every_steps: int = doc(0, "validate every this many steps (0 = never)", domain=NON_NEGATIVE)
    max_clips: int = doc(16, "held-out clips per validation (split across ranks)", domain=AT_LEAST_1)
    steps: int = doc(10, "denoising steps when validating (the paper samples with 50)", domain=AT_LEAST_1)
    videos: int = doc(2, "held-out clips whose videos (source | masked context | generated | target) are logged",
                      domain=NON_NEGATIVE)
    swap_clips: int = doc(4, "held-out clips rendered again with another embodiment's z_emb: the embodiment-swap "
                             "effect inside and outside the agent mask (0 = off)", domain=NON_NEGATIVE)
    plots: bool = doc(True, "also log the latent-space pictures of the held-out set (t-SNE, correlation heatmap)")


@dataclass(kw_only=True)
class WandbConfig:
    mode: Literal["disabled", "offline", "online"] = doc(
        "disabled", "wandb mode; the API key is read from the environment (WANDB_API_KEY) only, never from a config")
    project: str = doc("xembody", "wandb project")
    entity: str | None = doc(None, "wandb entity (team)")
    tags: list[str] = doc(factory=list, help="wandb run tags")


@dataclass(kw_only=True)
class LoggingConfig:
    every: int = doc(5, "record the step's scalars (console, metrics.jsonl, wandb) every this many steps",
                     domain=AT_LEAST_1)
    progress: bool = doc(True, "a progress bar on rank 0's console (step, loss, samples/s, ETA)")
    wandb: WandbConfig = doc(factory=WandbConfig, help="experiment tracking")


@dataclass(kw_only=True)
class Config:
    model: ModelConfig = doc(factory=ModelConfig, help="models and dimensions")
    data: DataConfig = doc(factory=DataConfig, help="training data")
    loss: LossConfig = doc(factory=LossConfig, help="objective")
    club: ClubConfig = doc(factory=ClubConfig, help="CLUB estimator and its schedule")
    optim: OptimConfig = doc(factory=OptimConfig, help="main optimizer")
    train: TrainRunConfig = doc(factory=TrainRunConfig, help="the run")
    checkpoint: CheckpointConfig = doc(factory=CheckpointConfig, help="checkpoints and resume")
    comm: CommConfig = doc(factory=CommConfig, help="collective timeouts: how long a rank waits for the others")
    eval: EvalConfig = doc(factory=EvalConfig, help="periodic validation")
    sampler: SamplerConfig = doc(factory=SamplerConfig, help="the sampler the export records for inference")
    logging: LoggingConfig = doc(factory=LoggingConfig, help="metrics, console and wandb")


# Settings a resumed run may change; every other key must equal the checkpoint's config.yaml (checkpoints/resume.py).
RESUMABLE_CHANGES = (
    "train.max_steps", "train.resume", "train.stop_after_steps", "train.device",
    "train.max_nonfinite", "train.record_keys", "train.peak_tflops", "data.num_workers", "data.shards",
    "model.pretrained", "model.image_encoder",
    # Where the frozen weights are read from.
    "model.pretrained_revision", "model.image_encoder_revision", "model.image_processor",
    "checkpoint", "comm", "eval", "logging", "sampler",
)

# Settings that are the horizon of a schedule, with the settings under which they are: each, a key of
# RESUMABLE_CHANGES, may change on resume only while no schedule decays over it (checkpoints/resume.py), else the
# resumed run's learning rates would not be the uninterrupted run's (train.stop_after_steps stops a run earlier
# without moving its horizon). The CLUB estimator's schedule is constant after its warm-up: no horizon.
HORIZONS = {"train.max_steps": {"optim.schedule": "cosine"}}

# Keys added after runs were written, each with the value that behaves as those runs did: a checkpoint whose
# config.yaml lacks the key resumes in a run that sets that value (checkpoints/resume.py). A new key that changes
# what a run does gets an entry here.
PREDATING = {"club.margin": 0.0, "loss.contrast": "supcon", "club.null_margin": False}

# Where a run sits and what it is called, not what it is: not compared either, so that a run directory can move
# (scratch <-> project storage), be named by a relative or an absolute path, or continue another run's checkpoint
# (train.resume=PATH).
LOCATION = ("train.output_dir", "train.name")
