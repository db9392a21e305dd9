"""Object 6-D trajectories and agent masks from raw video, merged into the shards (data/trajectory/).

    python -m data.trajectories --input SHARDS --out DIR --config FILE [dotted.key=value ...]
    accelerate launch -m data.trajectories --input SHARDS --out DIR --config FILE     # split across ranks
    python -m data.trajectories --input SHARDS --out DIR --config FILE --merge        # merge only

SHARDS are raw shards (data.ingest or data.synthetic output): a directory, glob or brace pattern.
Each clip goes through detection (Grounding DINO), mask tracking (SAM2), depth (Depth Anything, made
consistent over time and metric from the hand poses), lifting and trimmed ICP; its result lands in
DIR/clips/, so a rerun skips finished clips. Rank 0 then writes DIR/<shard> with objects.npy and
mask.mp4 replaced, and DIR/trajectory-report.json with every clip's statistics and the clips left out.
A rank whose first `run.give_up_after` clips (default 8) all fail stops there, naming the most common reason and
its likely cause (wrists off the frame: the intrinsics); before any clip, `camera.intrinsics` is checked against
the first clip's size when clips need it.
Exit status: 0 when clips were kept, 1 when none were, 2 for bad usage (unknown key, missing input, implausible
intrinsics) and for a rank that gave up.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from data.embodiment_image import CatalogueError, load_catalogue
from data.schema import META
from data.shards import list_shards, shard_name
from data.trajectory.config import TrajectoryConfig
from data.trajectory.pipeline import model_dirs
from data.trajectory.run import (CLIPS, REPORT, GaveUp, check_intrinsics, gave_up, iter_samples, merge, process,
                                 wait_for_ranks, world)
from core.cli import BAD_INPUT, ENVIRONMENT, Parser, fail, refusing
from core.config_io import ConfigError, config_hash, field_help, load_config, to_dict
from core.outputs import OutputError, check, claim, read_marker, wait_for_claim


WRITER = "data.trajectories"
# Rank markers older than this process by more than the launch skew are from an earlier run.
LAUNCH_SKEW_S = 60.0


@refusing()
def main(argv: list[str] | None = None) -> int:
    started = time.time()
    settings = "\n".join(f"  {key}: {text}" for key, text in field_help(TrajectoryConfig).items() if text)
    parser = Parser(prog="python -m data.trajectories", description=__doc__.split("\n\n")[0],
                                     epilog=f"settings (--config FILE, dotted.key=value):\n{settings}",
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--input", required=True, help="raw shards: a directory, glob or brace pattern")
    parser.add_argument("--out", required=True, help="output directory (shards, clips/, trajectory-report.json)")
    parser.add_argument("--merge", action="store_true", help="only merge the finished clips into shards")
    parser.add_argument("--no-merge", action="store_true", help="only process this rank's clips")
    parser.add_argument("--retry-failed", action="store_true", help="process the clips that failed before again")
    parser.add_argument("--catalogue", default=None, metavar="FILE",
                        help="embodiment image catalogue (data/embodiment_image.py): a catalogued embodiment's clips "
                             "store its image; the others a crop around the tracked agent")
    args, rest = parser.parse_known_args(argv)
    try:
        cfg = load_config(TrajectoryConfig, rest)
        shards = list_shards(args.input)
        if not args.merge:
            model_dirs(cfg)  # every model entry resolves (hub ids offline too) before any clip is read
            check_intrinsics(cfg, shards)
        catalogue = None if args.catalogue is None else load_catalogue(args.catalogue)
        for line in catalogue.conversions() if catalogue is not None else []:
            print(line, file=sys.stderr)
        if catalogue is not None and catalogue.required:
            _check_required(catalogue, shards)
    except (ConfigError, FileNotFoundError, CatalogueError) as exc:
        return fail(exc)
    out = Path(args.out)
    inputs = {os.path.realpath(s) for s in shards if "://" not in s and not s.startswith("pipe:")}
    names = [shard_name(s) for s in shards]
    if any(os.path.realpath(out / n) in inputs for n in names):
        return fail(f"--out {args.out!r} would overwrite the input shards")
    if len(set(names)) != len(names):
        return fail("input shards with the same file name cannot be merged into one directory")
    rank, world_size, _ = world()
    # The folder is claimed (core/outputs.py) for these settings and inputs: a rerun with the same ones resumes
    # (finished clips kept), other ones replace what this command wrote there; other files are refused.
    identity = config_hash(dict(config=to_dict(cfg), inputs=names), exclude=("config.run.device",
                                                                             "config.run.merge_timeout_s",
                                                                             "config.run.give_up_after"))
    try:
        marker = read_marker(out) if out.is_dir() else None
        check(out, writer=WRITER, identity=identity)
        if args.merge and (marker is None or marker.get("identity") != identity):
            raise OutputError(f"{out}: holds no clips processed with these settings and inputs; run without --merge")
    except OutputError as exc:
        return fail(f"--out {exc}")
    output = None
    if rank == 0:
        output = claim(out, writer=WRITER, identity=identity, resume=True)
    else:
        wait_for_claim(out, identity=identity, timeout_s=cfg.run.merge_timeout_s)
    if not args.merge:
        try:
            summary = process(cfg, shards, out, rank=rank, world_size=world_size, retry_failed=args.retry_failed)
        except GaveUp as exc:
            return fail(f"{WRITER}: {exc}; the clips' results are in {out / CLIPS}", BAD_INPUT)
        print(f"rank {rank}/{world_size}: {summary['done']} clips processed ({summary['ok']} ok, {summary['failed']} "
              f"failed), {summary['skipped']} already finished, {summary['seconds']:.1f} s", file=sys.stderr)
        if args.no_merge or rank != 0:
            return 0
        missing = wait_for_ranks(out, world_size, cfg.run.merge_timeout_s, since=started - LAUNCH_SKEW_S)
        if missing:
            return fail(f"ranks {missing} did not finish within run.merge_timeout_s; rerun them, then --merge",
                        ENVIRONMENT)
        for said in gave_up(out, world_size):  # another rank stopped: its clips are left out, as not processed
            print(f"warning: {WRITER}: {said}", file=sys.stderr)
    report = merge(cfg, shards, out, catalogue=catalogue)
    if output is not None:
        output.done()
    c = report["counts"]
    print(f"trajectories: kept {c['kept']} of {c['clips']} clips ({c['failed']} failed the stages or quality, "
          f"{c['bad']} bad samples, {c['not_processed']} not processed); report {out / REPORT}", file=sys.stderr)
    return 0 if c["kept"] else 1


def _check_required(catalogue, shards: list[str]) -> None:
    """A required catalogue covers every embodiment of the input (meta.json of each sample); CatalogueError if not."""
    for _, url, raw in iter_samples(shards):
        try:
            embodiment = str(json.loads(bytes(raw[META]).decode("utf-8"))["embodiment"])
        except (KeyError, ValueError, TypeError):
            continue  # a bad sample: reported by the run
        if embodiment not in catalogue.images:
            raise CatalogueError(f"{catalogue.missing(embodiment)}; sample {raw.get('__key__')!r} of {url}")


if __name__ == "__main__":
    sys.exit(main())
