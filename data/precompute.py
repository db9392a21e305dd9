"""Run the frozen VAE, UMT5 and CLIP once per sample, off the training GPUs.

    python -m data.precompute --shards IN --out OUT --config FILE [dotted.key=value ...]
    accelerate launch -m data.precompute --shards IN --out OUT --config FILE      # split across ranks

For every raw sample the training clip is cut once (data.num_frames at data.fps, data.height x
data.width; the start frame drawn from (train.seed, the sample key), so a rerun writes the same
clip), and the models of `model.*` compute what a training step would: the reconstruction latents, the
VACE context, the prompt features and mask, the CLIP features. Each output sample holds them in one
`features.safetensors` member (with the clip's motion and objects) beside its `meta.json`, whose
`clip` entry records the clip settings and `frozen` the models, so that a stream set to other settings
refuses the sample. Output shards keep their input names; shard i goes to rank i mod world size.
Bad samples are skipped, counted and listed in OUT/precompute-rank-NNN.json.

The features are stored in model.backbone_dtype (bf16 halves the size); training on them skips the
frozen encoders' work, which is identical to computing them online (tests/test_precompute.py).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch

from data.clips import clip_rng, cut_clip
from data.collate import collate
from data.provenance import stamp
from data.schema import SampleError, decode_sample, encode_precomputed
from data.shards import list_shards, shard_name, write_shard
from data.tarindex import iter_raw_samples
from core.atomic import write_text
from core.cli import Parser, fail, refusing
from core.config import Config
from core.config_io import AT_LEAST_1, ConfigError, config_hash, load_config
from core.outputs import OutputError, check, claim
from model import build
from model.frozen import FrozenModels


WRITER = "data.precompute"


def clip_settings(cfg: Config) -> dict:
    d = cfg.data
    return dict(num_frames=d.num_frames, height=d.height, width=d.width, fps=d.fps, mask=d.mask)


def frozen_settings(cfg: Config) -> dict:
    m = cfg.model
    return dict(preset=m.preset, pretrained=m.pretrained, image_encoder=m.image_encoder, seed=m.seed,
                max_text_len=m.max_text_len, dtype=m.backbone_dtype,
                hash=config_hash(m, exclude=("embed_dim", "encoder_heads", "num_cond_tokens", "vace_scale",
                                             "activation_checkpointing", "compile", "attention_backend")))


def features_of(samples: list[dict], frozen: FrozenModels, device: torch.device) -> list[dict]:
    """Clipped samples -> per-sample feature dicts (CPU tensors, no batch dim)."""
    batch = collate(samples)
    feats = frozen.features(batch, device=device)
    return [{name: value[i].cpu() for name, value in feats.items()} for i in range(len(samples))]


def precompute_shard(url: str, out_path: Path, cfg: Config, frozen: FrozenModels, device: torch.device,
                     batch_size: int = 4) -> dict:
    clip, fz = clip_settings(cfg), frozen_settings(cfg)
    bad, written, errors = [], 0, []

    def flush(pending, writer):
        nonlocal written
        if not pending:
            return
        for sample, feats in zip(pending, features_of(pending, frozen, device)):
            meta = stamp(dict(sample["meta"], clip=clip, frozen=fz), WRITER)
            writer.write(encode_precomputed(key=sample["key"], features=feats, meta=meta))
            written += 1
        pending.clear()

    with write_shard(out_path) as writer:
        pending: list[dict] = []
        for _, raw in iter_raw_samples(url, errors=errors):
            try:
                sample = cut_clip(decode_sample(raw), num_frames=clip["num_frames"], fps=clip["fps"],
                                  height=clip["height"], width=clip["width"],
                                  rng=clip_rng(raw["__key__"], cfg.train.seed),
                                  mask_kind=clip["mask"])
            except SampleError as exc:
                bad.append(dict(shard=url, key=exc.key, why=str(exc)))
                print(f"skipping bad sample: {exc}", file=sys.stderr)
                continue
            pending.append(sample)
            if len(pending) == batch_size:
                flush(pending, writer)
        flush(pending, writer)
    return dict(shard=url, out=str(out_path), samples=written, bad=bad, tar_errors=[e[1] for e in errors])


@refusing()
def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m data.precompute", description=__doc__.split("\n\n")[0])
    parser.add_argument("--shards", required=True, help="raw shards: a directory, glob or brace pattern")
    parser.add_argument("--out", required=True, help="output directory for the precomputed shards")
    parser.add_argument("--batch-size", type=AT_LEAST_1.arg(int), default=4, help="samples per frozen-model call")
    args, rest = parser.parse_known_args(argv)
    try:
        cfg = load_config(Config, rest)
        shards = list_shards(args.shards)
    except (ConfigError, FileNotFoundError) as exc:
        return fail(exc)
    from accelerate import PartialState

    state = PartialState(cpu=cfg.train.device == "cpu")
    out = Path(args.out)
    # The folder is claimed (core/outputs.py): every rank checks it, rank 0 claims it once all have.
    identity = config_hash(dict(clip=clip_settings(cfg), frozen=frozen_settings(cfg), shards=shards))
    try:
        check(out, writer=WRITER, identity=identity)
    except OutputError as exc:
        return fail(f"--out {exc}")
    _, frozen = build.frozen_models(cfg.model, state.device)  # before the claim: a bad model leaves no folder
    state.wait_for_everyone()
    output = claim(out, writer=WRITER, identity=identity) if state.is_main_process else None
    state.wait_for_everyone()
    mine = [s for i, s in enumerate(shards) if i % state.num_processes == state.process_index]
    reports, t0 = [], time.perf_counter()
    for url in mine:
        reports.append(precompute_shard(url, out / shard_name(url), cfg, frozen, state.device,
                                        batch_size=args.batch_size))
        r = reports[-1]
        print(f"{url}: {r['samples']} samples, {len(r['bad'])} bad -> {r['out']}", flush=True)
    summary = dict(rank=state.process_index, world_size=state.num_processes, clip=clip_settings(cfg),
                   frozen=frozen_settings(cfg), seconds=time.perf_counter() - t0, shards=reports,
                   samples=sum(r["samples"] for r in reports), bad=sum(len(r["bad"]) for r in reports))
    write_text(out / f"precompute-rank-{state.process_index:03d}.json", json.dumps(summary, indent=2))
    print(f"rank {state.process_index}: {summary['samples']} samples, {summary['bad']} bad, "
          f"{summary['seconds']:.1f} s", flush=True)
    state.wait_for_everyone()
    if output is not None:
        output.done()
    state.destroy_process_group()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
