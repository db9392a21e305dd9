"""Evaluate an export on held-out clips: fidelity, cross-embodiment transfer, disentanglement.

    python -m evaluation.evaluate --export DIR --shards DIR --out DIR [--i3d PATH] [--lpips-weights PATH]
                             [--steps N] [--guidance G] [--scheduler unipc|euler] [--shift S] [--max-clips 64]
                             [--num-frames F --height H --width W] [--allow-departures NAME,...]
                             [--swap-clips 16] [--fvd-min-clips 16]

Clips are cut to --num-frames x --height x --width at --fps, by default the clip the export was trained at (its
`trained_clip`; 17 x 64 x 64 at 15 fps for an export that records none). Before the export loads, the held-out set
and that size are judged by data/fitness.py (the table in docs/data.md): all-ones or empty agent masks are
refused, no object trajectories, one image per embodiment and another clip size than the trained one are warned
about (a size of more than 4x the trained tokens is refused), each with its expected cost or fix;
--allow-departures NAME,... goes on anyway.

Writes OUT/metrics.json, OUT/videos/*.mp4 (source | masked context | generated | target, and the
cross-embodiment renderings) and OUT/plots/*.png (t-SNE of z_task and z_emb coloured by task and by
embodiment; the task/embodiment correlation heatmap). Every metric that cannot be computed here is
named in metrics.json under "unavailable" with the reason, never faked. Each stage is announced on stderr
with the time so far. Exit status (core/cli.py): 0 when the evaluation ran; 2 for bad input (a damaged export,
shards it cannot read, a bad argument), refused with nothing written: --out is claimed only once the export,
the weights files given and the held-out clips are read; 1 for the environment (--out cannot be written, a
disk full: one line naming the path); Ctrl-C: one line, 130.

Every clip is sampled by the inference pipeline (inference.Pipeline) with the export's sampler settings (its
config.json `sampler`: scheduler, steps, guidance, shift, negative prompt), which --steps, --guidance,
--scheduler and --shift override; each clip's noise comes from (--seed, its key), as translate draws it. So the
figures are those of the inference a user runs; metrics.json records the settings (`sampler`), the export (path
and hash) and the shards it measured.

- Reconstruction: each clip re-rendered from its own z_task and z_emb with its VACE context: PSNR,
  SSIM (evaluation/metrics.py), LPIPS (needs --lpips-weights; evaluation/lpips.py says which files), FVD
  (needs --i3d, the TorchScript I3D of the standard FVD, called as detector(videos, rescale=False,
  resize=True, return_features=True); loaded once, for this FVD and the transfers').
- Conditioning strength: cond_ratio, the decoupled cross-attention's output RMS over the residual stream's,
  per adapter block, averaged over the reconstructions' denoising steps.
- Cross-embodiment: the embodiment-swap effect: clips rendered with the z_emb of a clip of another embodiment,
  same seed; the mean absolute pixel change (0-255) against their own rendering inside the agent mask and
  outside it (--agent-words neutral: the backbone reads the prompt without its agent words); background
  preservation of every transfer (PSNR, SSIM outside the agent mask dilated by --dilate, against the source).
  Transfer fidelity, for clips with a counterpart of the target embodiment (data.synthetic --counterparts: the
  same clip drawn with the target's look): PSNR, SSIM (and LPIPS) of the transfer against the counterpart over
  the frame and in the agent region (the union of the source's and the counterpart's dilated agent masks:
  PSNR over its pixels, SSIM and LPIPS over its bbox; evaluation/transfers.py, shared with validation).
  Transfer probe (`cross_embodiment.transfer_probe`): does the generated agent read as the target embodiment?
  An agent crop of each transfer (the crop data.trajectories stores as an embodiment image, from the source
  clip's agent mask, which the transfer keeps) encoded to z_emb by the frozen image encoder and the embodiment
  encoder; a linear embodiment probe fit on the same crops of the held-out source clips (stratified k-fold: each
  transfer classified by a probe that never saw its source clip) gives the share classified as the target
  (target_accuracy) and as the source (source_rate); reference rows: the probe's cross-validated accuracy on the
  source crops and on the reconstructions' crops; chance = 1 / number of embodiments.
  Transfer FVD (`cross_embodiment.transfer_fvd`, needs --i3d): per target embodiment with --fvd-min-clips
  transfers and held-out clips of that embodiment or more, the FVD of the transfers against those clips, and
  the mean weighted by transfers.
- The judge (`cross_embodiment.judge`, with --judge: an embodiment classifier on agent crops of rendered clips,
  evaluation/judge.py, the same for every model): the share of transfers it reads as their target embodiment
  (per target) and as their source, and its accuracy on the held-out clips' own renders and counterparts.
- The VACE baseline (`cross_embodiment.vace_baseline`, with --vace-baseline): the paper's baseline, the backbone
  alone (its own VACE branch, no trained part) with the target clip's embodiment image as VACE's reference image
  (`reference_images`, as WanVACEPipeline takes it), on the same swaps, seeds and counterparts as the transfers:
  fidelity against the counterparts (over the frame and in the agent region, per target embodiment) and
  background preservation, measured as the transfers are.
- Transfer from a target embodiment image (--embodiment-image, the paper's C_tau): the first --swap-clips clips
  rendered with z_emb of that image; background preservation: PSNR and SSIM outside the agent mask dilated by
  --dilate pixels, against the source clip.
- Disentanglement: held-out linear-probe accuracy of task and embodiment from each space (k-fold
  cross-validated over the held-out clips, so each is tested once), the mean absolute
  cross-correlation of the two spaces, and the CLUB bound. The baseline beside them: embodiment <- mask, the
  same probe on the agent mask alone (its frames' mean pooled to 16x16: its shape; and its area, mean and std),
  a path to the embodiment outside z_task and z_emb that no loss controls (--mask box hides it).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from checkpoints.export import frozen_identity, load_exported, read_export_config
from core.cli import InputError, Parser, refusing
from core.clip_shape import shape_problem
from core.config_io import AT_LEAST_1, NON_NEGATIVE, POSITIVE, SEED, Domain, config_hash
from core.outputs import check, claim
from data import fitness
from data.embodiment_image import BACKGROUND_HELP, DEFAULT_BACKGROUND
from data.provenance import survey
from data.shards import list_shards
from data.masks import MASK_KINDS
from data.prompts import AGENT_WORDS
from evaluation import media
from evaluation import metrics as M
from evaluation import judge as J
from evaluation.heldout import Embeddings, embed, held_out_batches, labels
from evaluation.lpips import load_lpips, lpips_video
from evaluation.probes import probe_accuracies
from evaluation.transfers import (NO_I3D, cut_counterparts, image_transfers, swap_transfers, transfer_fvd,
                                  transfer_probe)
from inference.pipeline import Pipeline, Settings, default_device, read_image, vace_only
from inference.sampler import SCHEDULERS, clip_seed
from model.conditioned import injection_ratios, recording_injection


def _load_i3d(path: str, device: torch.device) -> Callable[[torch.Tensor], torch.Tensor]:
    """The TorchScript I3D of the standard FVD, loaded once for every FVD of the evaluation: a function from uint8
    videos [N, F, H, W, 3] to the detector's features [N, D] (float64, on the CPU), called 16 clips at a time as
    detector(x, rescale=False, resize=True, return_features=True) with x in [-1, 1], [N, 3, F, H, W]."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"--i3d {path}: no such file (the TorchScript I3D of the standard FVD, a local path)")
    try:
        with warnings.catch_warnings():  # the standard FVD's detector is TorchScript, whatever torch's plans for it
            warnings.filterwarnings("ignore", message=".*torch.jit.load.* is deprecated", category=DeprecationWarning)
            detector = torch.jit.load(path, map_location=device).eval()
    except (RuntimeError, ValueError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else repr(exc)
        raise InputError(f"--i3d {path}: not a TorchScript module ({first})") from None

    def features(videos: torch.Tensor) -> torch.Tensor:
        rows = []
        with torch.no_grad():
            for chunk in videos.split(16):
                x = chunk.to(device).permute(0, 4, 1, 2, 3).float() / 127.5 - 1
                f = detector(x, rescale=False, resize=True, return_features=True)
                if not isinstance(f, torch.Tensor) or f.ndim != 2 or len(f) != len(chunk):
                    raise InputError(f"--i3d {path}: expected features [{len(chunk)}, D] for {len(chunk)} clips, got "
                                     f"{tuple(f.shape) if isinstance(f, torch.Tensor) else type(f).__name__}")
                rows.append(f.double().cpu())
        return torch.cat(rows)

    return features


@dataclass(frozen=True, kw_only=True)
class EvalSettings:
    """What an evaluation measures and how (`python -m evaluation.evaluate`'s arguments, which say what each is)."""

    export: str
    shards: str
    out: str
    i3d: str | None = None
    fvd_min_clips: int = 16
    lpips_weights: str | None = None
    steps: int | None = None
    guidance: float | None = None
    scheduler: str | None = None
    shift: float | None = None
    max_clips: int = 64
    videos: int = 4
    swap_clips: int = 16
    agent_words: str = "keep"
    embodiment_image: str | None = None
    vace_baseline: bool = False
    mask: str = "tracked"
    dilate: int = 8
    device: str | None = None
    num_frames: int = 17
    height: int = 64
    width: int = 64
    fps: float = 15.0
    seed: int = 0
    probe_folds: int = 4
    judge: str | None = None
    image_background: str = "white"
    allow_departures: str | None = None

    # Where an evaluation reads and writes, not what it measures.
    LOCATION = ("export", "shards", "out", "device")

    def measured(self) -> dict:
        """The settings that decide the figures (every one but where it reads, writes and runs)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in self.LOCATION}


def _records(args: EvalSettings, model, frozen, device: torch.device, features: dict | None = None) -> list[dict]:
    """Each held-out clip's batch, frozen features and embeddings (raw shards only: videos to compare against);
    `features` maps a clip's key to its frozen features computed before (and takes the ones computed here)."""
    records = []
    for batch in held_out_batches(args.shards, num_frames=args.num_frames, height=args.height, width=args.width,
                                  mask_kind=args.mask,
                                  fps=args.fps, max_clips=args.max_clips, seed=args.seed):
        if "features" in batch:
            raise InputError(f"--shards {args.shards}: evaluation needs raw shards (videos to compare against), not "
                             "precomputed ones")
        key = batch["key"][0]
        x = features.get(key) if features is not None else None
        if x is None:
            x = frozen.inputs(batch, device)
            if features is not None:
                features[key] = x
        z_task, z_emb = embed(model, x)
        (task,), (embodiment,) = labels(batch)
        records.append(dict(key=batch["key"][0], task=task, embodiment=embodiment, batch=batch, x=x, z_task=z_task,
                            z_emb=z_emb))
    return records


def _reconstruction(args, records, render, lpips_model, i3d, real_features, unavailable: dict,
                    out: Path) -> tuple[dict, list]:
    """Each clip re-rendered from its own z_task and z_emb: PSNR, SSIM, LPIPS and FVD (with `i3d`, `_load_i3d`,
    against the clips' features `real_features`) against the clip; and the renderings (uint8 [F, H, W, 3] each)."""
    generated, targets = [], []
    for i, r in enumerate(records):
        fake = render(r, r["z_emb"])
        generated.append(fake)
        targets.append(r["batch"]["video"][0])
        if i < args.videos:
            media.write_video(out / "videos" / f"reconstruction-{i:03d}.mp4", media.comparison_panels(r["batch"], fake),
                              args.fps)
    real, fake = torch.stack(targets), torch.stack(generated)
    result = dict(psnr=M.psnr(fake.float() / 255, real.float() / 255),
                  ssim=M.ssim(fake.float() / 255, real.float() / 255))
    if lpips_model is not None:
        try:
            result["lpips"] = lpips_video(lpips_model, fake, real)
        except ValueError as exc:  # frames too small for the AlexNet trunk
            unavailable["lpips"] = str(exc)
    else:
        unavailable["lpips"] = ("no --lpips-weights given (LPIPS v0.1 AlexNet: the lpips package's alex.pth and "
                                "torchvision's alexnet-owt-7be5be79.pth, a local path; see evaluation/lpips.py)")
    if i3d is not None:
        result["fvd"] = M.frechet_distance_of_features(real_features, i3d(fake))
    else:
        unavailable["fvd"] = NO_I3D
    return result, generated


def mask_features(masks_bfhw: torch.Tensor, side: int = 16) -> torch.Tensor:
    """[B, side * side]: each clip's agent mask averaged over its frames and pooled to side x side (its shape)."""
    mean = masks_bfhw.float().mean(1, keepdim=True)
    return torch.nn.functional.adaptive_avg_pool2d(mean, side).flatten(1)


def mask_area_features(masks_bfhw: torch.Tensor) -> torch.Tensor:
    """[B, 2]: the share of the frame the mask covers, mean and std over the clip's frames."""
    area = masks_bfhw.float().mean((2, 3))
    return torch.stack([area.mean(1), area.std(1)], 1)


def _disentanglement(args, records, club, unavailable: dict, out: Path) -> dict:
    """Linear probes (k-fold), the spaces' mean absolute cross-correlation, the CLUB bound; the Figure-4 plots."""
    e = Embeddings.of([(r["z_task"].cpu(), r["z_emb"].cpu(), [r["task"]], [r["embodiment"]]) for r in records])
    club = club.cpu()
    probes = {}
    if len(records) >= 6:
        probes = probe_accuracies(e, folds=args.probe_folds, seed=args.seed)
        if len(set(e.embodiments)) > 1:  # the baseline: what the agent mask alone (its shape, its area) tells
            masks = torch.stack([r["batch"]["mask"][0] for r in records])
            folds = min(args.probe_folds, len(records))
            probes["embodiment_from_mask"] = M.linear_probe(mask_features(masks), e.embodiments, folds=folds,
                                                            seed=args.seed)
            probes["embodiment_from_mask_area"] = M.linear_probe(mask_area_features(masks), e.embodiments,
                                                                 folds=folds, seed=args.seed)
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


class _Stages:
    """One line on stderr as each stage of the evaluation starts, with the seconds since the command began."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()

    def __call__(self, text: str) -> None:
        print(f"evaluate: [{time.perf_counter() - self.t0:5.0f} s] {text}", file=sys.stderr, flush=True)


def clip_defaults(args, config: dict) -> None:
    """--num-frames, --height, --width and --fps not given: the export's `trained_clip`, else 17 x 64 x 64 at 15
    fps (the demo's); InputError for a shape the backbone does not take."""
    trained = config.get("trained_clip") or {}
    for name, default in (("num_frames", 17), ("height", 64), ("width", 64), ("fps", 15.0)):
        if getattr(args, name) is None:
            setattr(args, name, trained.get(name, default))
    problem = shape_problem(args.num_frames, args.height, args.width, names=("--num-frames", "--height", "--width"))
    if problem:
        raise InputError(problem)


def check_fitness(args, config: dict) -> None:
    """The held-out set and the clip size judged by data/fitness.py before the export loads: a refusal is a
    UserError (one line), a warning one line on stderr."""
    allowed = fitness.parse_allowed(args.allow_departures, "evaluate")
    found = fitness.found(survey(list_shards(args.shards)), "evaluate")
    found.update(fitness.clip_size(config.get("trained_clip"), args.num_frames, args.height, args.width))
    fitness.judge(found, "evaluate", allowed).enforce(f"--shards {args.shards}")


def evaluate(args: EvalSettings, *, features: dict | None = None) -> dict:
    """The evaluation's metrics (what OUT/metrics.json holds). Writes --out (core/outputs.py: a folder holding other
    files is refused, an earlier evaluation there is replaced, and the command says so). The folder is checked first
    and claimed only once every input is read, so that a refusal leaves nothing behind.

    `features`, for a caller that evaluates many exports of one backbone on the same held-out clips and settings (the
    benchmark): a dict this call reads the clips' frozen features from and adds them to, per backbone (the export's
    frozen models, checkpoints.export.frozen_identity), so that the frozen encoders run once per clip, not once per
    evaluation."""
    out = Path(args.out)
    identity = config_hash({k: v for k, v in dataclasses.asdict(args).items() if k != "out"})
    check(out, writer=WRITER, identity=identity)  # the folder's refusals (and whether it can be written) first
    check_fitness(args, read_export_config(args.export))
    stage = _Stages()
    lpips_model = load_lpips(args.lpips_weights) if args.lpips_weights else None  # a bad path fails before sampling
    image = read_image(args.embodiment_image, background=args.image_background) if args.embodiment_image else None
    judge = J.load(args.judge) if args.judge else None  # not a judge: refused first
    device = torch.device(args.device) if args.device else default_device()
    i3d = _load_i3d(args.i3d, device) if args.i3d else None  # a bad path fails before sampling
    stage(f"loading the export {args.export} on {device}")
    model, club, frozen = load_exported(args.export, device=device)
    model.eval()
    if not frozen.loaded:
        raise InputError(f"--export {args.export}: its frozen encoders could not be loaded")
    # The inference a user runs: the export's sampler settings, unless the command overrides them.
    settings = Settings(**read_export_config(args.export)["sampler"]).replace(
        steps=args.steps, guidance_scale=args.guidance, scheduler=args.scheduler, shift=args.shift)
    pipe = Pipeline(model, frozen, settings=settings, export_dir=args.export)
    stage(f"reading and embedding up to {args.max_clips} held-out clips of {args.shards}")
    if features is not None:
        features = features.setdefault(config_hash(dict(frozen_identity(read_export_config(args.export)),
                                                        clip=(args.shards, args.num_frames, args.height, args.width,
                                                              args.fps, args.mask, args.max_clips, args.seed))), {})
    records = _records(args, model, frozen, device, features)
    output = claim(out, writer=WRITER, identity=identity)
    real_features = i3d(torch.stack([r["batch"]["video"][0] for r in records])) if i3d is not None else None
    neutral_words = settings.replace(agent_words="neutral")

    def render(r, z_emb, neutral: bool = False):
        """Clip `r` sampled towards `z_emb` by the inference pipeline, its noise from (--seed, its key); with
        `neutral` the backbone reads its prompt without the agent words (prepared once per clip and kind)."""
        key = "prepared_neutral" if neutral else "prepared"
        if key not in r:
            r[key] = pipe.prepare(r["batch"], settings=neutral_words if neutral else settings,
                                  vace_context=r["x"]["vace_context"])
        out = pipe.sample(r[key], seeds=[clip_seed(args.seed, r["key"])], z_emb=z_emb, settings=settings)
        return out["frames"][0]

    baseline = None
    if args.vace_baseline:
        vace = vace_only(pipe)
        blank = torch.zeros(1, model.cond_tokens.task.in_features)

        def baseline(r, image):
            """Clip `r` by the backbone alone with `image` as VACE's reference image, its noise from (--seed, its key):
            the clip's prepared context (the same frozen models') with the image's frame put before it."""
            if "prepared" not in r:
                r["prepared"] = pipe.prepare(r["batch"], settings=settings, vace_context=r["x"]["vace_context"])
            prepared = vace.with_references(r["prepared"], [[image]])
            return vace.sample(prepared, seeds=[clip_seed(args.seed, r["key"])], z_emb=blank,
                               settings=settings)["frames"][0]

    unavailable = {}
    result = dict(clips=len(records), export=dict(path=str(args.export), hash=pipe.export_hash),
                  shards=str(args.shards), seed=args.seed, sampler=settings.to_dict())
    stage(f"reconstruction: {len(records)} clips, {settings.steps} denoising steps each")
    with recording_injection(model):  # cond_ratio over every denoising step of the reconstructions
        result["reconstruction"], generated = _reconstruction(args, records, render, lpips_model, i3d, real_features,
                                                              unavailable, out)
        ratios = injection_ratios(model)
    result["conditioning"] = dict(injection=model.injection, cond_ratio=float(ratios.mean()),
                                  cond_ratio_per_block=[round(float(v), 6) for v in ratios])
    stage(f"embodiment swaps: up to {args.swap_clips} clips")
    result["cross_embodiment"], transfers = swap_transfers(args, records, render, generated, unavailable, out,
                                                           lpips_model=lpips_model, baseline=baseline)
    if baseline is None:
        unavailable["vace_baseline"] = ("no --vace-baseline (the backbone alone, the target image as its reference "
                                        "image)")
    stage("transfer probe and transfer FVD")
    for name, value in (("transfer_probe", transfer_probe(args, records, generated, transfers, model, frozen,
                                                          unavailable)),
                        ("transfer_fvd", transfer_fvd(args, records, transfers, i3d, real_features, unavailable))):
        if value is not None:
            result["cross_embodiment"][name] = value
    if judge is not None:
        stage(f"the judge {args.judge} on the transfers and the held-out renders")
        counterparts, _ = cut_counterparts(args.shards, [r["batch"] for r in records], num_frames=args.num_frames,
                                           height=args.height, width=args.width)
        result["cross_embodiment"]["judge"] = J.judge_transfers(judge, records, transfers, counterparts)
        if baseline is not None and "vace_baseline" in result["cross_embodiment"]:
            result["cross_embodiment"]["vace_baseline"]["judge"] = J.judge_transfers(
                judge, records, [dict(t, video=t["baseline_video"]) for t in transfers if "baseline_video" in t],
                counterparts)
    else:
        unavailable["judge"] = ("no --judge given (an embodiment classifier on rendered agent crops: "
                                "evaluation/judge.py)")
    if image is not None:
        stage(f"transfers to --embodiment-image {args.embodiment_image}")
        result["image_transfer"] = image_transfers(args, records, render, model, frozen, image, out)
    else:
        unavailable["image_transfer"] = "no --embodiment-image given (the target robot's end-effector image)"
    stage("disentanglement: probes, cross-correlation, CLUB bound, plots")
    result["disentanglement"] = _disentanglement(args, records, club, unavailable, out)
    result["unavailable"] = unavailable
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    output.done()
    stage(f"done: {out / 'metrics.json'}")
    return result


@refusing(interrupted_say="the evaluation in --out is unfinished; the same command replaces it")
def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m evaluation.evaluate", description=__doc__.split("\n\n")[0])
    count, size = AT_LEAST_1.arg(int), Domain(lo=16).arg(int)
    parser.add_argument("--export", required=True)
    parser.add_argument("--shards", required=True, help="held-out raw shards")
    parser.add_argument("--out", required=True)
    parser.add_argument("--i3d", default=None, help="TorchScript I3D for FVD (local path)")
    parser.add_argument("--fvd-min-clips", type=Domain(lo=2).arg(int), default=16,
                        help="transfer FVD: only for target embodiments with this many transfers and held-out clips")
    parser.add_argument("--lpips-weights", default=None,
                        help="LPIPS v0.1 AlexNet weights: a directory with alex.pth and alexnet-owt-7be5be79.pth, "
                             "or one file with both (local path; evaluation/lpips.py)")
    parser.add_argument("--steps", type=count, default=None,
                        help="denoising steps (default: the export's sampler; paper: 50)")
    parser.add_argument("--guidance", type=NON_NEGATIVE.arg(float), default=None,
                        help="classifier-free guidance scale (default: the export's sampler; <= 1: off)")
    parser.add_argument("--scheduler", choices=SCHEDULERS, default=None, help="default: the export's sampler")
    parser.add_argument("--shift", type=POSITIVE.arg(float), default=None, help="default: the export's sampler")
    parser.add_argument("--max-clips", type=count, default=64)
    parser.add_argument("--videos", type=NON_NEGATIVE.arg(int), default=4, help="clips whose videos are written")
    parser.add_argument("--swap-clips", type=NON_NEGATIVE.arg(int), default=16,
                        help="clips rendered again with another embodiment's z_emb (the embodiment-swap effect)")
    parser.add_argument("--agent-words", choices=AGENT_WORDS, default="keep",
                        help="transfers: the backbone reads the source prompt as it is (keep) or with its agent words "
                             "replaced by 'the agent' (neutral; docs/evaluation.md, Agent words in the prompt)")
    parser.add_argument("--embodiment-image", default=None,
                        help="a target robot's end-effector image: transfers to it, with background preservation")
    parser.add_argument("--image-background", default=DEFAULT_BACKGROUND, help="--embodiment-image: " + BACKGROUND_HELP)
    parser.add_argument("--vace-baseline", action="store_true",
                        help="also render each swap with the backbone alone, the target clip's embodiment image as "
                             "VACE's reference image (the paper's VACE baseline), measured as the transfers are")
    parser.add_argument("--mask", choices=MASK_KINDS, default="tracked",
                        help="the agent mask the model redraws: as stored, or a coarse box that hides the agent's "
                             "shape (data/masks.py; train with the same data.mask)")
    parser.add_argument("--dilate", type=NON_NEGATIVE.arg(int), default=8,
                        help="pixels the agent mask is dilated by for background metrics")
    parser.add_argument("--device", default=None, help="default: cuda when present, else cpu")
    parser.add_argument("--num-frames", type=count, default=None,
                        help="frames per clip (default: the export's trained_clip, else 17)")
    parser.add_argument("--height", type=size, default=None, help="default: the export's trained_clip, else 64")
    parser.add_argument("--width", type=size, default=None, help="default: the export's trained_clip, else 64")
    parser.add_argument("--fps", type=POSITIVE.arg(float), default=None, help="default: the export's, else 15")
    parser.add_argument("--seed", type=SEED.arg(int), default=0)
    parser.add_argument("--judge", default=None,
                        help="an embodiment judge (evaluation/judge.py): the share of transfers it reads as the target")
    parser.add_argument("--probe-folds", type=Domain(lo=2).arg(int), default=4,
                        help="k-fold cross-validation of the linear probes over the held-out clips (each tested once)")
    fitness.allow_argument(parser, "evaluate")
    args = parser.parse_args(argv)
    given = (args.num_frames or 1, args.height or 16, args.width or 16)  # a size not given is the export's: valid
    problem = shape_problem(*given, names=("--num-frames", "--height", "--width"))
    if problem:
        parser.error(problem)
    clip_defaults(args, read_export_config(args.export))
    result = evaluate(EvalSettings(**vars(args)))
    print(json.dumps({k: v for k, v in result.items() if k != "unavailable"}, indent=1))
    print(f"unavailable: {', '.join(result['unavailable']) or 'none'}; written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
