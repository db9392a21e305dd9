"""The ingest run: every episode of an input directory -> shards and manifest.json, and the command line.

Episodes are read in sorted order, in `--workers` processes when more than one (the output does not
depend on the number); their samples go through data.shards.ShardSetWriter into shards of about
`--shard-size-mb` MiB.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import multiprocessing
import os
import sys
from collections.abc import Iterator

import cv2

import data.ingest
from core.cli import Parser, fail, refusing
from core.config_io import config_hash
from core.outputs import OutputError, check, claim
from data.ingest.egodex import EGODEX_DEFAULT_HEIGHT, find_egodex, ingest_egodex_episode
from data.ingest.episode import (GRIP_CLOSED_M, GRIP_OPEN_M, HANDS, MASK_MARGIN_M, EpisodeError, EpisodeResult,
                                 Options)
from data.embodiment_image import SOURCES, CatalogueError, load_catalogue
from data.ingest.ph2d import find_ph2d, ingest_ph2d_episode, ph2d_embodiment
from data.provenance import EMPTY_MASK_COVERAGE
from data.schema import META
from data.shards import ShardSetWriter, write_manifest

MIB = 1024 * 1024
GIVE_UP_AFTER = 8  # EgoDex: clips with empty masks in a row, from the first, before ingest stops
INGEST = {"ph2d": (find_ph2d, ingest_ph2d_episode), "egodex": (find_egodex, ingest_egodex_episode)}
EMBODIMENT_OF = {"ph2d": ph2d_embodiment, "egodex": lambda root, rel: "human"}  # before reading the episode


def _work(job: tuple[str, str, Options]) -> EpisodeResult:
    """Worker entry: never raises, a bad episode comes back with `problem` set."""
    root, rel, opts = job
    try:
        return INGEST[opts.source][1](root, rel, opts)
    except EpisodeError as exc:
        return EpisodeResult(file=rel, problem=str(exc))
    except Exception as exc:  # noqa: BLE001 - a broken file may raise anything from h5py/cv2; keep going
        return EpisodeResult(file=rel, problem=f"{type(exc).__name__}: {exc}")


@contextlib.contextmanager
def _results(jobs: list[tuple[str, str, Options]], workers: int) -> Iterator[Iterator[EpisodeResult]]:
    """The jobs' results in job order (the shards do not depend on the worker count)."""
    if workers <= 1:
        yield map(_work, jobs)
        return
    # spawn, not fork: a forked child of a process with running threads (torch, OpenCV, a test runner)
    # can inherit a held lock and hang (seen once in CI).
    pool = multiprocessing.get_context("spawn").Pool(workers, initializer=cv2.setNumThreads, initargs=(1,))
    try:
        yield pool.imap(_work, jobs)
    finally:
        pool.terminate()


class _Tally:
    """The manifest's counts, summed over the episode results in order; warns about what is skipped."""

    def __init__(self, episodes: int, *, input_dir: str, log):
        self.input_dir, self.log = input_dir, log
        self.counts = {"per_task": {}, "per_embodiment": {}, "per_pair": {}}
        self.totals = dict(clips=0, episodes=episodes, episodes_ok=0, episodes_bad=0, episodes_without_clips=0,
                           source_frames=0, dropped_frames=0, dropped_source_frames=0)
        self.bad, self.skipped, self.missing, self.derived = [], [], {}, {}
        self.embodiment_images = dict.fromkeys(SOURCES, 0)
        self.empty_masks = 0  # clips whose agent mask shows no agent (data/fitness.py empty_mask)

    def add(self, result: EpisodeResult) -> None:
        totals = self.totals
        if result.problem is not None:
            print(f"warning: skipping {os.path.join(self.input_dir, result.file)}: {result.problem}", file=self.log)
            self.bad.append({"file": result.file, "problem": result.problem})
            totals["episodes_bad"] += 1
            return
        totals["episodes_ok"] += 1
        totals["source_frames"] += result.num_source_frames
        totals["dropped_frames"] += result.dropped_frames
        totals["dropped_source_frames"] += result.dropped_source_frames
        for problem in result.skipped_clips:
            print(f"warning: skipping clip {problem}", file=self.log)
            self.skipped.append(problem)
        num = len(result.samples)
        if not num:
            totals["episodes_without_clips"] += 1
        totals["clips"] += num
        for group, name in (("per_task", result.task), ("per_embodiment", result.embodiment),
                            ("per_pair", f"{result.task}/{result.embodiment}")):
            if num:
                self.counts[group][name] = self.counts[group].get(name, 0) + num
        for name in result.missing:
            self.missing[name] = self.missing.get(name, 0) + num
        for name in result.derived:
            self.derived[name] = self.derived.get(name, 0) + num
        for kind, num_kind in result.embodiment_images.items():
            self.embodiment_images[kind] += num_kind
        self.empty_masks += sum(json.loads(sample[META]).get("mask_coverage", 1.0) < EMPTY_MASK_COVERAGE
                                for sample in result.samples)


class GaveUp(Exception):
    """The first clips all came out unusable (give_up_after): the message names the likely cause."""


def ingest(*, opts: Options, input_dir: str, out: str, shard_size_mb: float = 1024.0, pattern: str | None = None,
           limit: int | None = None, workers: int = 1, log=None, give_up_after: int = 0) -> dict:
    """Ingest every episode under input_dir into shards in out (claimed first, core/outputs.py: a folder holding
    other files is refused, an earlier ingest's output there is replaced); returns (and writes) the manifest.
    GaveUp when the first `give_up_after` clips (> 0) all have an empty agent mask: the hands project outside
    the frame, so every clip would."""
    files = INGEST[opts.source][0](input_dir, pattern)
    if limit is not None:
        files = files[:limit]
    args = {**dataclasses.asdict(opts), "input": input_dir, "shard_size_mb": shard_size_mb, "pattern": pattern,
            "limit": limit}
    output = claim(out, writer="data.ingest", identity=config_hash(args))
    tally = _Tally(len(files), input_dir=input_dir, log=log if log is not None else sys.stderr)
    jobs = [(input_dir, rel, opts) for rel in files]
    with ShardSetWriter(out, max_bytes=shard_size_mb * MIB) as shards, _results(jobs, workers) as results:
        for result in results:
            tally.add(result)
            for sample in result.samples:
                shards.write(sample)
            clips = tally.totals["clips"]
            if give_up_after and clips >= give_up_after and tally.empty_masks == clips:
                raise GaveUp(f"the first {clips} clips all have an empty agent mask (the projected hand joints fall "
                             "outside the frame): the episodes' intrinsics (camera/intrinsic, else EgoDex's default) "
                             f"or --camera-convention are likely wrong; stopped (--give-up-after {give_up_after}; "
                             "0 ingests every episode)")
    manifest = {
        "source": opts.source,
        "counts": {**tally.totals, "shards": len(shards.names), "skipped_clips": len(tally.skipped),
                   "empty_masks": tally.empty_masks, **tally.counts},
        "shards": shards.names,
        "fps": opts.fps,
        "frames_per_clip": opts.frames,
        "hands": list(HANDS),
        "missing": tally.missing,
        "derived": tally.derived,
        "embodiment_images": tally.embodiment_images,
        "bad_episodes": tally.bad,
        "skipped_clips": tally.skipped,
        "args": args,
    }
    write_manifest(out, manifest)
    output.done()
    return manifest


def summary(manifest: dict, out: str) -> str:
    c = manifest["counts"]
    lines = [f"ingest {manifest['source']}: wrote {c['clips']} clips from {c['episodes_ok']} of {c['episodes']} "
             f"episodes in {c['shards']} shards to {out} ({c['episodes_bad']} bad episodes skipped, "
             f"{c['skipped_clips']} clips skipped, {c['episodes_without_clips']} episodes too short for a clip)",
             f"  dropped {c['dropped_frames']} resampled frames ({c['dropped_source_frames']} source frames) "
             f"in tails shorter than a {manifest['frames_per_clip']}-frame clip at {manifest['fps']:g} fps"]
    what = {"objects": "empty [F, 0, 9]", "mask": "all ones", "intrinsics": "null", "prompt": "task name used",
            "embodiment": "'unknown'"}
    if manifest["missing"]:
        lines.append("  missing from the source: " + ", ".join(
            f"{name} ({what.get(name, 'absent')}, {num} clips)" for name, num in sorted(manifest["missing"].items())))
    if manifest["derived"]:
        lines.append("  derived: " + ", ".join(f"{name} ({num} clips)" for name, num in sorted(
            manifest["derived"].items())) + "; see meta.json 'derived' for how")
    if c.get("empty_masks"):
        lines.append(f"  warning: {c['empty_masks']} of {c['clips']} clips have an empty agent mask (coverage < "
                     f"{EMPTY_MASK_COVERAGE:.1%}: the hands project outside the frame); training refuses them "
                     "(data/fitness.py empty_mask): check the intrinsics and --camera-convention")
    images = manifest["embodiment_images"]
    if images["first_frame"]:
        lines.append(f"  warning: embodiment image: the clip's first frame (the scene, not the agent) in "
                     f"{images['first_frame']} clips (catalogue {images['catalogue']}, agent crop "
                     f"{images['agent_crop']}); give a --catalogue with these embodiments")
    return "\n".join(lines)


def add_episode_arguments(p: argparse.ArgumentParser, source: str) -> list[argparse.Action]:
    """The options of how `source`'s episodes become clips (every ingest option but --input, --out and --catalogue);
    returns their actions, so that data.prepare can pass them on."""
    actions = [
        p.add_argument("--frames", type=int, default=81, help="frames per clip (default 81)"),
        p.add_argument("--stride", type=int, default=2, help="keep every stride-th 30 Hz frame (default 2: 15 fps)"),
        p.add_argument("--height", type=int, default=None,
                       help="downscale frames to this height, width by aspect, both even (default: "
                            + ("native" if source == "ph2d" else f"{EGODEX_DEFAULT_HEIGHT}") + "; never upscales)"),
        p.add_argument("--image-size", type=int, default=224, help="side of the square embodiment image (default 224)"),
        p.add_argument("--shard-size-mb", type=float, default=1024.0, help="target shard size in MiB (default 1024)"),
        p.add_argument("--grip-open-m", type=float, default=GRIP_OPEN_M,
                       help=f"thumb-index distance read as fully open, grip 0 (default {GRIP_OPEN_M})"),
        p.add_argument("--grip-closed-m", type=float, default=GRIP_CLOSED_M,
                       help=f"thumb-index distance read as closed, grip 1 (default {GRIP_CLOSED_M})"),
        p.add_argument("--pattern", default=None, help="glob under --input (default "
                       + ("'**/processed_episode_*.hdf5'" if source == "ph2d" else "'**/*.hdf5'") + ")"),
        p.add_argument("--limit", type=int, default=None, help="ingest only the first N episodes (sorted)"),
        p.add_argument("--workers", type=int, default=1,
                       help="episode-parallel processes (the output does not depend on it)"),
    ]
    if source == "ph2d":
        actions += [
            p.add_argument("--camera", choices=("left", "right"), default="left", help="which eye (default left)"),
            p.add_argument("--vector", choices=("action", "observation.state"), default="action",
                           help="128-d vector for the motion (default action: for human episodes the state is the "
                                "action shifted by one frame, for robots it holds joint positions, not wrist poses)")]
    else:
        actions += [
            p.add_argument("--mask", choices=("project", "ones"), default="project",
                           help="agent mask: projected joint hull (default) or all ones"),
            p.add_argument("--mask-margin-m", type=float, default=MASK_MARGIN_M,
                           help=f"dilation of the joint hull in metres at the hand's depth (default {MASK_MARGIN_M})"),
            p.add_argument("--mask-forearm", action="store_true", help="include the forearm joint in the hull"),
            p.add_argument("--camera-convention", choices=("auto", "opencv", "arkit"), default="auto",
                           help="axes of transforms/camera: auto (hands must be in front), opencv (z forward, "
                                "y down) or arkit (z back, y up)"),
            p.add_argument("--length-tolerance", type=int, default=0,
                           help="allowed difference between video and transform frame counts (default 0)"),
            p.add_argument("--give-up-after", type=int, default=GIVE_UP_AFTER,
                           help=f"stop when the first this many clips all have an empty agent mask (the hands "
                                f"project outside the frame: the intrinsics; default {GIVE_UP_AFTER}, 0 = never)")]
    return actions


SOURCE_HELP = {"ph2d": "PH2D: <task-dir>/processed_episode_<n>.hdf5",
               "egodex": "EgoDex: <task>/<k>.hdf5 next to <k>.mp4"}
CATALOGUE_HELP = ("embodiment image catalogue (YAML: embodiment -> image files with provenance; "
                  "data/embodiment_image.py): every clip of a catalogued embodiment stores its image")


def _parser() -> argparse.ArgumentParser:
    parser = Parser(prog="python -m data.ingest", description=data.ingest.__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="source", required=True)
    for source, text in SOURCE_HELP.items():
        p = sub.add_parser(source, help=text, description=text)
        p.add_argument("--input", required=True, help="directory to search for episodes")
        p.add_argument("--out", required=True, help="output directory for shard-%%06d.tar and manifest.json")
        p.add_argument("--catalogue", default=None, metavar="FILE", help=CATALOGUE_HELP)
        add_episode_arguments(p, source)
    return parser


@refusing()
def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)

    def usage(message: str) -> int:
        return fail(f"{parser.prog} {args.source}: {message}")

    if not os.path.isdir(args.input):
        return usage(f"input directory {args.input!r} does not exist")
    if args.frames < 1 or args.stride < 1 or args.image_size < 1 or args.shard_size_mb <= 0:
        return usage("--frames, --stride, --image-size and --shard-size-mb must be positive")
    if args.height is not None and (args.height < 2 or args.height % 2):
        return usage(f"--height must be even and at least 2, got {args.height}")
    if not args.grip_open_m > args.grip_closed_m >= 0:
        return usage("need --grip-open-m > --grip-closed-m >= 0")
    if args.workers < 1:
        return usage("--workers must be at least 1")
    if getattr(args, "give_up_after", 0) < 0:
        return usage("--give-up-after must be 0 (never) or more")
    find = INGEST[args.source][0]
    if not find(args.input, args.pattern):
        return usage(f"no episodes under {args.input!r} match {args.pattern or 'the default pattern'}")
    if args.catalogue is not None:
        try:
            catalogue = load_catalogue(args.catalogue)
        except CatalogueError as exc:
            return usage(str(exc))
        for line in catalogue.conversions():
            print(line, file=sys.stderr)
        if catalogue.required:
            files = find(args.input, args.pattern)[:args.limit]
            lacking = {}
            for rel in files:
                name = EMBODIMENT_OF[args.source](args.input, rel)
                if name is not None and name not in catalogue.images:
                    lacking.setdefault(name, rel)
            if lacking:
                name, rel = next(iter(sorted(lacking.items())))
                return usage(f"{catalogue.missing(name)}; episode {os.path.join(args.input, rel)}")
    try:
        check(args.out, writer="data.ingest")
    except OutputError as exc:
        return usage(f"--out {exc}")
    extra = ({"camera": args.camera, "vector": args.vector} if args.source == "ph2d" else
             {"mask": args.mask, "mask_margin_m": args.mask_margin_m, "mask_forearm": args.mask_forearm,
              "camera_convention": args.camera_convention, "length_tolerance": args.length_tolerance})
    opts = Options(source=args.source, frames=args.frames, stride=args.stride, height=args.height,
                   image_size=args.image_size, grip_open_m=args.grip_open_m, grip_closed_m=args.grip_closed_m,
                   catalogue=None if args.catalogue is None else os.path.abspath(args.catalogue), **extra)
    try:
        manifest = ingest(opts=opts, input_dir=args.input, out=args.out, shard_size_mb=args.shard_size_mb,
                          pattern=args.pattern, limit=args.limit, workers=args.workers,
                          give_up_after=getattr(args, "give_up_after", 0))
    except GaveUp as exc:
        return usage(str(exc))
    print(summary(manifest, args.out), file=sys.stderr)
    return 0 if manifest["counts"]["clips"] else 1
