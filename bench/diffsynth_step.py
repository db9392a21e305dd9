"""Side by side: DiffSynth-Studio's own Wan2.1-VACE-1.3B training step and ours, timed in one process.

    python -m bench.diffsynth_step [--preset tiny|wan2.1-vace-1.3b] [--frames 81 --height 480 --width 832]
                                   [--batch 1] [--steps 3] [--warmup 2] [--checkpointing full] [--compile]
                                   [--dtype bf16] [key=value ...]

Ours: the trainer's own step exactly as `python -m bench.train` times it (train/step.py, built by
train/setup.py; `key=value` overrides go to our run config).

Theirs: what DiffSynth-Studio's `examples/wanvideo/model_training/train.py` runs for Wan2.1-VACE-1.3B with
`--trainable_models vace --task sft:train` (training from the inputs its `sft:data_process` task cached:
latents, prompt embedding, VACE context), built from the `diffsynth` package's own code: `WanVideoPipeline`
holding its `WanModel` (the DiT, at the extra_kwargs that diffsynth/configs/model_configs.py gives the
Wan2.1-VACE-1.3B checkpoint) and `VaceWanModel` (its 1.3B defaults), random weights in bf16 on the device (the
dtype its trainer loads in; no weight files exist on the device, so `from_pretrained` is replaced by the
constructors), then its `DiffusionTrainingModule.split_pipeline_units("sft:train")` and
`switch_pipe_to_training_mode` (1000 training timesteps, everything frozen but `vace`), the example's
`WanTrainingModule.forward` (the pipeline units, then `FlowMatchSFTLoss`; that class lives in the example
script, outside the package, so its three-line forward is repeated here), and the loop body of its
`launch_training_task`: backward, AdamW(lr, weight_decay=1e-2) over the trainable parameters, ConstantLR,
zero_grad. Its trainer always checkpoints every block (`use_gradient_checkpointing`; it forces it on), so
`--checkpointing none` turns it off there too and `full`/`selective` both mean its per-block checkpointing.

Equal work, and where it is not equal (printed with the result):
- same shape, batch, latents, VACE context (96 channels), 512 prompt tokens of UMT5 width, bf16 frozen DiT,
  15 trainable VACE blocks, flow-matching MSE, one AdamW step, same attention kernel family (both call
  torch SDPA; theirs would use flash-attn or SageAttention if installed, the GPU image has neither);
- ours does more: the decoupled cross-attention to the condition tokens in each adapter block, the task and
  embodiment encoders, contrastive and CLUB losses and the CLUB estimator's steps (`club.estimator_steps=0`
  removes those), and keeps float32 master weights under bf16 autocast (theirs trains bf16 weights with bf16
  AdamW state);
- theirs draws one timestep per batch (ours one per sample) and reads batch > 1 as one tensor (its own
  data loader gives batch 1).
The tiny preset (DRY runs) uses theirs at the same widths with 1 head of 32 (its 3-D RoPE splits a head of
16 unevenly); the figures at tiny shapes are per-op overhead and say nothing about the GPU.
"""

from __future__ import annotations

import itertools
import os
import statistics

import torch

from bench import train as bench_train
from core.cli import Parser
from core.clip_shape import latent_shape
from core.config import REAL_PRESET
from model import flops as flop_model
from model import presets

# diffsynth/configs/model_configs.py, Wan2.1-VACE-1.3B (model hash a61453409b67cd3246cf0c3bebad47ba).
DIT_1_3B = dict(has_image_input=False, patch_size=[1, 2, 2], in_dim=16, dim=1536, ffn_dim=8960, freq_dim=256,
                text_dim=4096, out_dim=16, num_heads=12, num_layers=30, eps=1e-06)
VACE_1_3B = dict(vace_layers=tuple(range(0, 30, 2)), vace_in_dim=96, patch_size=(1, 2, 2), has_image_input=False,
                 dim=1536, num_heads=12, ffn_dim=8960, eps=1e-6)
T = presets.TINY_TRANSFORMER
DIT_TINY = dict(DIT_1_3B, dim=T["num_attention_heads"] * T["attention_head_dim"], ffn_dim=T["ffn_dim"],
                freq_dim=T["freq_dim"], text_dim=T["text_dim"], num_heads=1, num_layers=T["num_layers"])
VACE_TINY = dict(VACE_1_3B, vace_layers=tuple(T["vace_layers"]), dim=DIT_TINY["dim"], num_heads=1, ffn_dim=T["ffn_dim"])


def diffsynth_step(args, batch: int, device: torch.device):
    """(step function, trainable parameter count, DiffSynth version) of DiffSynth-Studio's training step."""
    import diffsynth
    from diffsynth.diffusion import DiffusionTrainingModule, FlowMatchSFTLoss
    from diffsynth.models.wan_video_dit import WanModel
    from diffsynth.models.wan_video_vace import VaceWanModel
    from diffsynth.pipelines.wan_video import WanVideoPipeline

    real = args.preset == REAL_PRESET
    dtype = torch.bfloat16 if args.bf16 else torch.float32
    checkpointing = args.checkpointing != "none"

    class WanTraining(DiffusionTrainingModule):
        """The example's WanTrainingModule for `--trainable_models vace --task sft:train`, models built at random."""

        def __init__(self):
            super().__init__()
            torch.manual_seed(0)
            self.pipe = WanVideoPipeline(device=device, torch_dtype=dtype)
            with torch.device(device):
                self.pipe.dit = WanModel(**(DIT_1_3B if real else DIT_TINY)).to(dtype)
                self.pipe.vace = VaceWanModel(**(VACE_1_3B if real else VACE_TINY)).to(dtype)
            self.pipe = self.split_pipeline_units("sft:train", self.pipe, "vace")
            self.switch_pipe_to_training_mode(self.pipe, "vace", task="sft:train")
            if args.compile:
                self.pipe.compile_pipeline()

        def forward(self, data, inputs=None):  # WanTrainingModule.forward
            inputs = self.transfer_data_to_device(inputs, self.pipe.device, self.pipe.torch_dtype)
            for unit in self.pipe.units:
                inputs = self.pipe.unit_runner(unit, self.pipe, *inputs)
            return FlowMatchSFTLoss(self.pipe, **inputs[0], **inputs[1])

    model = WanTraining()
    optimizer = torch.optim.AdamW(model.trainable_modules(), lr=5e-5, weight_decay=1e-2)
    scheduler = torch.optim.lr_scheduler.ConstantLR(optimizer)

    # The cached inputs of its sft:data_process task, at our shape (random values; the cost does not depend on them).
    t, h, w = latent_shape(args.frames, args.height, args.width)
    text_len, text_dim = bench_train.TEXT[args.preset]
    g = torch.Generator(device=device).manual_seed(0)
    rnd = lambda *shape: torch.randn(*shape, generator=g, device=device).to(dtype)  # noqa: E731
    shared = dict(input_latents=rnd(batch, 16, t, h, w), latents=rnd(batch, 16, t, h, w),
                  vace_context=rnd(batch, 96, t, h, w), vace_scale=1, height=args.height, width=args.width,
                  num_frames=args.frames, cfg_scale=1, tiled=False, rand_device=device, cfg_merge=False,
                  use_gradient_checkpointing=checkpointing, use_gradient_checkpointing_offload=False,
                  max_timestep_boundary=1.0, min_timestep_boundary=0.0)
    inputs = (shared, dict(context=rnd(batch, text_len, text_dim)), {})

    def step():  # launch_training_task's loop body (accelerator.backward is loss.backward on one process)
        loss = model({}, inputs=inputs)
        loss.backward()
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad()
        return loss

    trainable = sum(p.numel() for p in model.trainable_modules())
    return step, trainable, getattr(diffsynth, "__version__", None) or _version("diffsynth")


def _version(name: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return "?"


def _time(step, device, args) -> tuple[float, float]:
    """(median step seconds, peak GiB or nan) of `step` after warm-up."""
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    try:
        times = bench_train.measure(step, device, args.warmup, args.steps)
    except torch.OutOfMemoryError:
        return float("nan"), float("inf")
    mem = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else float("nan")
    return statistics.median(times), mem


def _free(device):
    import gc

    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()


def main(argv=None) -> None:
    parser = Parser(prog="python -m bench.diffsynth_step", description=__doc__.split("\n\n")[0])
    bench_train.step_arguments(parser, batch="1", steps=3, checkpointing="full",
                               compile_help="ours: model.compile; theirs: pipe.compile_pipeline()")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="our run-config overrides")
    args = parser.parse_args(argv)
    bench_train.check_shape(parser, args)
    args.attention_backend, args.peak_tflops = None, None  # what bench.train's config builder reads

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    args.bf16 = (args.dtype or ("bf16" if device.type == "cuda" else "fp32")) == "bf16"
    dtype = torch.bfloat16 if args.bf16 else torch.float32
    name = torch.cuda.get_device_name() if device.type == "cuda" else f"CPU ({os.cpu_count()} cores)"
    peak = flop_model.peak_tflops_of(name) if device.type == "cuda" else None
    shape = f"{args.frames}x{args.height}x{args.width}"
    print(f"side by side: {name}  torch {torch.__version__}  preset {args.preset}  {dtype}  checkpointing "
          f"{args.checkpointing} (theirs: {'per block' if args.checkpointing != 'none' else 'off'})  "
          f"compile {args.compile}")
    print(f"{'shape':<12} {'batch':>5} {'ours s':>9} {'theirs s':>9} {'theirs/ours':>11} {'ours MFU':>8} "
          f"{'ours GiB':>8} {'theirs GiB':>10}  theirs trainable")
    for batch in args.batch:
        cfg = bench_train.bench_config(args, batch)
        ours = bench_train.build_step(cfg, device)
        batches = bench_train.random_batches(cfg, device, dtype)
        x = next(batches)["features"]
        per_sample = flop_model.step_flops(ours.flop_dims(x["latents"], x)).model
        counter = itertools.count()
        # the step's parts bound as defaults: the lambda is gone before the `del` below frees them
        ours_s, ours_mem = _time(lambda ours=ours, batches=batches: ours(batches, next(counter)), device, args)
        del ours, batches, x
        _free(device)
        theirs, trainable, version = diffsynth_step(args, batch, device)
        theirs_s, theirs_mem = _time(theirs, device, args)
        del theirs
        _free(device)
        mfu = f"{flop_model.mfu(per_sample * batch / ours_s, peak):.1%}" if peak and ours_s == ours_s else "-"
        print(f"{shape:<12} {batch:>5} {ours_s:>9.4f} {theirs_s:>9.4f} {theirs_s / ours_s:>10.2f}x {mfu:>8} "
              f"{ours_mem:>8.2f} {theirs_mem:>10.2f}  {trainable / 1e6:.4g} M (diffsynth {version})", flush=True)
    print("theirs/ours > 1: ours is faster (target >= 1.4 at equal work). Ours also runs the condition tokens' "
          "cross-attention, encoders, contrastive + CLUB losses and the estimator's steps, with float32 master "
          "weights; theirs trains bf16 weights, one timestep per batch (see bench/diffsynth_step.py).")


if __name__ == "__main__":
    main()
