"""The synthetic benchmark of the method: the full objective and the three ablations, same seed and steps.

    python -m bench.ablations [--out runs/ablations] [--steps 40,200] [--clips 96] [--held-out 96]
                                   [--frames 9 --size 32 --batch-size 12] [--lpips-weights PATH]
                                   [--variants full,no_disentangle] [--set KEY=VALUE ...] [--agent-words neutral]

Writes training shards (data seed 0) and held-out shards (data seed 1) with data.synthetic and
generic prompts (the prompt does not name the task, so the task must come from the hand motion and
object trajectories), trains configs/demo.yaml with each objective from the same seed, evaluates its
export with evaluation.evaluate (probes k-fold cross-validated over the held-out clips) at each step count
of --steps (a run is resumed from its checkpoint to the next count, which continues it exactly), and
prints (and writes to OUT/table.md) one markdown table of probe accuracies, fidelity metrics and the strength
of the conditioning (cond_ratio; the embodiment-swap effect inside and outside the agent mask, 0-255).
`--set` adds config overrides to every variant (model.injection=zero_proj, optim.lr=1e-4, ...).
Two step counts, because on this balanced benchmark the task contrast alone also removes the
embodiment from z_task given time; L_disentangle removes it sooner (README, "Evaluation").
tests/test_ablations.py runs the same functions at a smaller size.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import shutil
from pathlib import Path

from data.synthetic import write_dataset
from core.config import Config
from core.config_io import load_config
from evaluation.evaluate import main as evaluate_main
from train.trainer import train

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {  # run directory: (table row, overrides of configs/demo.yaml)
    "full": ("full objective", []),
    "no_disentangle": ("w/o L_disentangle", ["loss.lambda_dis=0"]),
    "no_contrast": ("w/o L_contrast", ["loss.lambda_task=0", "loss.lambda_emb=0"]),
    "vace_finetuned": ("VACE-finetuned (FM only)", ["loss.lambda_dis=0", "loss.lambda_task=0", "loss.lambda_emb=0"]),
}
COLUMNS = [("task_from_z_task", "task <- z_task"), ("embodiment_from_z_task", "emb <- z_task"),
           ("embodiment_from_z_emb", "emb <- z_emb"), ("task_from_z_emb", "task <- z_emb")]


def write_benchmark(out: Path, *, clips: int, held_out: int, frames: int, size: int,
                    prompts: str = "generic") -> tuple[Path, Path]:
    """(training shards of data seed 0, held-out shards of data seed 1) under `out`."""
    kw = dict(frames=frames, height=size, width=size, image_size=32, prompts=prompts)
    train_data, held = out / "train-data", out / "held-out"
    write_dataset(out=str(train_data), num_clips=clips, seed=0, **kw)
    write_dataset(out=str(held), num_clips=held_out, seed=1, **kw)
    return train_data, held


def train_variant(run: Path, overrides: list[str], *, train_data: Path, steps: int, seed: int, frames: int, size: int,
                  batch_size: int, quiet: bool = False, resume: bool = False) -> Path:
    """Train configs/demo.yaml with `overrides` in `run` to `steps`, afresh or (`resume`) on from the run's
    newest checkpoint; returns the export directory (rewritten at each call)."""
    if not resume:
        shutil.rmtree(run, ignore_errors=True)
    cfg = load_config(Config, [
        "--config", str(ROOT / "configs" / "demo.yaml"), f"data.shards={train_data}", f"data.num_frames={frames}",
        f"data.height={size}", f"data.width={size}", f"data.batch_size={batch_size}", f"train.max_steps={steps}",
        f"train.seed={seed}", f"train.output_dir={run}", f"train.resume={'auto' if resume else 'never'}", *overrides])
    with contextlib.redirect_stdout(io.StringIO()) if quiet else contextlib.nullcontext():
        return train(cfg).export_dir


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/ablations")
    parser.add_argument("--steps", default="40,200", help="comma-separated step counts to evaluate at, increasing")
    parser.add_argument("--clips", type=int, default=96, help="training clips (data seed 0)")
    parser.add_argument("--held-out", type=int, default=96, help="held-out clips (data seed 1)")
    parser.add_argument("--frames", type=int, default=9)
    parser.add_argument("--size", type=int, default=32, help="frame height and width")
    parser.add_argument("--batch-size", type=int, default=12)
    parser.add_argument("--prompts", choices=("generic", "named", "agent"), default="generic")
    parser.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)}")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="a config override for every variant (repeatable)")
    parser.add_argument("--swap-clips", type=int, default=24, help="passed to evaluation.evaluate")
    parser.add_argument("--agent-words", choices=("keep", "neutral"), default="keep", help="passed to evaluation.evaluate")
    parser.add_argument("--sample-steps", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0, help="training seed (weights, order, noise), the same for every variant")
    parser.add_argument("--lpips-weights", default=None, help="passed to evaluation.evaluate")
    args = parser.parse_args(argv)
    steps = [int(s) for s in args.steps.split(",")]
    if steps != sorted(set(steps)) or steps[0] < 1:
        parser.error(f"--steps: increasing positive step counts, got {args.steps!r}")
    variants = args.variants.split(",")
    if not variants or set(variants) - set(VARIANTS):
        parser.error(f"--variants: of {', '.join(VARIANTS)}, got {args.variants!r}")
    out = Path(args.out)
    train_data, held_out = write_benchmark(out, clips=args.clips, held_out=args.held_out, frames=args.frames,
                                           size=args.size, prompts=args.prompts)
    rows = []
    for count in steps:
        for slug in variants:
            name, overrides = VARIANTS[slug]
            rows.append([name, str(count)] + evaluate_variant(out / slug, overrides + args.overrides, count,
                                                              resume=count != steps[0], train_data=train_data,
                                                              held_out=held_out, args=args))
    header = (["objective", "steps"] + [c for _, c in COLUMNS]
              + ["\\|corr\\|", "CLUB bound", "PSNR", "SSIM", "LPIPS", "cond_ratio", "swap in", "swap out"])
    table = "\n".join(["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows])
    note = (f"{args.clips} training clips, steps of {args.batch_size}, seed {args.seed}, {args.frames}x{args.size}x"
            f"{args.size}, {args.prompts} prompts; probes 4-fold cross-validated over {args.held_out} held-out clips; "
            f"{args.sample_steps} sampling steps; embodiment swap over {args.swap_clips} clips, agent words "
            f"{args.agent_words}; overrides: {' '.join(args.overrides) or 'none'}")
    (out / "table.md").write_text(table + "\n\n" + note + "\n")
    print(table)
    print(note)


def evaluate_variant(run: Path, overrides: list[str], steps: int, *, resume: bool, train_data: Path, held_out: Path,
                     args) -> list[str]:
    """Train `run` to `steps` (on from its checkpoint if `resume`), evaluate its export; the table cells."""
    export = train_variant(run, overrides, train_data=train_data, steps=steps, seed=args.seed, frames=args.frames,
                           size=args.size, batch_size=args.batch_size, resume=resume)
    evaluate_main(["--export", str(export), "--shards", str(held_out), "--out", str(run / f"eval-step-{steps}"),
                   "--steps", str(args.sample_steps), "--max-clips", str(args.held_out), "--videos", "2",
                   "--seed", str(args.seed), "--num-frames", str(args.frames), "--height", str(args.size),
                   "--width", str(args.size), "--swap-clips", str(args.swap_clips), "--agent-words", args.agent_words,
                   *(["--lpips-weights", args.lpips_weights] if args.lpips_weights else [])])
    m = json.loads((run / f"eval-step-{steps}" / "metrics.json").read_text())
    probes, rec, swap = m["disentanglement"]["probes"], m["reconstruction"], m["cross_embodiment"]
    return ([f"{probes[k]['accuracy']:.2f}" if k in probes else "-" for k, _ in COLUMNS]
            + [f"{m['disentanglement']['mean_abs_cross_correlation']:.3f}", f"{m['disentanglement']['club_bound']:.3f}",
               f"{rec['psnr']:.2f}", f"{rec['ssim']:.3f}", f"{rec['lpips']:.3f}" if "lpips" in rec else "-",
               f"{m['conditioning']['cond_ratio']:.4f}"]
            + [f"{swap[k]:.2f}" if k in swap else "-" for k in ("swap_change_inside_mask", "swap_change_outside_mask")])


if __name__ == "__main__":
    main()
