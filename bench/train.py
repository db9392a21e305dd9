"""Training-step benchmark: step time, throughput, achieved TFLOP/s, MFU, peak memory, attention backend.

    python -m bench.train [--preset tiny|wan2.1-vace-1.3b] [--frames 17 --height 64 --width 64]
                          [--batch 1,2] [--steps 5] [--warmup 2] [--compile] [--checkpointing none|full|selective]
                          [--dtype bf16]

Builds the conditioned model at the preset with random weights (no downloads; the frozen backbone and
the trainable parts exactly as training has them), feeds it random inputs of the shapes the frozen
models would produce (the precomputed path: latents, VACE context, UMT5 and CLIP features), and times
full training steps (forward, FM + contrastive + CLUB losses, backward, both AdamW steps) with device
events after warm-up. FLOPs come from train/flops.py. Prints one table, plus the data stream's rate at
the same shape (bench/data.py). Runs on CPU (tiny shapes) and CUDA.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from train import flops as flop_model
from train import losses, presets
from train.club import CLUBEstimator
from train.frozen import cast_frozen
from train.model import ConditionedVACE

TEXT = {"tiny": (presets.TINY_MAX_TEXT_LEN, presets.TINY_TRANSFORMER["text_dim"]), presets.REAL_PRESET: (512, 4096)}
IMAGE = {"tiny": (17, presets.TINY_CLIP["hidden_size"]), presets.REAL_PRESET: (257, 1280)}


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


def build(preset: str, device: torch.device, dtype: torch.dtype, checkpointing: str) -> tuple[ConditionedVACE, CLUBEstimator]:
    config = presets.TINY_TRANSFORMER if preset == "tiny" else presets.WAN_VACE_1_3B
    from diffusers import WanVACETransformer3DModel

    torch.manual_seed(0)
    with torch.device(device):  # random weights made on the device itself
        backbone = WanVACETransformer3DModel(**config)
        model = ConditionedVACE(backbone, text_dim=TEXT[preset][1], image_dim=IMAGE[preset][1])
    cast_frozen(model.backbone, dtype)
    model.activation_checkpointing = checkpointing
    with torch.device(device):
        club = CLUBEstimator(x_dim=64, y_dim=64)
    return model.train(), club


def inputs(batch: int, frames: int, height: int, width: int, preset: str, device, dtype) -> dict:
    t, h, w = (frames - 1) // 4 + 1, height // 8, width // 8
    g = torch.Generator(device=device).manual_seed(0)
    L, td = TEXT[preset]
    n_img, idim = IMAGE[preset]

    def rnd(*shape, dt=dtype):
        return torch.randn(*shape, generator=g, device=device).to(dt)

    return dict(latents=rnd(batch, 16, t, h, w, dt=torch.float32), vace_context=rnd(batch, 96, t, h, w),
                text_features=rnd(batch, L, td), text_mask=torch.ones(batch, L, dtype=torch.bool, device=device),
                image_features=rnd(batch, n_img, idim), motion=rnd(batch, frames, 2, 10, dt=torch.float32),
                objects=rnd(batch, frames, 1, 9, dt=torch.float32))


def step_fn(model, club, opt, club_opt, x, device, bf16: bool):
    labels = torch.arange(x["latents"].shape[0], device=device) % 2

    def step():
        latents = x["latents"]
        noise = torch.randn_like(latents)
        sigmas = torch.full((latents.shape[0],), 0.5, device=device)
        rest = {k: v for k, v in x.items() if k != "latents"}
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            out = model(latents=losses.add_noise(latents, noise, sigmas), timestep=sigmas * 1000, **rest)
        club_opt.zero_grad(set_to_none=True)
        club.learning_loss(out.z_task, out.z_emb).backward()
        club_opt.step()
        loss = losses.flow_matching_loss(out.pred, losses.flow_matching_target(latents, noise))
        loss = loss + 0.5 * losses.supcon_loss(out.z_task, labels) + 0.5 * losses.supcon_loss(out.z_emb, labels)
        loss = loss + club.bound(out.z_task, out.z_emb)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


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


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="tiny", choices=presets.PRESETS)
    parser.add_argument("--frames", type=int, default=17)
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--batch", default="1,2", help="comma-separated batch sizes")
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--compile", action="store_true", help="torch.compile per block (model.compile)")
    parser.add_argument("--checkpointing", default="none", choices=["none", "full", "selective"],
                        help="activation checkpointing per block (model.activation_checkpointing)")
    parser.add_argument("--attention-backend", default=None,
                        help="diffusers attention backend (model.attention_backend), e.g. _flash_3; default: SDPA")
    parser.add_argument("--dtype", default=None, choices=["bf16", "fp32"], help="backbone dtype (default: bf16 on CUDA)")
    parser.add_argument("--peak-tflops", type=float, default=None, help="peak for MFU (default: from the device name)")
    parser.add_argument("--no-data", action="store_true", help="skip the data-stream line")
    args = parser.parse_args(argv)

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    bf16 = (args.dtype or ("bf16" if device.type == "cuda" else "fp32")) == "bf16"
    dtype = torch.bfloat16 if bf16 else torch.float32
    name = torch.cuda.get_device_name() if device.type == "cuda" else f"CPU ({os.cpu_count()} cores)"
    peak = args.peak_tflops or (flop_model.peak_tflops_of(name) if device.type == "cuda" else None)
    model, club = build(args.preset, device, dtype, args.checkpointing)
    if args.attention_backend:
        model.set_attention_backend(args.attention_backend)
    if args.compile:
        model.compile_blocks()  # what model.compile=true does in training
    params = [p for _, p in model.trainable_named_parameters()]
    opt = torch.optim.AdamW(params, lr=1e-5, fused=device.type == "cuda")
    club_opt = torch.optim.AdamW(club.parameters(), lr=1e-4)
    shape = f"{args.frames}x{args.height}x{args.width}"
    print(f"device: {name}  torch {torch.__version__}  preset {args.preset}  backbone {dtype}  "
          f"compile {args.compile}  checkpointing {args.checkpointing}  attention backend "
          f"{args.attention_backend or 'sdpa'}  peak {peak or '-'} TFLOP/s")
    header = (f"{'shape':<12} {'batch':>5} {'tokens':>7} {'step s (med)':>12} {'samples/s':>9} "
              f"{'TFLOP/s':>8} {'MFU':>6} {'peak GiB':>8}  attention")
    print(header)
    for batch in [int(b) for b in args.batch.split(",")]:
        x = inputs(batch, args.frames, args.height, args.width, args.preset, device, dtype)
        dims = flop_model.dims_from_model(
            model, latent_frames=x["latents"].shape[2], latent_height=x["latents"].shape[3],
            latent_width=x["latents"].shape[4], text_tokens=x["text_features"].shape[1],
            image_tokens=x["image_features"].shape[1], motion_tokens=args.frames * 2, object_tokens=args.frames)
        per_sample = flop_model.step_flops(dims).model
        step = step_fn(model, club, opt, club_opt, x, device, bf16)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        ops = _AttentionOps()
        with ops:
            with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                model.denoise(latents=x["latents"][:1], timestep=torch.tensor([500.0], device=device),
                              text_features=x["text_features"][:1], vace_context=x["vace_context"][:1],
                              cond_tokens=torch.zeros(1, 8, dims.dim, device=device))
        try:
            times = measure(step, device, args.warmup, args.steps)
        except torch.OutOfMemoryError:
            print(f"{shape:<12} {batch:>5} {dims.tokens:>7}  out of memory", flush=True)
            opt.zero_grad(set_to_none=True)
            torch.cuda.empty_cache()
            continue
        med = statistics.median(times)
        achieved = per_sample * batch / med / 1e12
        mem = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else float("nan")
        mfu = f"{achieved / peak:.1%}" if peak else "-"
        print(f"{shape:<12} {batch:>5} {dims.tokens:>7} {med:>12.4f} {batch / med:>9.2f} {achieved:>8.2f} "
              f"{mfu:>6} {mem:>8.2f}  {','.join(sorted(ops.seen)) or '-'}", flush=True)
    if not args.no_data:
        from bench import data as data_bench

        size = dict(frames=args.frames, height=args.height, width=args.width,
                    text=TEXT[args.preset], image=IMAGE[args.preset])
        import tempfile
        from pathlib import Path

        root = Path(tempfile.mkdtemp(prefix="xembody-bench-"))
        data_bench.write_raw(root / "raw", size, 4)
        data_bench.write_precomputed(root / "pre", size, 4)
        for kind in ("raw", "pre"):
            rate, _ = data_bench.time_stream(root / kind, size, workers=0, batches=4)
            print(f"data stream {shape} {'raw clips' if kind == 'raw' else 'precomputed'}: {rate:.2f} samples/s on one core")


if __name__ == "__main__":
    main()
