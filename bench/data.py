"""Data-stream throughput: samples per second per core, raw clips and precomputed samples.

    python -m bench.data [--sizes demo,paper] [--clips 8] [--workers 0] [--dir DIR]

Writes synthetic shards at each size into DIR (a temporary directory by default), then times
`data.stream.ShardStream` reading them: raw clips (mp4 decode of video and mask, clip cut, collate)
and precomputed samples (safetensors of the frozen models' outputs at that size, random values: the
read cost does not depend on them). With --workers 0 everything runs in one process, so samples/s is
per core. Prints one table. Sizes: demo = 17x64x64 (tiny preset feature widths), paper = 81x480x832
(Wan2.1-VACE-1.3B shapes: latents 16x21x60x104, VACE context 96x21x60x104, UMT5 512x4096,
CLIP 257x1280, stored in bf16).
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from core.cli import Parser
from core.clip_shape import latent_shape
from core.config_io import AT_LEAST_1, NON_NEGATIVE
from data.synthetic import shards as synthetic_shards
from data.schema import encode_precomputed
from data.shards import write_shard
from data.stream import ShardStream

SIZES = {
    "demo": dict(frames=17, height=64, width=64, text=(16, 32), image=(17, 32)),
    "paper": dict(frames=81, height=480, width=832, text=(512, 4096), image=(257, 1280)),
}


def write_raw(out: Path, size: dict, clips: int) -> None:
    synthetic_shards.write_dataset(out=str(out), num_clips=clips, seed=0, frames=size["frames"], height=size["height"],
                            width=size["width"], image_size=224 if size["height"] > 64 else 64, clips_per_shard=clips)


def write_precomputed(out: Path, size: dict, clips: int) -> None:
    out.mkdir(parents=True, exist_ok=True)
    t, h, w = latent_shape(size["frames"], size["height"], size["width"])
    g = torch.Generator().manual_seed(0)
    bf16 = dict(dtype=torch.bfloat16)
    with write_shard(out / "shard-000000.tar") as writer:
        for i in range(clips):
            feats = dict(
                latents=torch.randn(16, t, h, w, generator=g).to(**bf16),
                vace_context=torch.randn(96, t, h, w, generator=g).to(**bf16),
                text_features=torch.randn(*size["text"], generator=g).to(**bf16),
                text_mask=torch.ones(size["text"][0], dtype=torch.bool),
                image_features=torch.randn(*size["image"], generator=g).to(**bf16),
                motion=torch.randn(size["frames"], 2, 10, generator=g),
                objects=torch.randn(size["frames"], 1, 9, generator=g),
            )
            meta = dict(prompt="pick up the cube", task="lift", embodiment="hand", fps=15.0,
                        clip=dict(num_frames=size["frames"], height=size["height"], width=size["width"], fps=15.0))
            writer.write(encode_precomputed(key=f"bench/{i:06d}", features=feats, meta=meta))


def time_stream(shards: Path, size: dict, workers: int, batches: int) -> tuple[float, float]:
    """(samples/s, MB/s of shard bytes) over `batches` batches of 2, after one warm-up batch."""
    stream = ShardStream(str(shards), batch_size=2, seed=0, num_frames=size["frames"], height=size["height"],
                         width=size["width"], num_workers=workers, chunk_size=4)
    it = iter(stream)
    next(it)
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    seconds = time.perf_counter() - t0
    total_bytes = sum(os.path.getsize(p) for p in shards.glob("*.tar"))
    per_sample = total_bytes / max(1, sum(stream.counts))
    return batches * 2 / seconds, batches * 2 * per_sample / seconds / 1e6


def main(argv=None) -> None:
    parser = Parser(prog="python -m bench.data", description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="demo,paper")
    parser.add_argument("--clips", type=AT_LEAST_1.arg(int), default=8,
                        help="clips written per size (the stream cycles over them)")
    parser.add_argument("--batches", type=AT_LEAST_1.arg(int), default=6, help="timed batches of 2")
    parser.add_argument("--workers", type=NON_NEGATIVE.arg(int), default=0)
    parser.add_argument("--dir", default=None, help="where to write the shards (default: a temporary directory)")
    args = parser.parse_args(argv)
    root = Path(args.dir or tempfile.mkdtemp(prefix="xembody-bench-"))
    cores = max(1, args.workers)
    print(f"machine: {platform.machine()} {os.cpu_count()} cores, torch {torch.__version__}, workers {args.workers}")
    print(f"{'size':<6} {'shape':<12} {'kind':<12} {'samples/s':>10} {'samples/s/core':>15} {'MB/s':>8}")
    for name in args.sizes.split(","):
        size = SIZES[name]
        shape = f"{size['frames']}x{size['height']}x{size['width']}"
        raw, pre = root / f"{name}-raw", root / f"{name}-precomputed"
        if not raw.exists():
            write_raw(raw, size, args.clips)
        if not pre.exists():
            write_precomputed(pre, size, args.clips)
        for kind, path in (("raw", raw), ("precomputed", pre)):
            rate, mbs = time_stream(path, size, args.workers, args.batches)
            print(f"{name:<6} {shape:<12} {kind:<12} {rate:>10.2f} {rate / cores:>15.2f} {mbs:>8.1f}", flush=True)


if __name__ == "__main__":
    main()
