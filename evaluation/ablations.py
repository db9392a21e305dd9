"""The synthetic benchmark of the method: the full objective and the three ablations, same seed and steps.

    python -m evaluation.ablations [--out runs/ablations] [--steps 40] [--clips 48] [--held-out 24]

Writes training shards (seed 0) and held-out shards (seed 1) with data.synthetic, trains
configs/demo.yaml with each objective, evaluates each export with train.evaluate, and prints (and
writes to OUT/table.md) one markdown table of probe accuracies and fidelity metrics.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from data.synthetic import write_dataset
from train.config import Config
from train.config_io import load_config
from train.evaluate import main as evaluate_main
from train.trainer import train

VARIANTS = {  # run directory: (table row, overrides of configs/demo.yaml)
    "full": ("full objective", []),
    "no_disentangle": ("w/o L_disentangle", ["loss.lambda_dis=0"]),
    "no_contrast": ("w/o L_contrast", ["loss.lambda_task=0", "loss.lambda_emb=0"]),
    "vace_finetuned": ("VACE-finetuned (FM only)", ["loss.lambda_dis=0", "loss.lambda_task=0", "loss.lambda_emb=0"]),
}
COLUMNS = [("task_from_z_task", "task <- z_task"), ("embodiment_from_z_task", "emb <- z_task"),
           ("embodiment_from_z_emb", "emb <- z_emb"), ("task_from_z_emb", "task <- z_emb")]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/ablations")
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--clips", type=int, default=48)
    parser.add_argument("--held-out", type=int, default=24)
    parser.add_argument("--sample-steps", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    out = Path(args.out)
    train_data, held_out = out / "train-data", out / "held-out"
    write_dataset(out=str(train_data), num_clips=args.clips, seed=0)
    write_dataset(out=str(held_out), num_clips=args.held_out, seed=1)
    rows = []
    for slug, (name, overrides) in VARIANTS.items():
        run = out / slug
        shutil.rmtree(run, ignore_errors=True)  # a fresh run each time
        cfg = load_config(Config, ["--config", "configs/demo.yaml", f"data.shards={train_data}", f"train.max_steps={args.steps}",
                                   f"train.seed={args.seed}", f"train.output_dir={run}", "train.resume=never", *overrides])
        export = train(cfg).export_dir
        evaluate_main(["--export", str(export), "--shards", str(held_out), "--out", str(run / "eval"),
                       "--steps", str(args.sample_steps), "--max-clips", str(args.held_out), "--videos", "2",
                       "--seed", str(args.seed)])
        m = json.loads((run / "eval" / "metrics.json").read_text())
        probes = m["disentanglement"]["probes"]
        rows.append([name] + [f"{probes[k]['accuracy']:.2f}" if k in probes else "-" for k, _ in COLUMNS]
                    + [f"{m['disentanglement']['mean_abs_cross_correlation']:.3f}", f"{m['disentanglement']['club_bound']:.3f}",
                       f"{m['reconstruction']['psnr']:.2f}", f"{m['reconstruction']['ssim']:.3f}"])
    header = ["objective"] + [c for _, c in COLUMNS] + ["|corr|", "CLUB bound", "PSNR", "SSIM"]
    table = "\n".join(["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows])
    chance = f"(held-out probes on {args.held_out} clips, a third of them as the test split)"
    (out / "table.md").write_text(table + "\n\n" + chance + "\n")
    print(table)
    print(chance)


if __name__ == "__main__":
    main()
