"""Training-step benchmark: step time, throughput, achieved TFLOP/s, MFU, peak memory, attention backend.

    python -m bench.train [--preset tiny|wan2.1-vace-1.3b] [--frames 17 --height 64 --width 64]
                          [--batch 1,2] [--steps 5] [--warmup 2] [--compile] [--checkpointing none|full|selective]
                          [--dtype bf16] [--stream precomputed] [key=value ...]

Times the trainer's own step (train/step.py, built by train/setup.py's `training_step`, as a run builds
it): forward, FM + contrastive + CLUB losses with the embeddings gathered, backward, the main AdamW, and
the CLUB estimator's `club.estimator_steps` AdamW steps, with the run's config (defaults, then
`key=value` overrides, e.g. `club.estimator_steps=1`). The conditioned model is built at the preset with
random weights (no downloads; the frozen backbone and the trainable parts exactly as training has them)
and fed random batches of the precomputed kind (latents, VACE context, UMT5 and CLIP features), timed
with device events after warm-up. FLOPs come from model/flops.py. Prints one table, plus the data
stream's rate at the same shape (bench/data.py) and the loader cores that rate needs to keep up with the
step. With `--stream precomputed` the step reads its batches from the real stream instead (data/stream.py's
ShardStream over precomputed shards of that shape written to a temporary directory, with the config's
`data.num_workers`), and the table's last column is the measured data-wait fraction: the time the step spent
in `next(batches)` (train/step.py's StepStats.data_wait_s) over the timed steps' time. Runs on CPU (tiny
shapes) and CUDA.
"""

from __future__ import annotations

import argparse
import itertools
import os
import statistics
import time

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from core.config import REAL_PRESET, Config
from core.cli import Parser
from core.clip_shape import latent_shape, shape_problem
from core.config_io import AT_LEAST_1, NON_NEGATIVE, POSITIVE, ConfigError, Domain, load_config
from model import build, presets
from model import flops as flop_model
from model.frozen import FrozenModels
from train import setup
from train.step import TrainStep

TEXT = {"tiny": (presets.TINY_MAX_TEXT_LEN, presets.TINY_TRANSFORMER["text_dim"]), REAL_PRESET: (512, 4096)}
IMAGE = {"tiny": (17, presets.TINY_CLIP["hidden_size"]), REAL_PRESET: (257, 1280)}


class _AttentionOps(TorchDispatchMode):
    """Records which scaled-dot-product-attention kernel aten dispatches to."""

    def __init__(self):
        super().__init__()
        self.seen: set[str] = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = str(func.overloadpacket)
        if "scaled_dot_product" in name or "attention" in name:
            self.seen.add(name.split("::")[-1].split(".")[-1])
        return func(*args, **(kwargs or {}))


def bench_config(args, batch: int) -> Config:
    """The run config the step is built from: the shape, batch and model settings of the command line."""
    dtype = "bfloat16" if args.bf16 else "float32"
    overrides = [f"data.batch_size={batch}", f"data.num_frames={args.frames}", f"data.height={args.height}",
                 f"data.width={args.width}", f"model.backbone_dtype={dtype}",
                 f"model.compile={str(args.compile).lower()}",
                 f"model.activation_checkpointing={args.checkpointing}", "data.shards=unused"]
    if args.attention_backend:
        overrides.append(f"model.attention_backend={args.attention_backend}")
    cfg = load_config(Config, [*overrides, *args.overrides])
    cfg.model.preset = args.preset  # random weights at the preset's dimensions: no model.pretrained needed
    return cfg


def build_step(cfg: Config, device: torch.device) -> TrainStep:
    """The trainer's step around a conditioned model with random weights at cfg.model.preset's dimensions."""
    preset = cfg.model.preset
    torch.manual_seed(0)
    frozen = FrozenModels.widths_only(text_dim=TEXT[preset][1], image_dim=IMAGE[preset][1],
                                      max_text_len=TEXT[preset][0])
    model = build.conditioned_model(cfg.model, presets.random_backbone(preset, device), frozen, device)
    return setup.training_step(cfg, model.train(), frozen, device)


def random_batches(cfg: Config, device, dtype):
    """Endless precomputed-kind batches of cfg's shape (the same batch each time)."""
    d, preset = cfg.data, cfg.model.preset
    batch, frames = d.batch_size, d.num_frames
    t, h, w = latent_shape(frames, d.height, d.width)
    g = torch.Generator(device=device).manual_seed(0)
    L, td = TEXT[preset]
    n_img, idim = IMAGE[preset]

    def rnd(*shape, dt=dtype):
        return torch.randn(*shape, generator=g, device=device).to(dt)

    features = dict(latents=rnd(batch, 16, t, h, w, dt=torch.float32), vace_context=rnd(batch, 96, t, h, w),
                    text_features=rnd(batch, L, td), text_mask=torch.ones(batch, L, dtype=torch.bool, device=device),
                    image_features=rnd(batch, n_img, idim), motion=rnd(batch, frames, 2, 10, dt=torch.float32),
                    objects=rnd(batch, frames, 1, 9, dt=torch.float32))
    labels = torch.arange(batch) % 2
    return itertools.repeat(dict(features=features, task_label=labels, embodiment_label=labels,
                                 key=[f"bench/{i}" for i in range(batch)]))


def stream_batches(cfg: Config, root):
    """The real stream (as the trainer builds it) over precomputed shards of cfg's shape, written under `root`
    once per shape: enough samples for two batches."""
    from pathlib import Path

    from bench import data as data_bench
    from data.stream import ShardStream

    d, preset = cfg.data, cfg.model.preset
    shards = Path(root) / f"pre-{d.num_frames}x{d.height}x{d.width}-{2 * d.batch_size}"
    if not shards.exists():
        size = dict(frames=d.num_frames, height=d.height, width=d.width, text=TEXT[preset], image=IMAGE[preset])
        data_bench.write_precomputed(shards, size, max(4, 2 * d.batch_size))
    stream = ShardStream(str(shards), batch_size=d.batch_size, seed=cfg.train.seed, num_frames=d.num_frames,
                         height=d.height, width=d.width, fps=d.fps, num_workers=d.num_workers, shuffle=d.shuffle,
                         chunk_size=d.chunk_size, max_bad_fraction=d.max_bad_fraction, mask_kind=d.mask)
    return iter(stream)


def measure(step, device, warmup: int, steps: int) -> list[float]:
    for _ in range(warmup):
        step()
    times = []
    for _ in range(steps):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            step()
            end.record()
            torch.cuda.synchronize()
            times.append(start.elapsed_time(end) / 1000)
        else:
            t0 = time.perf_counter()
            step()
            times.append(time.perf_counter() - t0)
    return times


def _row(args, batch: int, device: torch.device, dtype: torch.dtype, peak: float | None) -> str:
    """Build the step at this batch size, time it, and format its table row."""
    shape = f"{args.frames}x{args.height}x{args.width}"
    cfg = bench_config(args, batch)
    stepper = build_step(cfg, device)
    x = next(random_batches(cfg, device, dtype))["features"]
    batches = stream_batches(cfg, args.stream_dir) if args.stream else random_batches(cfg, device, dtype)
    dims = stepper.flop_dims(x["latents"], x)
    per_sample = flop_model.step_flops(dims).model
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    ops = _AttentionOps()
    with ops:
        with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.bf16):
            stepper.model.denoise(latents=x["latents"][:1], timestep=torch.tensor([500.0], device=device),
                                  text_features=x["text_features"][:1], vace_context=x["vace_context"][:1],
                                  cond_tokens=torch.zeros(1, 8, dims.dim, device=device))
    counter = itertools.count()
    step = lambda: stepper(batches, next(counter))  # noqa: E731
    try:
        measure(step, device, args.warmup, 0)
        waited = stepper.stats.data_wait_s
        times = measure(step, device, 0, args.steps)
        waited = stepper.stats.data_wait_s - waited
    except torch.OutOfMemoryError:
        del stepper
        torch.cuda.empty_cache()
        return f"{shape:<12} {batch:>5} {dims.tokens:>7}  out of memory"
    med = statistics.median(times)
    args.timed.append((batch, med))
    achieved = per_sample * batch / med / 1e12
    mem = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else float("nan")
    mfu = f"{flop_model.mfu(achieved * 1e12, peak):.1%}" if peak else "-"
    wait = f"  {waited / sum(times):.2%} (workers {cfg.data.num_workers})" if args.stream else ""
    return (f"{shape:<12} {batch:>5} {dims.tokens:>7} {med:>12.4f} {batch / med:>9.2f} {achieved:>8.2f} "
            f"{mfu:>6} {mem:>8.2f}  {','.join(sorted(ops.seen)) or '-'}{wait}")


def _data_rates(args) -> None:
    """The data stream's rate at the same shape, raw and precomputed (bench/data.py), on one core."""
    import tempfile
    from pathlib import Path

    from bench import data as data_bench

    shape = f"{args.frames}x{args.height}x{args.width}"
    size = dict(frames=args.frames, height=args.height, width=args.width, text=TEXT[args.preset],
                image=IMAGE[args.preset])
    root = Path(tempfile.mkdtemp(prefix="xembody-bench-"))
    data_bench.write_raw(root / "raw", size, 4)
    data_bench.write_precomputed(root / "pre", size, 4)
    for kind in ("raw", "pre"):
        rate, _ = data_bench.time_stream(root / kind, size, workers=0, batches=4)
        need = "".join(f"; the step at batch {b} ({b / med:.2f} samples/s) needs {b / med / rate:.2f} such cores"
                       for b, med in args.timed)
        print(f"data stream {shape} {'raw clips' if kind == 'raw' else 'precomputed'}: {rate:.2f} samples/s on one "
              f"core{need}" + (" (plus the frozen encoders' time: raw clips are encoded on the GPU)"
                               if kind == "raw" else ""))


def batch_sizes(text: str) -> list[int]:
    """`1,2,4` -> [1, 2, 4] (an argparse type: each size >= 1)."""
    parse = AT_LEAST_1.arg(int)
    return [parse(b) for b in text.split(",")]


def step_arguments(parser: argparse.ArgumentParser, *, batch: str, steps: int, checkpointing: str,
                   compile_help: str = "torch.compile per block (model.compile)") -> None:
    """The arguments every step benchmark takes: preset, shape, batch sizes, timing, compile, checkpointing, dtype."""
    count = AT_LEAST_1.arg(int)
    parser.add_argument("--preset", default="tiny", choices=presets.PRESETS)
    parser.add_argument("--frames", type=count, default=17)
    parser.add_argument("--height", type=Domain(lo=16).arg(int), default=64)
    parser.add_argument("--width", type=Domain(lo=16).arg(int), default=64)
    parser.add_argument("--batch", type=batch_sizes, default=batch, help="comma-separated batch sizes")
    parser.add_argument("--steps", type=count, default=steps)
    parser.add_argument("--warmup", type=NON_NEGATIVE.arg(int), default=2)
    parser.add_argument("--compile", action="store_true", help=compile_help)
    parser.add_argument("--checkpointing", default=checkpointing, choices=["none", "full", "selective"],
                        help="activation checkpointing per block (model.activation_checkpointing)")
    parser.add_argument("--dtype", default=None, choices=["bf16", "fp32"],
                        help="backbone dtype (default: bf16 on CUDA)")


def check_shape(parser: argparse.ArgumentParser, args) -> None:
    """The shape the model takes (core/clip_shape.py): frames 4k+1, sides multiples of 16."""
    problem = shape_problem(args.frames, args.height, args.width, names=("--frames", "--height", "--width"))
    if problem:
        parser.error(problem)


def main(argv=None) -> None:
    parser = Parser(prog="python -m bench.train", description=__doc__.split("\n\n")[0])
    step_arguments(parser, batch="1,2", steps=5, checkpointing="none")
    parser.add_argument("--attention-backend", default=None,
                        help="diffusers attention backend (model.attention_backend), e.g. _flash_3; default: SDPA")
    parser.add_argument("--peak-tflops", type=POSITIVE.arg(float), default=None,
                        help="peak for MFU (default: from the device name)")
    parser.add_argument("--no-data", action="store_true", help="skip the data-stream line")
    parser.add_argument("--stream", default=None, choices=["precomputed"],
                        help="read the batches from the real stream (precomputed shards) and measure the data wait")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="run-config overrides (core/config.py)")
    args = parser.parse_args(argv)
    check_shape(parser, args)
    args.timed = []
    if args.stream:
        import tempfile

        args.stream_dir = tempfile.mkdtemp(prefix="xembody-bench-stream-")

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    args.bf16 = (args.dtype or ("bf16" if device.type == "cuda" else "fp32")) == "bf16"
    dtype = torch.bfloat16 if args.bf16 else torch.float32
    name = torch.cuda.get_device_name() if device.type == "cuda" else f"CPU ({os.cpu_count()} cores)"
    peak = args.peak_tflops or (flop_model.peak_tflops_of(name) if device.type == "cuda" else None)
    try:
        first = bench_config(args, 1)  # the overrides checked once, as a run's are
    except ConfigError as exc:
        parser.error(str(exc))
    print(f"device: {name}  torch {torch.__version__}  preset {args.preset}  backbone {dtype}  "
          f"compile {args.compile}  checkpointing {args.checkpointing}  attention backend "
          f"{args.attention_backend or 'sdpa'}  estimator steps {first.club.estimator_steps}  "
          f"peak {peak or '-'} TFLOP/s")
    header = (f"{'shape':<12} {'batch':>5} {'tokens':>7} {'step s (med)':>12} {'samples/s':>9} "
              f"{'TFLOP/s':>8} {'MFU':>6} {'peak GiB':>8}  attention" + ("  data wait" if args.stream else ""))
    print(header)
    for batch in args.batch:
        print(_row(args, batch, device, dtype, peak), flush=True)
    if not args.no_data:
        _data_rates(args)


if __name__ == "__main__":
    main()
