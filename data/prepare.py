"""From raw PH2D or EgoDex episodes to training shards in one resumable job: ingest -> trajectories -> precompute.

    python -m data.prepare ph2d --raw DIR --out DIR [--catalogue FILE] [--trajectories FILE] [key=value ...]
        [--precompute FILE [--precompute-set key=value ...]] [ingest options: --frames 81 --height 480 ...]
    torchrun --nproc-per-node 8 -m data.prepare ph2d ...        # or accelerate launch; launch/slurm/prepare.sbatch

The stages, each the package's own command, each in its own folder under --out:

    OUT/ingest/         data.ingest: episodes -> 15 fps clips, hand motion, grip; an all-ones mask (PH2D) or the
                        projected joint hull (EgoDex); no objects yet (rank 0, --workers processes)
    OUT/trajectories/   data.trajectories: agent masks tracked by SAM2, object trajectories by ICP, the embodiment
                        image from --catalogue or a crop of the tracked agent (clips split across ranks; the
                        settings: --trajectories FILE, default configs/trajectories.yaml, and key=value overrides;
                        PH2D stores no intrinsics: set camera.intrinsics)
    OUT/precomputed/    data.precompute (with --precompute CONFIG, the training config): the frozen VAE, UMT5
                        and CLIP once per clip (shards split across ranks)
    OUT/prepare-report.json   clips in and out of every stage with the reasons, and the provenance of the
                        training shards per embodiment: mask source and coverage, objects, image sources and
                        how many different images (data/provenance.py); printed at the end

Train on OUT/trajectories (or OUT/precomputed). A rerun skips every stage that finished with the same settings
(OUT/prepare-state.json) and resumes the one that was stopped (data.trajectories keeps its finished clips); a
stage that runs again with other settings removes what the stages after it wrote. Under a launcher the ranks
meet between stages (a gloo process group). Exit status: 0 with training shards written; 1 when a stage kept no
clip; 2 bad usage (one line, before any stage runs).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import shutil
import sys
from collections import Counter
from pathlib import Path

import torch

from core import distributed as dist_utils
from core.atomic import write_text
from core.cli import Parser, fail, refusing
from core.config_io import config_hash
from core.outputs import OutputError, check, claim, read_marker
from data.ingest.run import CATALOGUE_HELP, INGEST, SOURCE_HELP, add_episode_arguments
from data import fitness
from data.provenance import survey
from data.shards import list_shards

WRITER = "data.prepare"
STAGES = ("ingest", "trajectories", "precomputed")
STATE, REPORT = "prepare-state.json", "prepare-report.json"
ROOT = Path(__file__).resolve().parents[1]
DEFAULT_TRAJECTORIES = ROOT / "configs" / "trajectories.yaml"
MEET_TIMEOUT = datetime.timedelta(hours=24)  # ranks wait at a stage boundary for the slowest one


def _parser() -> tuple[argparse.ArgumentParser, dict[str, list[argparse.Action]]]:
    parser = Parser(prog="python -m data.prepare", description=__doc__.split("\n\n")[0],
                    epilog="Arguments key=value go to data.trajectories (its settings: python -m data.trajectories "
                           "--help).")
    sub = parser.add_subparsers(dest="source", required=True)
    forwarded = {}
    for source, text in SOURCE_HELP.items():
        p = sub.add_parser(source, help=text, description=f"{text}; the ingest options below go to data.ingest.")
        p.add_argument("--raw", required=True, help="the raw dataset: directory to search for episodes")
        p.add_argument("--out", required=True, help="output directory (ingest/, trajectories/, precomputed/, report)")
        p.add_argument("--catalogue", default=None, metavar="FILE", help=CATALOGUE_HELP)
        p.add_argument("--trajectories", default=str(DEFAULT_TRAJECTORIES), metavar="FILE",
                       help="data.trajectories settings (default configs/trajectories.yaml)")
        p.add_argument("--precompute", default=None, metavar="CONFIG",
                       help="also precompute the frozen models' features with this training config")
        p.add_argument("--precompute-set", action="append", default=[], metavar="KEY=VALUE",
                       help="a dotted override of the precompute config (repeatable)")
        p.add_argument("--precompute-batch-size", type=int, default=4, help="samples per frozen-model call")
        forwarded[source] = add_episode_arguments(p, source)
    return parser, forwarded


def _argv_of(args: argparse.Namespace, actions: list[argparse.Action]) -> list[str]:
    """The options `actions` stand for, as they were given (defaults included: the stage sees what ran)."""
    argv = []
    for action in actions:
        value = getattr(args, action.dest)
        if isinstance(action, argparse._StoreTrueAction):
            argv += [action.option_strings[0]] if value else []
        elif value is not None:
            argv += [action.option_strings[0], str(value)]
    return argv


class Stages:
    """What finished before, with which arguments (OUT/prepare-state.json)."""

    def __init__(self, out: Path, commands: dict[str, list[str]]):
        self.out = out
        self.keys, previous = {}, ""
        for name in STAGES:  # a stage's key: its arguments and every earlier stage's
            if name in commands:
                previous = self.keys[name] = config_hash(dict(argv=commands[name], before=previous))
        path = out / STATE
        self.state = json.loads(path.read_text()) if path.is_file() else {}

    def finished(self, name: str) -> bool:
        marker = read_marker(self.out / name) if (self.out / name).is_dir() else None
        return self.state.get(name) == self.keys[name] and bool(marker) and marker.get("state") == "done"

    def starting(self, name: str) -> None:
        """Rank 0, before a stage runs: the later stages' folders and records go (they read this one's output)."""
        later = STAGES[STAGES.index(name) + 1:]
        for other in later:
            shutil.rmtree(self.out / other, ignore_errors=True)
        self.state = {k: v for k, v in self.state.items() if k not in (name, *later)}
        self._save()

    def ran(self, name: str) -> None:
        self.state[name] = self.keys[name]
        self._save()

    def _save(self) -> None:
        write_text(self.out / STATE, json.dumps(self.state, indent=1) + "\n")


def _run_stage(stages: Stages, name: str, run, *, rank0_only: bool) -> int:
    """Skip a finished stage (every rank decides alike: rank 0 writes the state only between meetings), else run
    it; returns its exit status (0 when skipped)."""
    rank = dist_utils.rank()
    dist_utils.barrier()
    done = stages.finished(name)
    dist_utils.barrier()
    if done:
        if rank == 0:
            print(f"{WRITER}: {name}: finished earlier with these settings, skipped", file=sys.stderr, flush=True)
        return 0
    if rank == 0:
        stages.starting(name)
    dist_utils.barrier()
    status = run() if rank == 0 or not rank0_only else 0
    dist_utils.barrier()
    if rank == 0 and status == 0:
        stages.ran(name)
    return status


def _reasons(items: list[str], top: int = 8) -> dict[str, int]:
    """The most common reasons, numbers replaced by '#' so that one cause counts once."""
    return dict(Counter(re.sub(r"-?\d+(\.\d+)?(e[+-]?\d+)?", "#", item) for item in items).most_common(top))


def build_report(out: Path, shards_dir: Path) -> dict:
    """Clips in and out of every stage (from the stages' own reports) and the training shards' provenance."""
    stages = {}
    manifest = json.loads((out / "ingest" / "manifest.json").read_text())
    c = manifest["counts"]
    stages["ingest"] = {"episodes_in": c["episodes"], "episodes_bad": c["episodes_bad"], "clips_out": c["clips"],
                        "clips_skipped": c["skipped_clips"],
                        "reasons": _reasons([b["problem"] for b in manifest["bad_episodes"]]
                                            + [s.split(": ", 1)[-1] for s in manifest["skipped_clips"]])}
    trajectory = json.loads((out / "trajectories" / "trajectory-report.json").read_text())
    t = trajectory["counts"]
    stages["trajectories"] = {"clips_in": t["clips"], "clips_out": t["kept"], "failed": t["failed"], "bad": t["bad"],
                              "not_processed": t["not_processed"],
                              "reasons": _reasons([e["reason"] for e in trajectory["left_out"]])}
    if shards_dir.name == "precomputed":  # this run's (a folder left by an earlier run with --precompute is not)
        ranks = [json.loads(p.read_text()) for p in sorted((out / "precomputed").glob("precompute-rank-*.json"))]
        stages["precomputed"] = {"clips_in": t["kept"], "clips_out": sum(r["samples"] for r in ranks),
                                 "bad": sum(r["bad"] for r in ranks),
                                 "reasons": _reasons([b["why"] for r in ranks for s in r["shards"] for b in s["bad"]])}
    found = survey(list_shards(str(shards_dir)), max_samples=sys.maxsize)
    return {"stages": stages, "shards": str(shards_dir), "provenance": fitness.report(found)}


def format_report(report: dict) -> str:
    s = report["stages"]
    i, t = s["ingest"], s["trajectories"]
    lines = [f"prepare: {report['shards']}",
             f"  ingest        {i['episodes_in']} episodes ({i['episodes_bad']} bad) -> {i['clips_out']} clips "
             f"({i['clips_skipped']} clips skipped)",
             f"  trajectories  {t['clips_in']} clips -> {t['clips_out']} kept ({t['failed']} failed, {t['bad']} bad, "
             f"{t['not_processed']} not processed)"]
    if "precomputed" in s:
        p = s["precomputed"]
        lines.append(f"  precompute    {p['clips_in']} clips -> {p['clips_out']} ({p['bad']} bad)")
    for name, stage in s.items():
        for reason, n in stage["reasons"].items():
            lines.append(f"    {name}: {n} x {reason}")
    return "\n".join(lines + ["  " + line for line in fitness.report_lines(report["provenance"])])


@refusing()
def main(argv: list[str] | None = None) -> int:
    parser, forwarded = _parser()
    args, rest = parser.parse_known_args(argv)
    usage = f"{parser.prog} {args.source}"
    unknown = [a for a in rest if "=" not in a or a.startswith("-")]
    if unknown:
        return fail(f"{usage}: unrecognised arguments {unknown} (settings of data.trajectories are key=value)")
    if not os.path.isdir(args.raw):
        return fail(f"{usage}: --raw {args.raw!r} is not a directory")
    if not INGEST[args.source][0](args.raw, args.pattern):
        return fail(f"{usage}: no episodes under --raw {args.raw!r} match {args.pattern or 'the default pattern'}")
    if not os.path.isfile(args.trajectories):
        return fail(f"{usage}: --trajectories {args.trajectories!r} does not exist")
    if args.precompute is not None and not os.path.isfile(args.precompute):
        return fail(f"{usage}: --precompute {args.precompute!r} does not exist")
    out = Path(args.out)
    catalogue = [] if args.catalogue is None else ["--catalogue", os.path.abspath(args.catalogue)]
    commands = {
        "ingest": [args.source, "--input", args.raw, "--out", str(out / "ingest"), *catalogue,
                   *_argv_of(args, forwarded[args.source])],
        "trajectories": ["--input", str(out / "ingest"), "--out", str(out / "trajectories"), "--config",
                         args.trajectories, *catalogue, *rest],
    }
    if args.precompute is not None:
        commands["precomputed"] = ["--shards", str(out / "trajectories"), "--out", str(out / "precomputed"),
                                   "--config", args.precompute, "--batch-size", str(args.precompute_batch_size),
                                   *args.precompute_set]
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist_utils.is_distributed():
        import torch.distributed as dist

        dist.init_process_group("gloo", timeout=MEET_TIMEOUT)
    rank = dist_utils.rank()
    try:
        check(out, writer=WRITER, identity=args.source)
    except OutputError as exc:
        return fail(f"{usage}: --out {exc}")
    dist_utils.barrier()
    output = claim(out, writer=WRITER, identity=args.source, resume=True) if rank == 0 else None
    dist_utils.barrier()
    stages = Stages(out, commands)
    from data.ingest.run import main as ingest_main
    from data.precompute import main as precompute_main
    from data.trajectories import main as trajectories_main

    mains = {"ingest": ingest_main, "trajectories": trajectories_main, "precomputed": precompute_main}
    for name, argv in commands.items():
        status = _run_stage(stages, name, lambda: mains[name](argv), rank0_only=name == "ingest")
        if dist_utils.is_distributed():  # every rank stops where one stage failed on any of them
            status = status or int(not dist_utils.all_true(status == 0, torch.device("cpu")))
        if status:
            if rank == 0:
                print(f"{WRITER}: stage {name} ended with exit status {status}; its output is in {out / name}; fix "
                      "what it said and rerun the same command (the finished stages are skipped)", file=sys.stderr)
            return status
    if rank == 0:
        shards_dir = out / ("precomputed" if "precomputed" in commands else "trajectories")
        report = build_report(out, shards_dir)
        write_text(out / REPORT, json.dumps(report, indent=1) + "\n")
        print(format_report(report), file=sys.stderr, flush=True)
        output.done()
        print(f"{WRITER}: train with data.shards={shards_dir}", flush=True)
    dist_utils.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
