"""The synthetic benchmark of the method: the paper's ablations and baseline (and any variant), over training seeds.

    python -m bench.ablations [--out runs/ablations] [--steps 40,200] [--seeds 0,1,2,3,4] [--held-out-seeds 100,101]
                              [--check [bench/claims.yaml]] [--jobs 2] [--figure]
                              [--clips 96] [--held-out 96] [--frames 9 --size 64 --batch-size 12]
                              [--variants full,no_disentangle] [--set KEY=VALUE ...] [--agent-words neutral]
                              [--lpips-weights PATH] [--cache DIR]
    python -m bench.ablations --merge DIR [DIR ...] --out MERGED [--check]

Writes training shards (data seed 0) and held-out shards (data seed 1, with counterparts: each clip also drawn
with every other embodiment's look) with data.synthetic and generic prompts (the prompt does not name the task, so
the task must come from the hand motion and object trajectories), trains configs/demo.yaml with each variant of
bench/variants.yaml from each training seed (weights, order, noise; the same seed for every variant), evaluates
its export with evaluation.evaluate at each step count of --steps (a run is resumed from its checkpoint to the next
count), and prints (and writes to OUT/table.md) one markdown table per seed group: probe accuracies, fidelity, the
strength of the conditioning, the embodiment-swap effect inside and outside the agent mask, the transfers' fidelity
against their counterparts in the agent region and the transfer probe (bench/report.py, docs/evaluation.md). The
VACE baseline (`vace_reference`: the backbone alone, the target's image as VACE's reference image) is a variant
that trains nothing. `--set` adds config overrides to every variant.

Every cell (a variant, a seed, a step count) is stored under the key of what it consumed (bench/cells.py: the
resolved config, the schedule, the evaluation's settings, the data's and the backbone's digests, the versions, the
normalised source of the code that ran) in OUT/cells/ (or --cache): a rerun reuses every stored cell and computes
the others, and says which and why. `--jobs N` runs N seeds at once, each in its own process.

`--check` holds the results against the claims of bench/claims.yaml (bench/claims.py): OUT/claims-<date>-<commit>.md
says, per claim and per seed group, on how many seeds it holds; the exit status is 1 when a measured claim fails.
Tuning seeds (`--seeds`) are those any default or setting was chosen on; held-out seeds (`--held-out-seeds`) are
fixed before a claim is measured and never used to choose anything: the table and the check give them apart.
`--variants paper_<name>` switches one departure from the paper back to its form (bench/variants.yaml; `paper_form`:
all of them): beside `full` the report gives a departures table. `--merge` reports benchmark folders run separately
(other seeds or variants, the same data and backbone) as one: the union of their cells, those of this code.
"""

from __future__ import annotations

import shutil
import sys
from datetime import date
from pathlib import Path

from bench import claims as C
from bench import report as R
from bench import variants as V
from bench.provenance import commit
from bench.run import Data, export_of, prepare, run_all, run_seed, say_events
from bench.spec import Spec, resolve_backbone
from core.cli import Parser
from core.config_io import AT_LEAST_1, SEED
from data.masks import MASK_KINDS

ROOT = Path(__file__).resolve().parents[1]


def _ints(text: str, what: str, parser) -> tuple[int, ...]:
    try:
        return tuple(int(s) for s in text.split(",")) if text else ()
    except ValueError:
        parser.error(f"{what}: comma-separated integers, got {text!r}")


def parser_and_catalogue() -> tuple[Parser, V.Catalogue]:
    catalogue = V.load()
    parser = Parser(prog="python -m bench.ablations", description=__doc__.split("\n\n")[0])
    count = AT_LEAST_1.arg(int)
    add = parser.add_argument
    add("--out", default="runs/ablations")
    add("--cache", default=None, help="where the cells are stored (default OUT/cells); a folder several runs share")
    add("--steps", default="40,200", help="comma-separated step counts to evaluate at, increasing")
    add("--seeds", default=None, help="comma-separated training seeds (weights, order, noise), each the same for every "
                                      "variant; default: --seed")
    add("--seed", type=SEED.arg(int), default=0, help="one training seed (when --seeds is not given)")
    add("--held-out-seeds", default="", help="comma-separated training seeds fixed before the claims are measured and "
                                             "never used to choose a setting; reported apart from --seeds "
                                             "(the tuning seeds)")
    add("--check", nargs="?", const=str(ROOT / "bench" / "claims.yaml"), default=None, metavar="FILE",
        help="hold the results against the claims of FILE (default bench/claims.yaml); exit 1 if one fails")
    add("--jobs", type=count, default=1, help="seeds trained at once, each in its own process")
    add("--clips", type=count, default=96, help="training clips (data seed 0)")
    add("--held-out", type=count, default=96, help="held-out clips (data seed 1)")
    add("--backbone", default=None, help="the frozen backbone: 'tiny' (random, built in code) or a bench.backbone "
                                         "folder (default: the committed bench/synthetic-backbone when present, "
                                         "else tiny)")
    add("--mask", choices=MASK_KINDS, default="tracked", help="the agent mask trained and evaluated with (data.mask)")
    add("--figure", action="store_true",
        help="also draw OUT/figure.png: a held-out human clip, its transfers and their counterparts")
    add("--frames", type=count, default=9)
    add("--size", type=count, default=None, help="frame height and width (default: the backbone's; 32 with tiny)")
    add("--batch-size", type=count, default=12)
    add("--prompts", choices=("generic", "named", "agent"), default="generic")
    add("--variants", default=",".join(catalogue.ablations),
        help=f"comma-separated, of {', '.join(catalogue.variants)} (default: the paper's ablations and baseline)")
    add("--merge", nargs="+", default=None, metavar="DIR",
        help="no training: one report of benchmark folders run separately (their cells made by this code)")
    add("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
        help="a config override for every variant (repeatable)")
    add("--swap-clips", type=count, default=24, help="passed to evaluation.evaluate")
    add("--agent-words", choices=("keep", "neutral"), default="keep", help="passed to evaluation.evaluate")
    add("--sample-steps", type=count, default=10)
    add("--lpips-weights", default=None, help="passed to evaluation.evaluate")
    return parser, catalogue


def spec_of(args, parser, catalogue: V.Catalogue) -> Spec:
    """The typed settings of a command line (a usage error, exit 2, for anything wrong)."""
    steps = _ints(args.steps, "--steps", parser)
    tuning = _ints(args.seeds, "--seeds", parser) if args.seeds is not None else (args.seed,)
    held = _ints(args.held_out_seeds, "--held-out-seeds", parser)
    if not steps or list(steps) != sorted(set(steps)) or steps[0] < 1:
        parser.error(f"--steps: increasing positive step counts, got {args.steps!r}")
    seeds = tuning + held
    if len(set(seeds)) != len(seeds) or min(seeds) < 0:
        parser.error(f"--seeds, --held-out-seeds: distinct non-negative seeds, got {args.seeds!r} and "
                     f"{args.held_out_seeds!r}")
    slugs = args.variants.split(",")
    if set(slugs) - set(catalogue.variants) or len(set(slugs)) != len(slugs):
        parser.error(f"--variants: distinct names of {', '.join(catalogue.variants)}, got {args.variants!r}")
    try:
        backbone = resolve_backbone(args.backbone, mask=args.mask, sample_steps=args.sample_steps)
    except (OSError, ValueError, KeyError) as e:
        parser.error(f"--backbone {args.backbone}: {e}")
    out = Path(args.out)
    return Spec(out=out, cache=Path(args.cache) if args.cache else out / "cells", steps=steps, tuning=tuning,
                held_out_seeds=held, variants=tuple(catalogue.variants[s] for s in slugs), catalogue=catalogue,
                backbone=backbone, clips=args.clips, held_out=args.held_out, frames=args.frames,
                size=args.size or backbone.size, batch_size=args.batch_size, prompts=args.prompts, mask=args.mask,
                overrides=tuple(args.overrides), sample_steps=args.sample_steps, swap_clips=args.swap_clips,
                agent_words=args.agent_words, lpips_weights=args.lpips_weights, jobs=args.jobs, check=args.check,
                figure=args.figure)


# What --merge's folders may differ in: which seeds and variants they ran.
MERGE_FREE = ("tuning", "held_out_seeds", "variants")


def merged(folders: list[str], *, out: Path, catalogue: V.Catalogue, check: str | None) -> tuple[Spec, Data]:
    """The spec of the union of benchmark folders (ValueError naming them when they ran other settings or data, or a
    seed is tuning in one and held-out in another); their cells copied into OUT/cells."""
    import json

    first, tuning, held, slugs, data = None, [], [], [], None
    cache = out / "cells"
    for folder in folders:
        path = Path(folder) / "results.json"
        try:
            record = json.loads(path.read_text())
            ran, digests = record["spec"], record["data"]
        except (OSError, ValueError, KeyError) as e:
            raise ValueError(f"--merge: {path} is not a benchmark's results ({type(e).__name__}: {e})") from None
        settings = {k: v for k, v in ran.items() if k not in MERGE_FREE}
        if first is None:
            first, data = (folder, settings), digests
        elif settings != first[1] or any(digests.get(k) != data.get(k)
                                         for k in ("train_digest", "held_out_digest", "judge_digest")):
            differ = sorted(k for k in set(settings) | set(first[1]) if settings.get(k) != first[1].get(k))
            raise ValueError(f"--merge: {folder} and {first[0]} ran other settings or data "
                             f"({', '.join(differ) or 'the data digests'})")
        for seed in ran["tuning"]:
            if seed in held:
                raise ValueError(f"--merge: seed {seed} is a tuning seed in {folder} and a held-out seed before")
        for seed in ran["held_out_seeds"]:
            if seed in tuning:
                raise ValueError(f"--merge: seed {seed} is a held-out seed in {folder} and a tuning seed before")
        tuning += [s for s in ran["tuning"] if s not in tuning]
        held += [s for s in ran["held_out_seeds"] if s not in held]
        slugs += [s for s in ran["variants"] if s not in slugs]
        cache.mkdir(parents=True, exist_ok=True)
        for cell in Path(record["cache"]).glob("*.json"):
            shutil.copy2(cell, cache / cell.name)
    s = first[1]
    backbone = resolve_backbone(s["backbone"], mask=s["mask"], sample_steps=s["sample_steps"])
    if backbone.digest != s["backbone_digest"]:
        raise ValueError(f"--merge: the backbone {s['backbone']} is not the one the folders ran on "
                         "(its weights changed)")
    unknown = [slug for slug in slugs if slug not in catalogue.variants]
    if unknown:
        raise ValueError(f"--merge: variant {unknown[0]} is not in bench/variants.yaml")
    spec = Spec(out=out, cache=cache, steps=tuple(s["steps"]), tuning=tuple(sorted(tuning)),
                held_out_seeds=tuple(sorted(held)),
                variants=tuple(v for v in catalogue.variants.values() if v.slug in slugs), catalogue=catalogue,
                backbone=backbone, clips=s["clips"], held_out=s["held_out"], frames=s["frames"], size=s["size"],
                batch_size=s["batch_size"], prompts=s["prompts"], mask=s["mask"], overrides=tuple(s["overrides"]),
                sample_steps=s["sample_steps"], swap_clips=s["swap_clips"], agent_words=s["agent_words"],
                lpips_weights=s["lpips_weights"], jobs=1, check=check, figure=False)
    return spec, Data(Path(data["train"]), Path(data["held_out"]), data["train_digest"], data["held_out_digest"],
                      Path(data["judge"]) if data.get("judge") else None, data.get("judge_digest"))


def main(argv=None) -> int:
    parser, catalogue = parser_and_catalogue()
    args = parser.parse_args(argv)
    if args.merge:
        try:
            spec, data = merged(args.merge, out=Path(args.out), catalogue=catalogue, check=args.check)
        except (OSError, ValueError, KeyError) as e:
            parser.error(str(e))
    else:
        spec = spec_of(args, parser, catalogue)
    try:
        claims = C.load(spec.check, spec) if spec.check is not None else []
    except ValueError as e:
        parser.error(str(e))
    if args.merge:
        done = {seed: run_seed(seed, spec, data, compute=False) for seed in spec.seeds}
        say_events([e for _, events in done.values() for e in events])
        results = {seed: r for seed, (r, _) in done.items()}
    else:
        data = prepare(spec)
        results = run_all(spec, data)
    return finish(results, spec, data, claims, argv)


def finish(results: dict, spec: Spec, data: Data, claims: list, argv) -> int:
    """The tables, results.json (with the data's digests and the cache: what --merge reads), the figure and the
    claims report; the exit status."""
    import json

    text = R.write(results, spec, spec.out)
    record = json.loads((spec.out / "results.json").read_text())
    record.update(data=dict(train=str(data.train), held_out=str(data.held_out), train_digest=data.train_digest,
                            held_out_digest=data.held_out_digest, judge=str(data.judge) if data.judge else None,
                            judge_digest=data.judge_digest), cache=str(spec.cache.resolve()))
    (spec.out / "results.json").write_text(json.dumps(record, indent=1))
    print(text, end="")
    if spec.figure and "full" in spec.slugs:
        from bench.figure import transfer_figure

        seed = spec.seeds[0]
        export = export_of(seed, "full", spec, data)
        figure = transfer_figure(export, data.held_out, spec.out / "figure.png", frames=spec.frames, size=spec.size,
                                 seed=seed, mask_kind=spec.mask)
        print(f"figure: {figure} (the full objective, training seed {seed}, step {spec.steps[-1]})")
    if not claims:
        return 0
    verdicts = C.check(results, claims, spec.groups)
    command = "python -m bench.ablations " + " ".join(argv if argv is not None else sys.argv[1:])
    path = spec.out / f"claims-{date.today().isoformat()}-{commit()}.md"
    labels = {slug: v.label for slug, v in spec.catalogue.variants.items()}
    path.write_text(C.report(verdicts, command=command, note=spec.note(), labels=labels))
    for v in verdicts:
        if v["holds"] is None:
            print(f"not run: {v['claim']['name']} ({v['claim']['not_run']})")
        else:
            print(f"{'holds' if v['holds'] else 'FAILS'}: {v['claim']['name']} ({v['group']} seeds: "
                  f"{len(v['held'])} of {len(v['diffs'])})")
    print(f"claims report: {path}")
    return 1 if any(v["holds"] is False for v in verdicts) else 0


if __name__ == "__main__":
    raise SystemExit(main())
