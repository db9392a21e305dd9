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
                        PH2D stores no intrinsics: set camera.intrinsics, the K of the clips as stored, i.e. for
                        the frame size after --height)
    OUT/precomputed/    data.precompute (with --precompute CONFIG, the training config): the frozen VAE, UMT5
                        and CLIP once per clip (shards split across ranks)
    OUT/prepare-report.json   clips in and out of every stage with the reasons, the outcome (exit status and the
                        stage that stopped), and the provenance of the training shards per embodiment: mask source
                        and coverage, empty masks, objects, image sources and how many different images
                        (data/provenance.py); written whenever a stage ran, whatever its outcome; printed at the end

Before any stage, in seconds (`preflight`, nothing read but the first episode's first frame): the trajectories'
settings and models, the catalogue, the precompute config, and the intrinsics (PH2D: camera.intrinsics given, 3x3
and plausible for the clip size after --height; EgoDex: the first episode's). A stage that cannot work on any
clip stops at the first ones with the likely cause (data.ingest: EgoDex hands projected off the frame;
data.trajectories: run.give_up_after, e.g. wrists off the frame: the intrinsics).

Train on OUT/trajectories (or OUT/precomputed). A rerun skips every stage that finished with the same settings
(OUT/prepare-state.json) and resumes the one that was stopped (data.trajectories keeps its finished clips); a
stage that runs again with other settings removes what the stages after it wrote. Under a launcher the ranks
meet between stages (a gloo process group). Exit status: 0 with training shards written; 2 bad input, in one line
with nothing written when refused before any stage (an unknown or mistyped setting, missing or implausible
intrinsics, a model, catalogue or config that does not load), or a stage that gave up on its first clips; 1 when
a stage kept no clip or the environment failed; 130 Ctrl-C.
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
from core.cli import INTERRUPTED, Parser, fail, one_line, refusing, status_of
from core.config import Config
from core.config_io import ConfigError, config_hash, load_config
from core.outputs import OutputError, check, claim, read_marker
from data.embodiment_image import CatalogueError, load_catalogue
from data.ingest.egodex import egodex_camera
from data.ingest.episode import EpisodeError
from data.ingest.ph2d import ph2d_clip_size
from data.ingest.run import CATALOGUE_HELP, INGEST, SOURCE_HELP, add_episode_arguments
from data.trajectory.config import TrajectoryConfig, intrinsics_problem, model_dirs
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


def _clip_results(clips: Path) -> list[dict]:
    """data.trajectories' per-clip results so far (OUT/trajectories/clips/*.json): what a stage that stopped did."""
    return [json.loads(p.read_text()) for p in sorted(clips.glob("*.json")) if not p.name.startswith("rank-")]


def build_report(out: Path, shards_dir: Path, outcome: dict | None = None) -> dict:
    """Clips in and out of every stage that ran (from the stages' own reports; a trajectories stage that stopped
    from its clip results), the training shards' provenance when they exist, and the outcome: {status, stage,
    message} of the command (status 0: the shards are written)."""
    from data.trajectory.run import CLIPS  # the pipeline's libraries once a stage ran, not for a refusal

    stages = {}
    if (out / "ingest" / "manifest.json").is_file():
        manifest = json.loads((out / "ingest" / "manifest.json").read_text())
        c = manifest["counts"]
        stages["ingest"] = {"episodes_in": c["episodes"], "episodes_bad": c["episodes_bad"], "clips_out": c["clips"],
                            "clips_skipped": c["skipped_clips"], "empty_masks": c.get("empty_masks", 0),
                            "reasons": _reasons([b["problem"] for b in manifest["bad_episodes"]]
                                                + [s.split(": ", 1)[-1] for s in manifest["skipped_clips"]])}
    t = None
    if (out / "trajectories" / "trajectory-report.json").is_file():
        trajectory = json.loads((out / "trajectories" / "trajectory-report.json").read_text())
        t = trajectory["counts"]
        stages["trajectories"] = {"clips_in": t["clips"], "clips_out": t["kept"], "failed": t["failed"],
                                  "bad": t["bad"], "not_processed": t["not_processed"],
                                  "reasons": _reasons([e["reason"] for e in trajectory["left_out"]])}
    elif (out / "trajectories" / CLIPS).is_dir():  # stopped before its merge
        done = _clip_results(out / "trajectories" / CLIPS)
        stages["trajectories"] = {"clips_processed": len(done), "ok": sum(r["status"] == "ok" for r in done),
                                  "failed": sum(r["status"] != "ok" for r in done), "merged": False,
                                  "reasons": _reasons([r["reasons"][0] for r in done if r["status"] != "ok"])}
    if shards_dir.name == "precomputed" and t is not None and (out / "precomputed").is_dir():
        ranks = [json.loads(p.read_text()) for p in sorted((out / "precomputed").glob("precompute-rank-*.json"))]
        stages["precomputed"] = {"clips_in": t["kept"], "clips_out": sum(r["samples"] for r in ranks),
                                 "bad": sum(r["bad"] for r in ranks),
                                 "reasons": _reasons([b["why"] for r in ranks for s in r["shards"] for b in s["bad"]])}
    report = {"stages": stages, "shards": str(shards_dir), "provenance": None,
              "outcome": outcome or {"status": 0, "stage": None, "message": "training shards written"}}
    if report["outcome"]["status"] == 0:
        report["provenance"] = fitness.report(survey(list_shards(str(shards_dir)), max_samples=sys.maxsize))
    return report


def format_report(report: dict) -> str:
    s, o = report["stages"], report["outcome"]
    lines = [f"prepare: {report['shards']}" + ("" if not o["status"] else
                                                f" (not written: {o['stage']} ended with exit status {o['status']})")]
    if "ingest" in s:
        i = s["ingest"]
        lines.append(f"  ingest        {i['episodes_in']} episodes ({i['episodes_bad']} bad) -> {i['clips_out']} clips "
                     f"({i['clips_skipped']} clips skipped, {i['empty_masks']} with an empty mask)")
    if "trajectories" in s:
        t = s["trajectories"]
        lines.append(f"  trajectories  {t['clips_in']} clips -> {t['clips_out']} kept ({t['failed']} failed, "
                     f"{t['bad']} bad, {t['not_processed']} not processed)" if "clips_in" in t else
                     f"  trajectories  stopped after {t['clips_processed']} clips ({t['ok']} ok, "
                     f"{t['failed']} failed), not merged")
    if "precomputed" in s:
        p = s["precomputed"]
        lines.append(f"  precompute    {p['clips_in']} clips -> {p['clips_out']} ({p['bad']} bad)")
    for name, stage in s.items():
        for reason, n in stage["reasons"].items():
            lines.append(f"    {name}: {n} x {reason}")
    if report["provenance"] is not None:
        lines += ["  " + line for line in fitness.report_lines(report["provenance"])]
    return "\n".join(lines)


def preflight(args, rest: list[str]) -> None:
    """Every setting and input of every stage, checked before ingest in seconds (nothing read but the first
    episode's first frame): the trajectories' settings (unknown keys, types, domains) and its three models, the
    catalogue, the precompute config, and the intrinsics -- PH2D stores none, so camera.intrinsics must be given,
    3x3 and plausible for the clip size after --height; EgoDex's first episode's own. ConfigError, CatalogueError
    or EpisodeError naming what is wrong (one line, exit 2)."""
    cfg = load_config(TrajectoryConfig, ["--config", args.trajectories, *rest])
    model_dirs(cfg)
    if args.catalogue is not None:
        load_catalogue(args.catalogue)
    if args.precompute is not None:
        load_config(Config, ["--config", args.precompute, *args.precompute_set])
    first = os.path.join(args.raw, INGEST[args.source][0](args.raw, args.pattern)[0])
    try:
        if args.source == "ph2d":
            height, width = ph2d_clip_size(first, camera=args.camera, height=args.height)
            K = cfg.camera.intrinsics
            if K is None:
                raise ConfigError(f"camera.intrinsics: not set, and PH2D stores no intrinsics: set the 3x3 K of its "
                                  f"clips as stored, {width}x{height} (after --height {args.height or 'native'}; "
                                  f"{first}), e.g. 'camera.intrinsics=[[fx,0,cx],[0,fy,cy],[0,0,1]]'")
            problem = intrinsics_problem(K, height, width)
        else:
            (height, width), K, where = egodex_camera(first)
            problem = intrinsics_problem(K, height, width, name=f"{first}: {where}", frames="video")
            if cfg.camera.intrinsics is not None:
                print(f"warning: {WRITER}: camera.intrinsics is not used: EgoDex's episodes store their own",
                      file=sys.stderr)
    except EpisodeError as exc:
        raise EpisodeError(f"{first}: {exc}") from None
    if problem:
        raise ConfigError(problem)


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
        preflight(args, rest)
    except OutputError as exc:
        return fail(f"{usage}: --out {exc}")
    except (ConfigError, CatalogueError, EpisodeError) as exc:
        return fail(f"{usage}: {exc}")
    dist_utils.barrier()
    output = claim(out, writer=WRITER, identity=args.source, resume=True) if rank == 0 else None
    dist_utils.barrier()
    stages = Stages(out, commands)
    from data.ingest.run import main as ingest_main
    from data.precompute import main as precompute_main
    from data.trajectories import main as trajectories_main

    mains = {"ingest": ingest_main, "trajectories": trajectories_main, "precomputed": precompute_main}
    shards_dir = out / ("precomputed" if "precomputed" in commands else "trajectories")
    name = None
    try:
        for name, argv in commands.items():
            status = _run_stage(stages, name, lambda: mains[name](argv), rank0_only=name == "ingest")
            if dist_utils.is_distributed():  # every rank stops where one stage failed on any of them
                status = status or int(not dist_utils.all_true(status == 0, torch.device("cpu")))
            if status:
                if rank == 0:
                    _report(out, shards_dir, dict(status=status, stage=name, message="see the stage's error above"))
                    where = f"its output is in {out / name}; " if (out / name).exists() else ""
                    print(f"{WRITER}: stage {name} ended with exit status {status}; {where}fix what it said and rerun "
                          f"the same command (the finished stages are skipped); report: {out / REPORT}",
                          file=sys.stderr)
                return status
    except BaseException as exc:  # the report says where it stopped, whatever stopped it
        if rank == 0:
            status = INTERRUPTED if isinstance(exc, KeyboardInterrupt) else status_of(exc)
            _report(out, shards_dir, dict(status=status, stage=name, message=one_line(exc)))
        raise
    if rank == 0:
        report = _report(out, shards_dir, None)
        print(format_report(report), file=sys.stderr, flush=True)
        output.done()
        print(f"{WRITER}: train with data.shards={shards_dir}", flush=True)
    dist_utils.shutdown()
    return 0


def _report(out: Path, shards_dir: Path, outcome: dict | None) -> dict:
    report = build_report(out, shards_dir, outcome)
    write_text(out / REPORT, json.dumps(report, indent=1) + "\n")
    return report


if __name__ == "__main__":
    sys.exit(main())
