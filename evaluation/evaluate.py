"""Evaluate an export on held-out clips: fidelity, cross-embodiment transfer, disentanglement.

    python -m evaluation.evaluate --export DIR --shards DIR --out DIR [--i3d PATH] [--lpips-weights PATH]
                             [--steps 50] [--guidance 1.0] [--max-clips 64] [--num-frames 17 --height 64 --width 64]

Writes OUT/metrics.json, OUT/videos/*.mp4 (source | masked context | generated | target, and the
cross-embodiment renderings) and OUT/plots/*.png (t-SNE of z_task and z_emb coloured by task and by
embodiment; the task/embodiment correlation heatmap). Every metric that cannot be computed here is
named in metrics.json under "unavailable" with the reason, never faked. Exit status 0 when the
evaluation ran.

- Reconstruction: each clip re-rendered from its own z_task and z_emb with its VACE context: PSNR,
  SSIM (evaluation/metrics.py), LPIPS (needs --lpips-weights; evaluation/lpips.py says which files), FVD
  (needs --i3d, the TorchScript I3D of the standard FVD, called as detector(videos, rescale=False,
  resize=True, return_features=True)).
- Cross-embodiment: each clip's task rendered with the z_emb of a clip of another embodiment.
- Disentanglement: held-out linear-probe accuracy of task and embodiment from each space (k-fold
  cross-validated over the held-out clips, so each is tested once), the mean absolute
  cross-correlation of the two spaces, and the CLUB bound.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from checkpoints.export import load_exported
from core.cli import Parser
from core.config_io import AT_LEAST_1, NON_NEGATIVE, POSITIVE, SEED, Domain, config_hash
from core.outputs import claim
from evaluation import media
from evaluation import metrics as M
from evaluation.heldout import Embeddings, embed, held_out_batches, labels
from evaluation.lpips import load_lpips, lpips_video
from evaluation.probes import probe_accuracies
from evaluation.sampling import sample_latents


def _fvd(i3d_path: str, real: torch.Tensor, fake: torch.Tensor) -> float:
    detector = torch.jit.load(i3d_path).eval()

    def features(v):  # uint8 [N, F, H, W, 3] -> [-1, 1] [N, 3, F, H, W]
        x = v.permute(0, 4, 1, 2, 3).float() / 127.5 - 1
        return detector(x, rescale=False, resize=True, return_features=True)

    with torch.no_grad():
        return M.frechet_distance_of_features(features(real), features(fake))


def _records(args, model, frozen) -> list[dict]:
    """Each held-out clip's batch, frozen features and embeddings (raw shards only: videos to compare against)."""
    records = []
    for batch in held_out_batches(args.shards, num_frames=args.num_frames, height=args.height, width=args.width,
                                  fps=args.fps, max_clips=args.max_clips, seed=args.seed):
        if "features" in batch:
            raise RuntimeError("evaluation needs raw shards (videos to compare against), not precomputed ones")
        x = frozen.inputs(batch, torch.device("cpu"))
        z_task, z_emb = embed(model, x)
        (task,), (embodiment,) = labels(batch)
        records.append(dict(key=batch["key"][0], task=task, embodiment=embodiment, batch=batch, x=x, z_task=z_task,
                            z_emb=z_emb))
    return records


def _reconstruction(args, records, render, lpips_model, unavailable: dict, out: Path) -> dict:
    """Each clip re-rendered from its own z_task and z_emb: PSNR, SSIM, LPIPS and FVD against the clip."""
    generated, targets = [], []
    for i, r in enumerate(records):
        fake = render(r, r["z_emb"])
        generated.append(fake)
        targets.append(r["batch"]["video"][0])
        if i < args.videos:
            media.write_video(out / "videos" / f"reconstruction-{i:03d}.mp4", media.comparison_panels(r["batch"], fake),
                              args.fps)
    real, fake = torch.stack(targets), torch.stack(generated)
    result = dict(psnr=M.psnr(fake.float() / 255, real.float() / 255), ssim=M.ssim(fake.float() / 255, real.float() / 255))
    if lpips_model is not None:
        try:
            result["lpips"] = lpips_video(lpips_model, fake, real)
        except ValueError as exc:  # frames too small for the AlexNet trunk
            unavailable["lpips"] = str(exc)
    else:
        unavailable["lpips"] = ("no --lpips-weights given (LPIPS v0.1 AlexNet: the lpips package's alex.pth and "
                                "torchvision's alexnet-owt-7be5be79.pth, a local path; see evaluation/lpips.py)")
    if args.i3d:
        result["fvd"] = _fvd(args.i3d, real, fake)
    else:
        unavailable["fvd"] = "no --i3d given (the TorchScript I3D of the standard FVD, a local path)"
    return result


def _transfers(args, records, render, unavailable: dict, out: Path) -> dict:
    """Each clip's task rendered with the z_emb of the first clip of another embodiment (videos only)."""
    transfers = 0
    for i, r in enumerate(records):
        other = next((o for o in records if o["embodiment"] != r["embodiment"]), None)
        if other is None or transfers >= args.videos:
            continue
        fake = render(r, other["z_emb"])
        media.write_video(out / "videos" / f"transfer-{i:03d}-to-{other['embodiment']}.mp4",
                          [r["batch"]["video"][0].numpy(), fake.numpy()], args.fps)
        transfers += 1
    if transfers == 0:
        unavailable["cross_embodiment"] = ("--videos 0" if args.videos <= 0 else
                                           "the held-out clips have a single embodiment")
    return dict(videos=transfers)


def _disentanglement(args, records, club, unavailable: dict, out: Path) -> dict:
    """Linear probes (k-fold), the spaces' mean absolute cross-correlation, the CLUB bound; the Figure-4 plots."""
    e = Embeddings.of([(r["z_task"], r["z_emb"], [r["task"]], [r["embodiment"]]) for r in records])
    probes = {}
    if len(records) >= 6:
        probes = probe_accuracies(e, folds=args.probe_folds, seed=args.seed)
    if not probes:
        unavailable["probes"] = "fewer than 6 clips or a single label"
    corr_mean, _ = M.cross_correlation(e.z_task, e.z_emb)
    with torch.no_grad():
        bound = float(club.bound(e.z_task, e.z_emb))
    if len(records) >= 4:
        media.latent_figures(e.z_task, e.z_emb, e.tasks, e.embodiments, out / "plots", seed=args.seed)
    else:
        unavailable["plots"] = "fewer than 4 clips"
    return dict(probes=probes, mean_abs_cross_correlation=corr_mean, club_bound=bound)


WRITER = "evaluation.evaluate"


def evaluate(args) -> dict:
    """Writes --out (claimed first, core/outputs.py: a folder holding other files is refused, an earlier
    evaluation there is replaced, and the command says so)."""
    out = Path(args.out)
    output = claim(out, writer=WRITER, identity=config_hash({k: v for k, v in vars(args).items() if k != "out"}))
    (out / "videos").mkdir(parents=True, exist_ok=True)
    (out / "plots").mkdir(parents=True, exist_ok=True)
    lpips_model = load_lpips(args.lpips_weights) if args.lpips_weights else None  # a bad path fails before sampling
    model, club, frozen = load_exported(args.export)
    model.eval()
    if not frozen.loaded:
        raise RuntimeError("the export's frozen encoders could not be loaded")
    records = _records(args, model, frozen)
    negative = frozen.encode_text([""])[0] if args.guidance > 1 else None

    def render(r, z_emb):
        lat = sample_latents(model, vace_context=r["x"]["vace_context"], text_features=r["x"]["text_features"],
                             z_task=r["z_task"], z_emb=z_emb, steps=args.steps, guidance=args.guidance,
                             negative_text_features=negative, seed=args.seed)
        return frozen.decode_video(lat)[0]

    unavailable = {}
    result = dict(clips=len(records), steps=args.steps, guidance=args.guidance, seed=args.seed)
    result["reconstruction"] = _reconstruction(args, records, render, lpips_model, unavailable, out)
    result["cross_embodiment"] = _transfers(args, records, render, unavailable, out)
    result["disentanglement"] = _disentanglement(args, records, club, unavailable, out)
    result["unavailable"] = unavailable
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    output.done()
    return result


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m evaluation.evaluate", description=__doc__.split("\n\n")[0])
    count, size = AT_LEAST_1.arg(int), Domain(lo=16).arg(int)
    parser.add_argument("--export", required=True)
    parser.add_argument("--shards", required=True, help="held-out raw shards")
    parser.add_argument("--out", required=True)
    parser.add_argument("--i3d", default=None, help="TorchScript I3D for FVD (local path)")
    parser.add_argument("--lpips-weights", default=None,
                        help="LPIPS v0.1 AlexNet weights: a directory with alex.pth and alexnet-owt-7be5be79.pth, or one "
                             "file with both (local path; evaluation/lpips.py)")
    parser.add_argument("--steps", type=count, default=50, help="denoising steps (paper: 50)")
    parser.add_argument("--guidance", type=NON_NEGATIVE.arg(float), default=1.0)
    parser.add_argument("--max-clips", type=count, default=64)
    parser.add_argument("--videos", type=NON_NEGATIVE.arg(int), default=4, help="clips whose videos are written")
    parser.add_argument("--num-frames", type=count, default=17)
    parser.add_argument("--height", type=size, default=64)
    parser.add_argument("--width", type=size, default=64)
    parser.add_argument("--fps", type=POSITIVE.arg(float), default=15.0)
    parser.add_argument("--seed", type=SEED.arg(int), default=0)
    parser.add_argument("--probe-folds", type=Domain(lo=2).arg(int), default=4,
                        help="k-fold cross-validation of the linear probes over the held-out clips (each tested once)")
    args = parser.parse_args(argv)
    if (args.num_frames - 1) % 4 or args.height % 16 or args.width % 16:
        parser.error(f"--num-frames must be 4k+1 and --height, --width multiples of 16 (the VAE and the patch), got "
                     f"{args.num_frames}x{args.height}x{args.width}")
    try:
        result = evaluate(args)
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        print(f"error: {' '.join(str(exc).splitlines())}", file=sys.stderr)
        return 2
    print(json.dumps({k: v for k, v in result.items() if k != "unavailable"}, indent=1))
    print(f"unavailable: {', '.join(result['unavailable']) or 'none'}; written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
