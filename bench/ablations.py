"""The synthetic benchmark of the method: the full objective and the three ablations, over training seeds.

    python -m bench.ablations [--out runs/ablations] [--steps 40,200] [--seeds 0,1,2,3,4] [--held-out-seeds 100,101]
                              [--check [bench/claims.yaml]] [--jobs 2]
                              [--clips 96] [--held-out 96] [--frames 9 --size 32 --batch-size 12]
                              [--variants full,no_disentangle] [--set KEY=VALUE ...] [--agent-words neutral]
                              [--lpips-weights PATH]
    python -m bench.ablations --merge DIR [DIR ...] --out MERGED [--check]

Writes training shards (data seed 0) and held-out shards (data seed 1, with counterparts: each clip also
drawn with every other embodiment's look) with data.synthetic and generic prompts (the prompt does not
name the task, so the task must come from the hand motion and object trajectories), trains
configs/demo.yaml with each objective from each training seed (weights, order, noise; the same seed for
every variant), evaluates its export with evaluation.evaluate (probes k-fold cross-validated over the
held-out clips) at each step count of --steps (a run is resumed from its checkpoint to the next count,
which continues it exactly), and prints (and writes to OUT/table.md) one markdown table: probe accuracies,
fidelity, the strength of the conditioning (cond_ratio; the embodiment-swap effect inside and outside the
agent mask, 0-255), the transfers' fidelity against their counterparts in the agent region (beside the same of
the clip's own rendering, `own agent PSNR`, what the swap starts from) and the transfer probe (the share of
transfers whose re-encoded agent crop reads as the target embodiment). With
several seeds each cell is the mean over the seeds with its range, `mean (min..max)`; OUT/per_seed.md
has every seed's table and OUT/results.json every value. `--set` adds config overrides to every variant
(model.injection=zero_proj, optim.lr=1e-4, ...).

A seed's results are kept in OUT/seed-<seed>/cells.json with the identity of the settings and of the
package's code: a rerun of the same code with the same settings reuses them (a stopped benchmark goes on
from the seeds it finished; the variants, seeds, `--figure` and `--vace-baseline` are not settings of a cell, so a run
with more or fewer of them reuses every cell it can, and `--vace-baseline` recomputes a kept full objective's cell
only when it lacks the baseline's); other settings or code retrain. `--jobs N` trains N seeds at once, each in its own process with its share of the CPU threads.

`--check` holds the results against the claims of bench/claims.yaml (each a difference of two objectives' cells at
a step count, with its margin and the share of seeds it must hold on): OUT/claims-<date>-<commit>.md says, per
claim and per seed group, on how many seeds it holds and by how much (a claim whose variants or step count the run
leaves out is listed as not run); the exit status is 1 when a measured claim fails.
Tuning seeds (`--seeds`) are those any default or setting was chosen on; held-out seeds (`--held-out-seeds`) are
fixed before a claim is measured and never used to choose anything: the table and the check give them apart.

`--variants paper_<name>` switches one departure from the paper back to its form (bench/departures.yaml; `paper_form`:
all of them): beside `full` the report gives a departures table, paper's form minus default per seed group.
`--merge` reports benchmark folders run separately (the same settings and code, other seeds or variants) as one.

`--vace-baseline` adds the paper's VACE baseline as a row of its own: the backbone alone (its own VACE branch, no
trained part) with each swap's target image as VACE's reference image, rendered and measured by the full objective's
evaluation on the same swaps, seeds and counterparts (evaluation.evaluate --vace-baseline); the margins give the full
objective and FM only minus it per seed.

Two step counts, because on this balanced benchmark the task contrast alone also removes the
embodiment from z_task given time; L_disentangle removes it sooner (results/ablations-cpu2-2026-12-16-7d850ef.md).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import statistics
import sys
import threading
import time
from datetime import date
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import yaml

from bench.provenance import commit, machine
from core import atomic
from core.cli import Parser
from core.config import Config
from core.config_io import AT_LEAST_1, SEED, config_hash, load_config
from data.masks import MASK_KINDS
from data.synthetic.shards import write_dataset
from evaluation.evaluate import main as evaluate_main
from train.trainer import train

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {  # run directory: (table row, overrides of configs/demo.yaml)
    "full": ("full objective", []),
    "no_disentangle": ("w/o L_disentangle", ["loss.lambda_dis=0"]),
    "no_contrast": ("w/o L_contrast", ["loss.lambda_task=0", "loss.lambda_emb=0"]),
    "vace_finetuned": ("VACE-finetuned (FM only)", ["loss.lambda_dis=0", "loss.lambda_task=0", "loss.lambda_emb=0"]),
}
ABLATIONS = tuple(VARIANTS)  # the paper's rows: the default --variants
# The form of L_disentangle the null margin replaced (results/null-margin-tuning-backbone-v3-cpu2-2026-12-18-4af2e1d.md).
VARIANTS["constant_margin"] = ("full, constant margin 0.2", ["club.null_margin=false"])
# The departures from the paper (bench/departures.yaml): paper_<name> switches one back, paper_form all of them.
DEPARTURES = yaml.safe_load((ROOT / "bench" / "departures.yaml").read_text(encoding="utf-8"))["departures"]
VARIANTS.update({f"paper_{d['name']}": (f"paper's {d['name'].replace('_', ' ')}", list(d["set"])) for d in DEPARTURES})
VARIANTS["paper_form"] = ("the paper's form throughout", [o for d in DEPARTURES for o in d["set"]])
DEPARTURE_CELLS = ("task_from_z_task", "embodiment_from_z_task", "transfer_agent_psnr", "transfer_probe", "swap_in")
PROBES = [("task_from_z_task", "task <- z_task"), ("embodiment_from_z_task", "emb <- z_task"),
          ("embodiment_from_z_emb", "emb <- z_emb"), ("task_from_z_emb", "task <- z_emb"),
          ("embodiment_from_mask", "emb <- mask")]
# cell name -> (column header, digits); the probe cells first, in PROBES' order
COLUMNS = {**{name: (header, 2) for name, header in PROBES},
           "cross_correlation": ("\\|corr\\|", 3), "club_bound": ("CLUB bound", 3),
           "psnr": ("PSNR", 2), "ssim": ("SSIM", 3), "lpips": ("LPIPS", 3), "cond_ratio": ("cond_ratio", 3),
           "swap_in": ("swap in", 2), "swap_out": ("swap out", 2),
           "background_psnr": ("background PSNR", 2),
           "transfer_agent_psnr": ("transfer agent PSNR", 2), "transfer_agent_ssim": ("transfer agent SSIM", 3),
           "transfer_agent_lpips": ("transfer agent LPIPS", 3),
           "own_agent_psnr": ("own agent PSNR", 2), "transfer_psnr": ("transfer PSNR", 2),
           "transfer_probe": ("transfer probe", 2),
           # transfers to the embodiment the backbone never drew (the backbone's held_out_embodiment)
           "novel_agent_psnr": ("-> novel emb agent PSNR", 2), "novel_agent_ssim": ("-> novel emb agent SSIM", 3),
           "novel_agent_lpips": ("-> novel emb agent LPIPS", 3), "novel_probe": ("-> novel emb probe", 2)}
COMMITTED_BACKBONE = ROOT / "bench" / "synthetic-backbone"
# The paper's VACE baseline (--vace-baseline): the backbone alone with the target image as VACE's reference image,
# rendered by the full objective's evaluation on the same swaps; its cells are kept as "vace:<cell>".
VACE_ROW = "VACE + reference image (no training)"
VACE_CELLS = ("background_psnr", "transfer_agent_psnr", "transfer_agent_ssim", "transfer_agent_lpips", "transfer_psnr",
              "novel_agent_psnr", "novel_agent_ssim", "novel_agent_lpips")


def write_benchmark(out: Path, *, clips: int, held_out: int, frames: int, size: int, prompts: str = "generic",
                    counterparts: bool = False) -> tuple[Path, Path]:
    """(training shards of data seed 0, held-out shards of data seed 1) under `out`; `counterparts`: the
    held-out clips also drawn with every other embodiment's look (which changes none of the clips themselves)."""
    kw = dict(frames=frames, height=size, width=size, image_size=32, prompts=prompts)
    train_data, held = out / "train-data", out / "held-out"
    write_dataset(out=str(train_data), num_clips=clips, seed=0, **kw)
    write_dataset(out=str(held), num_clips=held_out, seed=1, counterparts=counterparts, **kw)
    return train_data, held


def resolve_backbone(args) -> None:
    """args.backbone -> 'tiny' or a bench.backbone folder; sets the config overrides it needs (model, sampler, data
    size and mask), the embodiment it never drew and its identity (part of a seed's identity)."""
    if args.backbone is None:
        args.backbone = str(COMMITTED_BACKBONE) if (COMMITTED_BACKBONE / "report.json").is_file() else "tiny"
    mask = [f"data.mask={args.mask}"]
    if args.backbone == "tiny":
        args.size = args.size or 32
        args.backbone_overrides, args.novel_embodiment, args.backbone_identity = mask, None, "tiny"
        return
    report = json.loads((Path(args.backbone) / "report.json").read_text())
    folder = Path(args.backbone).resolve()
    args.size = args.size or report["settings"]["size"]
    args.novel_embodiment = report["figures"]["held_out_embodiment"]
    from bench.backbone.__main__ import weights_digest

    args.backbone_identity = weights_digest(folder)
    args.backbone_overrides = [
        "model.preset=synthetic", f"model.pretrained={folder}", f"model.image_encoder={folder / 'image_encoder'}",
        # the export's sampler: the backbone's scheduler and shift, no guidance (evaluation samples with it)
        "sampler.scheduler=unipc", f"sampler.shift={report['settings']['shift']}", "sampler.guidance_scale=1",
        f"sampler.steps={args.sample_steps}", *mask]


def precompute(raw: Path, out: Path, args) -> Path:
    """The training shards' frozen features (data.precompute, with the backbone's VAE and encoders), once."""
    from data.precompute import main as precompute_main

    status = precompute_main(["--shards", str(raw), "--out", str(out), "--config", str(ROOT / "configs" / "demo.yaml"),
                              f"data.num_frames={args.frames}", f"data.height={args.size}", f"data.width={args.size}",
                              *args.backbone_overrides])
    if status != 0:
        raise RuntimeError(f"precompute of {raw} failed (status {status})")
    return out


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


def cells_of(metrics: dict, novel: str | None = None) -> dict[str, float | None]:
    """One table row's values from an evaluation's metrics.json (None where the evaluation has none); `novel`: the
    embodiment the backbone never drew, whose transfers get their own cells."""
    probes, rec = metrics["disentanglement"]["probes"], metrics["reconstruction"]
    swap = metrics["cross_embodiment"]
    counterpart = swap.get("counterpart", {})
    own = counterpart.get("references", {}).get("own", {})
    novel_cells = counterpart.get("by_target", {}).get(novel, {})
    cells = {name: probes[name]["accuracy"] if name in probes else None for name, _ in PROBES}
    cells.update(cross_correlation=metrics["disentanglement"]["mean_abs_cross_correlation"],
                 club_bound=metrics["disentanglement"]["club_bound"], psnr=rec["psnr"], ssim=rec["ssim"],
                 lpips=rec.get("lpips"), cond_ratio=metrics["conditioning"]["cond_ratio"],
                 swap_in=swap.get("swap_change_inside_mask"), swap_out=swap.get("swap_change_outside_mask"),
                 background_psnr=swap.get("background", {}).get("psnr"),
                 transfer_agent_psnr=counterpart.get("agent_psnr"), transfer_agent_ssim=counterpart.get("agent_ssim"),
                 transfer_agent_lpips=counterpart.get("agent_lpips"),
                 own_agent_psnr=own.get("agent_psnr"), transfer_psnr=counterpart.get("psnr"),
                 transfer_probe=swap.get("transfer_probe", {}).get("target_accuracy"),
                 **{f"novel_agent_{m}": novel_cells.get(f"agent_{m}") for m in ("psnr", "ssim", "lpips")},
                 novel_probe=swap.get("transfer_probe", {}).get("target_accuracy_by_target", {}).get(novel))
    vace = swap.get("vace_baseline")
    if vace is not None:
        fidelity = vace.get("counterpart") or {}
        novel_vace = fidelity.get("by_target", {}).get(novel, {})
        cells.update({"vace:background_psnr": vace["background"]["psnr"], "vace:transfer_psnr": fidelity.get("psnr"),
                      **{f"vace:transfer_agent_{m}": fidelity.get(f"agent_{m}") for m in ("psnr", "ssim", "lpips")},
                      **{f"vace:novel_agent_{m}": novel_vace.get(f"agent_{m}") for m in ("psnr", "ssim", "lpips")}})
    return cells


def evaluate_variant(run: Path, overrides: list[str], steps: int, *, resume: bool, train_data: Path, held_out: Path,
                     seed: int, args, quiet: bool = False) -> dict[str, float | None]:
    """Train `run` to `steps` (on from its checkpoint if `resume`), evaluate its export; the row's values."""
    export = train_variant(run, overrides, train_data=train_data, steps=steps, seed=seed, frames=args.frames,
                           size=args.size, batch_size=args.batch_size, resume=resume, quiet=quiet)
    with contextlib.redirect_stdout(io.StringIO()) if quiet else contextlib.nullcontext():
        status = evaluate_main([
            "--export", str(export), "--shards", str(held_out), "--out", str(run / f"eval-step-{steps}"),
            "--steps", str(args.sample_steps), "--max-clips", str(args.held_out), "--videos", "2", "--seed", str(seed),
            "--num-frames", str(args.frames), "--height", str(args.size), "--width", str(args.size),
            "--swap-clips", str(args.swap_clips), "--agent-words", args.agent_words, "--mask", args.mask,
            *(["--lpips-weights", args.lpips_weights] if args.lpips_weights else []),
            *(["--vace-baseline"] if _with_baseline(run.name, args) else [])])
    if status != 0:
        raise RuntimeError(f"evaluation of {run} at step {steps} failed (status {status})")
    return cells_of(json.loads((run / f"eval-step-{steps}" / "metrics.json").read_text()), args.novel_embodiment)


SOURCES = ("core", "model", "data", "checkpoints", "inference", "evaluation", "train", "configs")


# What a seed's cells do not depend on. `vace_baseline` adds the baseline's cells to the full objective's and
# changes none of them: a kept full cell without them is recomputed when a run asks for them (`_serves`).
IDENTITY_FREE = {"out", "seeds", "held_out_seeds", "jobs", "seed", "check", "figure", "variants", "variant_list",
                 "vace_baseline"}


def _identity(args) -> str:
    """What a seed's results depend on: every setting but the output folder, the seeds, the job count and the
    variants (each variant's cells are kept apart: adding one trains only it), and the package's code and configs
    (a changed objective retrains)."""
    code = hashlib.sha256()
    for path in sorted(p for folder in SOURCES for p in (ROOT / folder).rglob("*") if p.suffix in (".py", ".yaml")):
        code.update(str(path.relative_to(ROOT)).encode() + b"\0" + path.read_bytes())
    settings = {k: v for k, v in vars(args).items() if k not in IDENTITY_FREE}
    return config_hash(dict(settings, code=code.hexdigest(), backbone=args.backbone_identity))


def _with_baseline(slug: str, args) -> bool:
    """Whether the variant's evaluation also renders the VACE baseline (its cells kept with the full objective's)."""
    return args.vace_baseline and slug == "full"


def _serves(slug: str, count: int, cells: dict, args) -> bool:
    """A kept cell serves this run: it exists, and carries the baseline's cells where this run asks for them."""
    key = f"{slug}@{count}"
    return key in cells and (not _with_baseline(slug, args) or f"vace:{VACE_CELLS[0]}" in cells[key])


def _exit_with(parent: int) -> None:
    """A worker's initializer: the worker ends itself when its parent is gone (killed by SIGTERM or SIGKILL, which
    leaves a ProcessPoolExecutor's workers training on otherwise)."""
    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(130)

    threading.Thread(target=watch, daemon=True, name="exit-with-parent").start()


def run_seed(seed: int, args, train_data: Path, held_out: Path, *, threads: int | None = None,
             quiet: bool = False) -> dict[str, dict[str, float | None]]:
    """Every variant at every step count from training seed `seed`: {"<variant>@<steps>": cells}; each cell reused
    from OUT/seed-<seed>/cells.json when it was written with the same settings (any variant list)."""
    if threads is not None:
        import torch
        torch.set_num_threads(threads)
    folder = Path(args.out) / f"seed-{seed}"
    kept, identity = folder / "cells.json", _identity(args)
    cells = {}
    if kept.exists():
        record = json.loads(kept.read_text())
        if record.get("identity") == identity:
            cells = record["cells"]  # the variants this seed finished with these settings, whichever run asked
    folder.mkdir(parents=True, exist_ok=True)
    for count in args.step_counts:
        for slug in args.variant_list:
            if not _serves(slug, count, cells, args):
                cells[f"{slug}@{count}"] = evaluate_variant(
                    folder / slug, args.backbone_overrides + VARIANTS[slug][1] + args.overrides, count,
                    resume=count != args.step_counts[0],
                    train_data=train_data, held_out=held_out, seed=seed, args=args, quiet=quiet)
                atomic.write_text(kept, json.dumps(dict(identity=identity, seed=seed, cells=cells), indent=1))  # kept per cell
    return {f"{slug}@{count}": cells[f"{slug}@{count}"] for count in args.step_counts for slug in args.variant_list}


def _fmt(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def summary(values: list[float | None], digits: int) -> str:
    """One cell over the seeds: the value itself for one seed, else `mean (min..max)`; `-` where a seed has none."""
    if not values or any(v is None for v in values):
        return "-"
    if len(values) == 1:
        return _fmt(values[0], digits)
    return f"{_fmt(statistics.fmean(values), digits)} ({_fmt(min(values), digits)}..{_fmt(max(values), digits)})"


def table(results: dict[int, dict], args, *, per_seed: int | None = None) -> str:
    """The markdown table over the seeds of `results` (or of seed `per_seed` alone)."""
    seeds = [per_seed] if per_seed is not None else sorted(results)
    header = ["objective", "steps"] + [h for h, _ in COLUMNS.values()]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for count in args.step_counts:
        for slug in args.variant_list:
            row = [VARIANTS[slug][0], str(count)]
            for name, (_, digits) in COLUMNS.items():
                row.append(summary([results[s].get(f"{slug}@{count}", {}).get(name) for s in seeds], digits))  # - if absent
            lines.append("| " + " | ".join(row) + " |")
    last = f"full@{args.step_counts[-1]}"
    if all(f"vace:{VACE_CELLS[0]}" in results[s].get(last, {}) for s in seeds):
        row = [VACE_ROW, "0"] + [summary([results[s][last].get(f"vace:{name}") for s in seeds], digits)
                                 if name in VACE_CELLS else "-" for name, (_, digits) in COLUMNS.items()]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def margins(results: dict[int, dict], args) -> list[str]:
    """The per-seed comparisons the ablations are for (where both variants ran): embodiment <- z_task at the first
    step count, w/o L_disentangle minus full; task <- z_task at the last, full minus w/o L_disentangle and minus
    w/o L_contrast."""
    first, last = args.step_counts[0], args.step_counts[-1]
    rows = []

    def diff(seed, a, b, step, name, b_name=None):
        x = results[seed].get(f"{a}@{step}", {}).get(name)
        y = results[seed].get(f"{b}@{step}", {}).get(b_name or name)
        return None if x is None or y is None else x - y

    vace = "vace:transfer_agent_psnr"  # the VACE baseline's cell, kept with the full objective's (--vace-baseline)
    for title, a, b, step, *names in (
            (f"emb <- z_task at step {first}, w/o L_dis minus full", "no_disentangle", "full", first,
             "embodiment_from_z_task"),
            (f"task <- z_task at step {last}, full minus w/o L_dis", "full", "no_disentangle", last, "task_from_z_task"),
            (f"emb <- z_task at step {last}, full minus w/o L_dis", "full", "no_disentangle", last,
             "embodiment_from_z_task"),
            (f"task <- z_task at step {last}, full minus w/o L_contrast", "full", "no_contrast", last,
             "task_from_z_task"),
            (f"transfer agent PSNR at step {last}, full minus FM only", "full", "vace_finetuned", last,
             "transfer_agent_psnr"),
            (f"transfer probe at step {last}, full minus FM only", "full", "vace_finetuned", last, "transfer_probe"),
            (f"transfer agent PSNR at step {last}, full minus VACE + reference image", "full", "full", last,
             "transfer_agent_psnr", vace),
            (f"transfer agent PSNR at step {last}, FM only minus VACE + reference image", "vace_finetuned", "full",
             last, "transfer_agent_psnr", vace)):
        values = {s: diff(s, a, b, step, *names) for s in sorted(results)}
        if all(v is not None for v in values.values()):
            rows.append(f"- {title}: " + ", ".join(f"seed {s} {v:+.2f}" for s, v in values.items()))
    # The swap's locality: the change outside the agent mask as a share of the change inside (target: <= 1/5).
    swaps = {s: results[s].get(f"full@{last}", {}) for s in sorted(results)}
    ratios = {s: c["swap_out"] / c["swap_in"] for s, c in swaps.items() if c.get("swap_out") is not None
              and c.get("swap_in")}
    if ratios and len(ratios) == len(swaps):
        rows.append(f"- swap out / swap in at step {last}, full objective ({sum(r <= 0.2 for r in ratios.values())} of "
                    f"{len(ratios)} seeds at most 1/5): " + ", ".join(f"seed {s} {r:.2f}" for s, r in ratios.items()))
    return rows


def departures_table(results: dict[int, dict], args) -> str:
    """Per departure that ran (paper_<name> beside full at the last step count): the paper's form, the default, the
    --set that gives the paper's form, and per cell of DEPARTURE_CELLS the paper's form minus the default over the
    seeds of `results`: mean, and on how many seeds it is higher."""
    last = args.step_counts[-1]
    slugs = [f"paper_{d['name']}" for d in DEPARTURES] + ["paper_form"]
    header = ["departure", "the paper's form", "default", "--set for the paper's form"] + [
        f"{COLUMNS[c][0]}: paper - default" for c in DEPARTURE_CELLS]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    described = {f"paper_{d['name']}": d for d in DEPARTURES}
    for slug in slugs:
        if slug not in args.variant_list or "full" not in args.variant_list:
            continue
        d = described.get(slug, dict(name="all of them", paper="the paper's form throughout", default="the defaults"))
        row = [d["name"].replace("_", " "), d["paper"], d["default"], " ".join(f"`{o}`" for o in VARIANTS[slug][1])]
        for cell in DEPARTURE_CELLS:
            diffs = []
            for seed in sorted(results):
                a = results[seed].get(f"{slug}@{last}", {}).get(cell)
                b = results[seed].get(f"full@{last}", {}).get(cell)
                diffs.append(None if a is None or b is None else a - b)
            known = [x for x in diffs if x is not None]
            row.append("-" if len(known) < len(diffs) or not known else
                       f"{statistics.fmean(known):+.2f} ({sum(x > 0 for x in known)} of {len(known)} higher)")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) if len(lines) > 2 else ""


# What --merge may differ in: where and how the runs ran, which seeds and variants; everything else must agree.
MERGE_FREE = IDENTITY_FREE | {"merge", "steps", "step_counts"}


def merge(folders: list[str]) -> tuple[dict[int, dict], dict[str, list[int]], dict]:
    """(results per seed, seed groups, settings) of benchmark folders run separately (each OUT/results.json and
    OUT/seed-*/cells.json): ValueError naming the folders when their settings or code differ, a seed is tuning in
    one and held-out in another, or one cell has two values."""
    results: dict[int, dict] = {}
    groups: dict[str, list[int]] = {"tuning": [], "held-out": []}
    first, identities = None, {}
    for folder in folders:
        path = Path(folder) / "results.json"
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"--merge: {path} is not a benchmark's results ({type(e).__name__}: {e})") from None
        settings = {k: v for k, v in record["settings"].items() if k not in MERGE_FREE}
        if first is None:
            first = (folder, settings)
        elif settings != first[1]:
            keys = sorted(k for k in set(settings) | set(first[1]) if settings.get(k) != first[1].get(k))
            raise ValueError(f"--merge: {folder} and {first[0]} ran with other settings ({', '.join(keys)})")
        for kept in sorted(Path(folder).glob("seed-*/cells.json")):
            identities[json.loads(kept.read_text())["identity"]] = folder
        if len(identities) > 1:
            raise ValueError(f"--merge: {' and '.join(sorted(set(identities.values())))} ran other code or settings "
                             "(their seeds' identities differ): rerun one with the other's code")
        for group, seeds in record["groups"].items():
            other = "held-out" if group == "tuning" else "tuning"
            clash = sorted(set(seeds) & set(groups[other]))
            if clash:
                raise ValueError(f"--merge: seed {clash[0]} is a {group} seed in {folder} and a {other} seed before")
            groups[group] += [s for s in seeds if s not in groups[group]]
        for seed, cells in record["results"].items():
            mine = results.setdefault(int(seed), {})
            for key, values in cells.items():
                if key in mine and mine[key] != values:
                    raise ValueError(f"--merge: seed {seed} {key} differs between {folder} and an earlier folder")
                mine[key] = values
    return results, {g: sorted(s) for g, s in groups.items()}, record["settings"]


CLAIM_KEYS = {"name", "cell", "step", "a", "b", "margin", "share"}


def load_claims(path: str | Path, args) -> list[dict]:
    """The claims of a claims file, each validated; a claim whose variants or step count this run leaves out is kept
    with its reason in `not_run` (reported, never counted as holding), and a file none of whose claims can be
    measured by this run is refused."""
    try:
        claims = yaml.safe_load(Path(path).read_text(encoding="utf-8"))["claims"]
    except (OSError, yaml.YAMLError, TypeError, KeyError) as e:
        raise ValueError(f"--check: {path} is not a readable claims file ({type(e).__name__}: {e})") from None
    for i, claim in enumerate(claims):
        where = f"--check: {path}, claim {i + 1}"
        if not isinstance(claim, dict) or set(claim) != CLAIM_KEYS:
            raise ValueError(f"{where}: needs exactly the keys {', '.join(sorted(CLAIM_KEYS))}")
        if claim["cell"] not in COLUMNS:
            raise ValueError(f"{where}: cell {claim['cell']!r} is not one of {', '.join(COLUMNS)}")
        for side in ("a", "b"):
            if claim[side] not in VARIANTS:
                raise ValueError(f"{where}: variant {claim[side]!r} is not one of {', '.join(VARIANTS)}")
        if not isinstance(claim["step"], int) or claim["step"] < 1:
            raise ValueError(f"{where}: step {claim['step']!r} is not a positive step count")
        if not 0 < float(claim["share"]) <= 1:
            raise ValueError(f"{where}: share {claim['share']} is not in (0, 1]")
        missing = [claim[side] for side in ("a", "b") if claim[side] not in args.variant_list]
        reasons = ([f"variant {', '.join(missing)} not among --variants"] if missing else []) + (
            [f"step {claim['step']} not among --steps"] if claim["step"] not in args.step_counts else [])
        claim["not_run"] = "; ".join(reasons) or None
    if claims and all(c["not_run"] for c in claims):
        raise ValueError(f"--check: {path}: this run measures none of its claims (--variants {args.variants}, "
                         f"--steps {args.steps}; claim 1: {claims[0]['not_run']})")
    return claims


def check(results: dict[int, dict], claims: list[dict], groups: dict[str, list[int]]) -> list[dict]:
    """Per claim and seed group: the margin on each seed (cell(a) - cell(b)), the seeds it holds on, the verdict."""
    out = []
    for claim in claims:
        if claim.get("not_run"):
            out.append(dict(claim=claim, group="all", diffs={}, held=[], measured=[], holds=None))
            continue
        for group, seeds in groups.items():
            if not seeds:
                continue
            cell, step = claim["cell"], claim["step"]
            diffs = {}
            for seed in seeds:
                a = results[seed].get(f"{claim['a']}@{step}", {}).get(cell)
                b = results[seed].get(f"{claim['b']}@{step}", {}).get(cell)
                diffs[seed] = None if a is None or b is None else a - b
            held = [s for s, d in diffs.items() if d is not None and d >= claim["margin"]]
            measured = [s for s, d in diffs.items() if d is not None]
            holds = bool(measured) and len(held) >= claim["share"] * len(seeds)
            out.append(dict(claim=claim, group=group, diffs=diffs, held=held, measured=measured, holds=holds))
    return out


def claims_report(verdicts: list[dict], *, command: str, note: str) -> str:
    """The dated report of a check: command, machine, date, commit, then a line per claim and seed group."""
    lines = [f"# Claims on the synthetic benchmark, {date.today().isoformat()}", "",
             f"- command: `{command}`", f"- machine: {machine()}", f"- commit: {commit()}", f"- settings: {note}", "",
             "| claim | seed group | cell at step | margin | holds on | required | verdict | per seed (a - b) |",
             "|---|---|---|---|---|---|---|---|"]
    for v in verdicts:
        c = v["claim"]
        per_seed = ", ".join(f"{s}: {'-' if d is None else f'{d:+.2f}'}" for s, d in v["diffs"].items())
        verdict = f"not run ({c['not_run']})" if v["holds"] is None else "holds" if v["holds"] else "FAILS"
        lines.append(f"| {c['name']} ({VARIANTS[c['a']][0]} minus {VARIANTS[c['b']][0]}) | {v['group']} | "
                     f"{c['cell']} at {c['step']} | {c['margin']:+.2f} | {len(v['held'])} of {len(v['diffs'])} | "
                     f"{c['share']:.0%} | {verdict} | {per_seed} |")
    return "\n".join(lines) + "\n"


def _claims(parser, args) -> list[dict]:
    """--check's claims for this run (none without --check); a bad claims file is a usage error."""
    try:
        return load_claims(args.check, args) if args.check is not None else []
    except ValueError as e:
        parser.error(str(e))


def main(argv=None) -> int:
    parser = Parser(prog="python -m bench.ablations", description=__doc__.split("\n\n")[0])
    count = AT_LEAST_1.arg(int)
    parser.add_argument("--out", default="runs/ablations")
    parser.add_argument("--steps", default="40,200", help="comma-separated step counts to evaluate at, increasing")
    parser.add_argument("--seeds", default=None,
                        help="comma-separated training seeds (weights, order, noise), each the same for every variant; "
                             "default: --seed")
    parser.add_argument("--seed", type=SEED.arg(int), default=0, help="one training seed (when --seeds is not given)")
    parser.add_argument("--held-out-seeds", default="",
                        help="comma-separated training seeds fixed before the claims are measured and never used to "
                             "choose a setting; reported apart from --seeds (the tuning seeds)")
    parser.add_argument("--check", nargs="?", const=str(ROOT / "bench" / "claims.yaml"), default=None, metavar="FILE",
                        help="hold the results against the claims of FILE (default bench/claims.yaml); exit 1 if one fails")
    parser.add_argument("--jobs", type=count, default=1, help="seeds trained at once, each in its own process")
    parser.add_argument("--clips", type=count, default=96, help="training clips (data seed 0)")
    parser.add_argument("--held-out", type=count, default=96, help="held-out clips (data seed 1)")
    parser.add_argument("--backbone", default=None,
                        help="the frozen backbone: 'tiny' (random, built in code) or a bench.backbone folder (default: "
                             "the committed bench/synthetic-backbone when present, else tiny)")
    parser.add_argument("--mask", choices=MASK_KINDS, default="tracked",
                        help="the agent mask trained and evaluated with (data.mask; data/masks.py)")
    parser.add_argument("--figure", action="store_true",
                        help="also draw OUT/figure.png: a held-out human clip, its transfers and their counterparts")
    parser.add_argument("--frames", type=count, default=9)
    parser.add_argument("--size", type=count, default=None,
                        help="frame height and width (default: the backbone's, 64; 32 with the tiny one)")
    parser.add_argument("--batch-size", type=count, default=12)
    parser.add_argument("--prompts", choices=("generic", "named", "agent"), default="generic")
    parser.add_argument("--variants", default=",".join(ABLATIONS),
                        help=f"comma-separated, of {', '.join(VARIANTS)} (default: the paper's ablations; paper_<name> "
                             "switches one departure of bench/departures.yaml back to the paper's form)")
    parser.add_argument("--merge", nargs="+", default=None, metavar="DIR",
                        help="no training: one report (OUT/table.md, the departures, --check) of benchmark folders run "
                             "separately with the same settings and code (other seeds or variants)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="a config override for every variant (repeatable)")
    parser.add_argument("--swap-clips", type=AT_LEAST_1.arg(int), default=24, help="passed to evaluation.evaluate")
    parser.add_argument("--agent-words", choices=("keep", "neutral"), default="keep", help="passed to evaluation.evaluate")
    parser.add_argument("--sample-steps", type=count, default=10)
    parser.add_argument("--lpips-weights", default=None, help="passed to evaluation.evaluate")
    parser.add_argument("--vace-baseline", action="store_true",
                        help="also the paper's VACE baseline, a row of its own: the backbone alone with the target "
                             "image as VACE's reference image, on the full objective's swaps (evaluate --vace-baseline)")
    args = parser.parse_args(argv)
    if args.merge:
        try:
            results, groups, settings = merge(args.merge)
        except ValueError as e:
            parser.error(str(e))
        for key in ("clips", "held_out", "frames", "size", "batch_size", "prompts", "swap_clips", "agent_words",
                    "sample_steps", "backbone", "novel_embodiment", "mask", "overrides"):
            setattr(args, key, settings.get(key, getattr(args, key, None)))
        keys = {k for cells in results.values() for k in cells}
        args.step_counts = sorted({int(k.split("@")[1]) for k in keys})
        args.variant_list = [v for v in VARIANTS if any(k.split("@")[0] == v for k in keys)]
        args.steps, args.variants = ",".join(map(str, args.step_counts)), ",".join(args.variant_list)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        return report(results, groups, args, _claims(parser, args), argv, out=out, held_out=None)
    try:
        args.step_counts = [int(s) for s in args.steps.split(",")]
        tuning = [int(s) for s in args.seeds.split(",")] if args.seeds is not None else [args.seed]
        held_seeds = [int(s) for s in args.held_out_seeds.split(",")] if args.held_out_seeds else []
    except ValueError:
        parser.error(f"--steps, --seeds and --held-out-seeds: comma-separated integers, got {args.steps!r}, "
                     f"{args.seeds!r} and {args.held_out_seeds!r}")
    seeds = tuning + held_seeds
    if args.step_counts != sorted(set(args.step_counts)) or args.step_counts[0] < 1:
        parser.error(f"--steps: increasing positive step counts, got {args.steps!r}")
    if len(set(seeds)) != len(seeds) or min(seeds) < 0:
        parser.error(f"--seeds, --held-out-seeds: distinct non-negative seeds, got {args.seeds!r} and "
                     f"{args.held_out_seeds!r}")
    args.variant_list = args.variants.split(",")
    if set(args.variant_list) - set(VARIANTS) or len(set(args.variant_list)) != len(args.variant_list):
        parser.error(f"--variants: distinct names of {', '.join(VARIANTS)}, got {args.variants!r}")
    try:
        resolve_backbone(args)
    except (OSError, ValueError, KeyError) as e:
        parser.error(f"--backbone {args.backbone}: {e}")
    claims = _claims(parser, args)
    out = Path(args.out)
    train_data, held_out = write_benchmark(out, clips=args.clips, held_out=args.held_out, frames=args.frames,
                                           size=args.size, prompts=args.prompts, counterparts=True)
    if args.backbone != "tiny":  # the frozen encoders' work done once: every run trains from the features
        train_data = precompute(train_data, out / "train-features", args)
    jobs = min(args.jobs, len(seeds))
    if jobs == 1:
        results = {seed: run_seed(seed, args, train_data, held_out) for seed in seeds}
    else:  # spawned workers, each with its share of the threads (2 threads each on 2 cores ran 10-20x slower)
        threads = max(1, (os.cpu_count() or 1) // jobs)
        with ProcessPoolExecutor(jobs, mp_context=get_context("spawn"), initializer=_exit_with,
                                 initargs=(os.getpid(),)) as pool:
            futures = {seed: pool.submit(run_seed, seed, args, train_data, held_out, threads=threads, quiet=True)
                       for seed in seeds}
            results = {seed: future.result() for seed, future in futures.items()}
    groups = {"tuning": tuning, "held-out": held_seeds}
    return report(results, groups, args, claims, argv, out=out, held_out=held_out)


def report(results: dict[int, dict], groups: dict[str, list[int]], args, claims: list[dict], argv, *, out: Path,
           held_out: Path | None) -> int:
    """The tables (OUT/table.md, per_seed.md, results.json), the figure, the claims report; the exit status."""
    seeds = [s for g in groups.values() for s in g]
    held_seeds = groups["held-out"]
    note = (f"{args.clips} training clips, steps of {args.batch_size}, "
            + "; ".join(f"{g} seeds {', '.join(map(str, s))}" for g, s in groups.items() if s)
            + f"{' (mean (min..max) over the seeds)' if len(seeds) > 1 else ''}, {args.frames}x{args.size}x{args.size}, "
            f"{args.prompts} prompts; probes 4-fold cross-validated over {args.held_out} held-out clips; "
            f"{args.sample_steps} sampling steps; embodiment swap and transfers against counterparts over "
            f"{args.swap_clips} clips, agent words {args.agent_words}; backbone {args.backbone}"
            f"{f' (never drew {args.novel_embodiment})' if args.novel_embodiment else ''}; mask {args.mask}; "
            f"overrides: {' '.join(args.overrides) or 'none'}")
    text = ""
    for group, members in groups.items():
        if members:
            part = {s: results[s] for s in members}
            heading = f"{group.capitalize()} seeds {', '.join(map(str, members))}:\n\n" if held_seeds else ""
            text += heading + table(part, args) + "\n\n"
            lines = margins(part, args)
            if lines:
                text += "Per seed:\n" + "\n".join(lines) + "\n\n"
            departures = departures_table(part, args)
            if departures:
                text += (f"Departures from the paper ({group} seeds, step {args.step_counts[-1]}; bench/departures.yaml):"
                         f"\n\n{departures}\n\n")
    text += note + "\n"
    (out / "table.md").write_text(text)
    (out / "per_seed.md").write_text("\n\n".join(f"Training seed {s}:\n\n{table(results, args, per_seed=s)}"
                                                 for s in sorted(results)) + "\n")
    settings = {k: v for k, v in vars(args).items()}
    (out / "results.json").write_text(json.dumps(dict(settings=settings, groups=groups,
                                                      results={str(s): r for s, r in results.items()}), indent=1))
    print(text, end="")
    export = out / f"seed-{seeds[0]}" / "full" / "export"
    if args.figure and held_out is not None and "full" in args.variant_list and export.is_dir():
        from bench.figure import transfer_figure

        figure = transfer_figure(export, held_out, out / "figure.png", frames=args.frames, size=args.size,
                                 seed=seeds[0], mask_kind=args.mask)
        print(f"figure: {figure} (the full objective, training seed {seeds[0]}, step {args.step_counts[-1]})")
    if not claims:
        return 0
    verdicts = check(results, claims, groups)
    command = "python -m bench.ablations " + " ".join(argv if argv is not None else sys.argv[1:])
    report = out / f"claims-{date.today().isoformat()}-{commit()}.md"
    report.write_text(claims_report(verdicts, command=command, note=note))
    failed = [v for v in verdicts if v["holds"] is False]
    for v in verdicts:
        if v["holds"] is None:
            print(f"not run: {v['claim']['name']} ({v['claim']['not_run']})")
        else:
            print(f"{'holds' if v['holds'] else 'FAILS'}: {v['claim']['name']} ({v['group']} seeds: "
                  f"{len(v['held'])} of {len(v['diffs'])})")
    print(f"claims report: {report}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
