"""The command: `python -m bench.backbone --out DIR ...` (bench/backbone/__init__.py says what it does)."""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path

import torch
from diffusers import AutoencoderKLWan, UniPCMultistepScheduler, WanVACETransformer3DModel

from bench import keys
from bench.backbone import dit, report, vae
from bench.backbone.clips import EMBODIMENT_NAMES, render
from bench.provenance import commit, machine
from core.cli import Parser, refusing
from core.clip_shape import shape_problem
from core.config_io import AT_LEAST_1, NON_NEGATIVE, POSITIVE, SEED, UNIT
from core.outputs import claim, read_marker
from model import presets
from model.frozen import FrozenModels

WRITER = "bench.backbone"
DEFAULTS = dict(seed=0, clips=2048, frames=9, size=64, held_out_embodiment="gripper_black", crop=32,
                vae_crop_steps=6000, vae_frame_steps=600, vae_clip_steps=600, vae_agent_steps=1500,
                vae_agent_weight=4.0,
                vae_decoder_steps=1000, vae_batch_crops=16, vae_batch_frames=8, vae_batch_clips=2, vae_lr=3e-4,
                kl_weight=1e-6, contexts=2, dit_steps=4000, dit_batch=16, dit_lr=5e-4, shift=3.0, drop_prompt=0.1,
                report_clips=48, report_steps=20, save_every=200)
REPORT_SETTINGS = ("report_clips", "report_steps")


def part_keys(s: dict) -> dict[str, str]:
    """The key of each part: its settings, the normalised source of the code it runs, the versions, the part before."""
    versions = keys.versions()
    vae_key = keys.digest(dict(part="vae", settings={k: s[k] for k in vae.SETTINGS}, config=presets.SYNTHETIC_VAE,
                               code=keys.code_digest(["bench.backbone.vae"]), versions=versions))
    dit_key = keys.digest(dict(part="dit", vae=vae_key, settings={k: s[k] for k in dit.SETTINGS},
                               config=presets.SYNTHETIC_TRANSFORMER, code=keys.code_digest(["bench.backbone.dit"]),
                               versions=versions))
    report_key = keys.digest(dict(part="report", dit=dit_key, settings={k: s[k] for k in REPORT_SETTINGS},
                                  seed=s["seed"], frames=s["frames"], size=s["size"],
                                  code=keys.code_digest(["bench.backbone.report", "bench.backbone.__main__"]),
                                  versions=versions))
    return dict(vae=vae_key, dit=dit_key, report=report_key)


def weights_digest(out: Path) -> str:
    """The digest of a backbone folder's weights and configs (what a benchmark cell records as its backbone)."""
    return keys.folder_digest(out, suffixes=(".safetensors", ".json"))


def write_layout(out: Path, parts: dict, *, shift: float) -> None:
    for name in ("transformer", "vae", "text_encoder", "tokenizer"):
        parts[name].save_pretrained(out / name)
    UniPCMultistepScheduler(prediction_type="flow_prediction", use_flow_sigmas=True, flow_shift=shift).save_pretrained(
        out / "scheduler")
    parts["image_encoder"].save_pretrained(out / "image_encoder")
    parts["image_processor"].save_pretrained(out / "image_processor")
    index = dict(presets.VACE_INDEX, image_encoder=["transformers", "CLIPVisionModel"],
                 image_processor=["transformers", "CLIPImageProcessor"])
    (out / "model_index.json").write_text(json.dumps(index, indent=2) + "\n")


def _earlier(out: Path) -> dict:
    """The keys of the parts an earlier finished call left in `out` (none when it left no report)."""
    marker = read_marker(out) if out.is_dir() else None
    path = out / "report.json"
    if not marker or marker.get("state") != "done" or not path.is_file():
        return {}
    return json.loads(path.read_text()).get("keys", {})


def pretrain(out: Path, s: dict, *, progress: bool = True, command: str = "") -> dict:
    """Pretrain into `out` (claimed, core/outputs.py), reusing the parts an earlier call left with the same keys and
    going on from the states a stopped call saved; returns the report."""
    k, earlier = part_keys(s), _earlier(out)
    if earlier == k:
        print(f"{WRITER}: {out} holds this backbone already (every part's key the same): reused", flush=True)
        return json.loads((out / "report.json").read_text())
    started, minutes = time.time(), {}
    output = claim(out, writer=WRITER, resume=True)
    work = out / "work"
    work.mkdir(exist_ok=True)
    data = render(s["clips"], seed=s["seed"], frames=s["frames"], size=s["size"])
    parts = presets.tiny_components(seed=s["seed"])
    history = {}

    t = time.time()
    if earlier.get("vae") == k["vae"]:
        print(f"{WRITER}: the VAE in {out} has this key: reused", flush=True)
        trained_vae = AutoencoderKLWan.from_pretrained(out / "vae").eval()
    else:
        trained_vae, h = vae.train_vae(s, data, config=presets.SYNTHETIC_VAE, key=k["vae"], work=work,
                                       save_every=s["save_every"], progress=progress)
        history.update(h)
        minutes["vae"] = (time.time() - t) / 60
    t = time.time()
    if earlier.get("dit") == k["dit"]:
        print(f"{WRITER}: the transformer in {out} has this key: reused", flush=True)
        transformer = WanVACETransformer3DModel.from_pretrained(out / "transformer").eval()
    else:
        frozen = FrozenModels(vae=trained_vae, text_encoder=parts["text_encoder"], tokenizer=parts["tokenizer"],
                              image_encoder=parts["image_encoder"], image_processor=parts["image_processor"],
                              max_text_len=presets.TINY_MAX_TEXT_LEN)
        transformer, history["dit"] = dit.train_transformer(s, data, frozen, config=presets.SYNTHETIC_TRANSFORMER,
                                                            key=k["dit"], work=work, save_every=s["save_every"],
                                                            progress=progress)
        minutes["dit"] = (time.time() - t) / 60
    parts.update(transformer=transformer, vae=trained_vae)
    write_layout(out, parts, shift=s["shift"])

    t = time.time()
    figures = report.measure(out, clips=s["report_clips"], seed=s["seed"] + 1, frames=s["frames"], size=s["size"],
                             held_out_embodiment=s["held_out_embodiment"], steps=s["report_steps"], shift=s["shift"])
    minutes["report"] = (time.time() - t) / 60
    result = dict(settings=s, keys=k, weights=weights_digest(out), figures=figures, commit=commit(), machine=machine(),
                  date=time.strftime("%Y-%m-%d"), minutes=(time.time() - started) / 60, stage_minutes=minutes,
                  final_losses={name: round(sum(v[-50:]) / len(v[-50:]), 5) for name, v in history.items() if v})
    (out / "report.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / "README.md").write_text(report.readme(result, command))
    shutil.rmtree(work)
    output.done()
    return result


@refusing()
def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m bench.backbone", description=(__import__("bench.backbone").backbone.__doc__
                                                                   .split("\n\n")[0]))
    count = AT_LEAST_1.arg(int)
    parser.add_argument("--out", required=True, help="the backbone's folder (published diffusers layout)")
    kinds = dict(seed=SEED.arg(int), kl_weight=NON_NEGATIVE.arg(float), vae_lr=POSITIVE.arg(float),
                 vae_agent_weight=NON_NEGATIVE.arg(float), vae_agent_steps=NON_NEGATIVE.arg(int),
                 vae_decoder_steps=NON_NEGATIVE.arg(int),
                 dit_lr=POSITIVE.arg(float), shift=POSITIVE.arg(float), drop_prompt=UNIT.arg(float),
                 held_out_embodiment=str)
    for key, default in DEFAULTS.items():
        parser.add_argument("--" + key.replace("_", "-"), type=kinds.get(key, count), default=default)
    parser.add_argument("--threads", type=count, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    if args.held_out_embodiment not in EMBODIMENT_NAMES:
        parser.error(f"--held-out-embodiment: {args.held_out_embodiment!r} is not one of {', '.join(EMBODIMENT_NAMES)}")
    problem = shape_problem(args.frames, args.size, args.size, names=("--frames", "--size", "--size"))
    if problem:
        parser.error(problem)
    if args.crop > args.size or args.crop % 16:
        parser.error(f"--crop: {args.crop} is not a multiple of 16 up to --size {args.size}")
    if args.threads:
        torch.set_num_threads(args.threads)
    settings = {k: getattr(args, k) for k in DEFAULTS}
    command = "python -m bench.backbone " + " ".join(argv if argv is not None else sys.argv[1:])
    result = pretrain(Path(args.out), settings, progress=not args.quiet, command=command)
    f = result["figures"]
    print(f"backbone: {args.out}\n  VAE round trip {f['vae_psnr']:.2f} dB PSNR "
          f"({f['vae_psnr_agent']:.2f} in the agent's "
          f"mask); with the agent masked {f['masked_psnr_outside']:.2f} dB outside the mask, "
          f"{f['masked_psnr_inside']:.2f} dB inside ({f['held_out_clips']} held-out clips)\n"
          f"  model.preset=synthetic model.pretrained={args.out} "
          f"model.image_encoder={os.path.join(args.out, 'image_encoder')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
