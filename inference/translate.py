"""Translate a shard set of human demonstrations into robot videos, across ranks, resumably.

    python -m inference.translate --export E --shards HUMAN --embodiment-image robot.png --embodiment NAME --out OUT
    torchrun --nproc_per_node 8 -m inference.translate ...          # or: accelerate launch -m inference.translate ...

Every clip of HUMAN (raw shards, local tars, in shard order) is edited by the export's model: its VACE
context (the source with the agent masked out), prompt, hand motion and object trajectories with z_emb of
the target robot's image. Clips are cut with --num-frames/--height/--width/--fps when given (the start
drawn from (--seed, key), as data.precompute does), else taken whole.

- Split: the clips, in shard order, form batches of --batch-size; batch k goes to rank k mod world size.
  Batches are the same for any number of ranks and each clip's noise seed comes from (--seed, its key), so
  the output does not depend on the rank count.
- Resume: each finished clip is written at once as its own one-sample tar, OUT/parts/<shard>/<pos>.tar
  (atomically: temporary name, then rename). A rerun, or a requeued job, with the same export, settings
  and inputs, keeps them and generates only the missing clips (a batch with some clips missing is run
  again whole, so that its clips come out as they would have).
- Output: when every batch is done, rank 0 packs the parts into OUT/<input shard name> (the translated clips
  of that input shard, in order), writes OUT/manifest.json and OUT/report.json, and removes OUT/parts. A
  translated sample carries the source's mask, motion, objects and meta, the generated video, the target
  image as embodiment.png, meta.embodiment = --embodiment, and meta.translation: the export hash, the
  settings, the clip's seed, its source key and shard. The set reads as a raw training set; every clip holds the
  one target image, so data.inspect and training take it with one_embodiment_image allowed (data/fitness.py).
- The out folder follows core.outputs: one that holds anything else (another translation's results: the
  refusal names the options that differ; another command's output, foreign files) is refused; an earlier
  translation there that translated no clip (every one failed) is replaced, so that a corrected command can use
  the same folder.

- Fitness: before the model loads, the set and the clip size are judged by data/fitness.py (the table in
  docs/data.md): clips with all-ones or empty agent masks are refused (the edit would redraw the whole clip, or
  nothing), clips without object trajectories and clips of another size than the export's `trained_clip` are
  warned about, the latter with the expected cost (refused past 4x the trained tokens); whole clips are judged at
  the first clip's size. `--allow-departures NAME,...` goes on anyway.

This module reads, edits and writes the clips (`Translator`) and is the command; the job's bookkeeping (its
identity, the out folder, the per-clip records a rerun resumes from, the split, packing and report) is
inference/job.py.

Report (OUT/report.json, and one line on stdout): clips done, failed (with shard, key and reason: bad
samples are not retried, a failed generation is retried by a rerun), input shards that could not be read
(`damaged_shards`: a tar broken midway gives the clips before the damage), seconds per clip generated.

Exit status (core/cli.py): 0 when every clip was translated, or when the failed share of the input (failed
clips, and each unreadable shard counted as one clip) is within --max-failed-fraction (default 0: none may
fail); 2 for bad input with nothing written (one line naming it), and for a set completed without clips or
shards it could not read; 1 when generations failed (out of memory, say: the finished clips are kept and a
rerun generates the failed ones again) or the environment failed (a disk full or read-only: one line naming
the path). Ctrl-C: one line, 130, the finished clips kept for a rerun.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from checkpoints.export import export_hash, read_export_config
from core.cli import Parser, fail, refusing
from core.config_io import AT_LEAST_1, POSITIVE, SEED, UNIT
from data.clips import clip_from
from data.masks import MASK_KINDS
from data.collate import collate
from data.prompts import AGENT_WORDS
from data import fitness
from data.embodiment_image import BACKGROUND_HELP, DEFAULT_BACKGROUND
from data.provenance import stamp, survey
from data.schema import FEATURES, VIDEO, SampleError, decode_sample, encode_image, encode_sample
from data.shards import list_shards, shard_name
from data.tarindex import ShardIndex, index_shard, is_local, read_sample
from inference.job import (Clip, InputError, Job, check_out, clips_of, gather_timings, job_identity, rank_batches,
                           verdict)
from inference.pipeline import Pipeline, Settings, image_hash, load, read_image
from inference.sampler import SCHEDULERS, clip_seed


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m inference.translate", description=__doc__.split("\n\n")[0])
    p.add_argument("--export", required=True, help="an export directory (python -m checkpoints.export)")
    p.add_argument("--shards", required=True,
                   help="raw human shards: a directory of .tar files, a glob or a brace pattern")
    p.add_argument("--embodiment-image", required=True, help="the target robot's end-effector image (PNG, JPEG)")
    p.add_argument("--image-background", default=DEFAULT_BACKGROUND, help="--embodiment-image: " + BACKGROUND_HELP)
    p.add_argument("--embodiment", required=True, help="the target embodiment's label (meta.embodiment of the output)")
    p.add_argument("--out", required=True, help="output folder (created; a rerun with the same settings resumes)")
    p.add_argument("--batch-size", type=AT_LEAST_1.arg(int), default=1, help="clips per model call")
    p.add_argument("--seed", type=SEED.arg(int), default=0,
                   help="the run's seed; each clip's noise seed is drawn from it and the key")
    p.add_argument("--steps", type=AT_LEAST_1.arg(int), default=None,
                   help="denoising steps (default: the export's, 50)")
    p.add_argument("--guidance-scale", type=float, default=None,
                   help="classifier-free guidance (default: the export's, 5.0)")
    p.add_argument("--negative-prompt", default=None, help="default: the export's (Wan's negative prompt)")
    p.add_argument("--scheduler", choices=SCHEDULERS, default=None, help="default: the export's (unipc)")
    p.add_argument("--shift", type=float, default=None, help="flow shift (default: the export's, 3.0)")
    p.add_argument("--vace-scale", type=float, default=None, help="adapter hint scale (default: the export's, 1.0)")
    p.add_argument("--agent-words", choices=AGENT_WORDS, default=None,
                   help="the backbone reads the prompt as it is (keep) or with its agent words replaced by 'the agent' "
                        "(neutral); default: the export's (docs/evaluation.md, Agent words in the prompt)")
    p.add_argument("--mask", choices=MASK_KINDS, default="tracked",
                   help="the agent mask redrawn: as stored, or a coarse box (data/masks.py; as the export was trained)")
    p.add_argument("--num-frames", type=AT_LEAST_1.arg(int), default=None,
                   help="cut clips to this many frames (default: whole clips)")
    p.add_argument("--height", type=AT_LEAST_1.arg(int), default=None)
    p.add_argument("--width", type=AT_LEAST_1.arg(int), default=None)
    p.add_argument("--fps", type=POSITIVE.arg(float), default=None,
                   help="frame rate of the cut clips (default: each sample's own)")
    p.add_argument("--max-failed-fraction", type=UNIT.arg(float), default=0.0,
                   help="the share of the input that may fail (failed clips; an unreadable shard counts as one) "
                        "with exit status 0 (default 0: a translation with any failure exits non-zero)")
    p.add_argument("--device", default=None, help="default: cuda (this rank's GPU) when present, else cpu")
    p.add_argument("--pretrained", default=None, help="the backbone in place of the one the export records")
    p.add_argument("--image-encoder", default=None, help="the CLIP image encoder in place of the recorded one")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    fitness.allow_argument(p, "translate")
    return p


def _settings(args, config: dict) -> Settings:
    base = Settings(**config["sampler"])
    return base.replace(steps=args.steps, guidance_scale=args.guidance_scale, negative_prompt=args.negative_prompt,
                        scheduler=args.scheduler, shift=args.shift, vace_scale=args.vace_scale,
                        agent_words=args.agent_words)


def _clip_settings(args) -> dict | None:
    sizes = (args.num_frames, args.height, args.width)
    if all(v is None for v in sizes):
        if args.fps is not None:
            raise InputError("--fps: needs --num-frames, --height and --width")
        return None
    if any(v is None for v in sizes):
        raise InputError("--num-frames, --height and --width: give all three or none")
    return dict(num_frames=args.num_frames, height=args.height, width=args.width, fps=args.fps)


def _index(shards: list[str]) -> tuple[list[ShardIndex], list[dict]]:
    """(each shard's index, the shards that could not be read whole: shard, reason, clips read before the damage);
    InputError for a shard translation cannot take, or when no clip can be read at all."""
    indexes, damaged = [], []
    for url in shards:
        if not is_local(url):
            raise InputError(f"--shards: {url} is not a local tar (translation reads shards by position)")
        index = index_shard(url)
        if index.samples:
            first = index.samples[0].members
            if FEATURES in first or VIDEO not in first:
                raise InputError(f"--shards: {url} holds precomputed features ({', '.join(sorted(first))}), not raw "
                                 "clips; translation needs the raw shards (videos to edit)")
        if index.error:
            damaged.append(dict(shard=url, reason=index.error, clips_read=len(index.samples)))
        indexes.append(index)
    if not any(index.samples for index in indexes):
        why = f"; {damaged[0]['shard']}: {damaged[0]['reason']}" if damaged else ""
        raise InputError(f"--shards: no clip to translate in {len(shards)} shard{'s' * (len(shards) != 1)}"
                         f"{' (' + str(len(damaged)) + ' unreadable)' if damaged else ''}{why}")
    for d in damaged:
        print(f"unreadable shard: {d['shard']}: {d['reason']} ({d['clips_read']} clips before the damage are "
              "translated)", file=sys.stderr, flush=True)
    return indexes, damaged


class Translator:
    """Reads a batch's clips, edits them through the pipeline, writes each translated clip as the job's record."""

    def __init__(self, *, pipe: Pipeline, args, job: Job, indexes: list[ShardIndex], settings: Settings,
                 clip: dict | None, image: np.ndarray):
        self.pipe, self.args, self.job, self.shards, self.indexes = pipe, args, job, job.shards, indexes
        self.settings, self.clip, self.image, self.export = settings, clip, image, job.identity["export"]
        self.z_emb = pipe.embodiment_embedding(image)  # once per run: the target is the same for every clip
        self.image_png = encode_image(image)  # its id in every clip's meta (data/provenance.py), not the source's
        self.generated = 0
        self.generate_s = 0.0

    def _read(self, clip: Clip) -> dict:
        sample = clip_from(decode_sample(read_sample(self.indexes[clip.shard], clip.position)), clip=self.clip,
                           seed=self.args.seed, mask_kind=self.args.mask)
        f, h, w = sample["video"].shape[:3]
        self.pipe.check_size(f, h, w)
        return sample

    def _sample(self, clip: Clip, source: dict, frames: np.ndarray, seed: int) -> dict:
        meta = stamp(dict(source["meta"], embodiment=self.args.embodiment), "inference.translate",
                     image_png=self.image_png)
        meta["translation"] = dict(export=self.export, settings=self.settings.to_dict(), seed=seed,
                                   run_seed=self.args.seed, source_key=clip.key,
                                   source_shard=shard_name(self.shards[clip.shard]),
                                   source_embodiment=source["meta"].get("embodiment"), clip=self.clip,
                                   embodiment_image=image_hash(self.image))
        return encode_sample(key=clip.key, video=frames, mask=source["mask"], motion=source["motion"],
                             objects=source["objects"], embodiment_image=self.image, meta=meta)

    def run_batch(self, clips: list[Clip]) -> None:
        """Generate the clips of one batch that are not done (the whole batch if any is missing) and write them."""
        states = [self.job.state(c) for c in clips]
        if "todo" not in states:
            return
        good: list[tuple[Clip, dict, str]] = []
        for c, state in zip(clips, states):
            if state == "bad":
                continue
            try:
                good.append((c, self._read(c), state))
            except (SampleError, ValueError, OSError) as exc:
                self.job.fail(c, "bad_sample", " ".join(str(exc).split()))
        # Clips of one shape are batched together (whole clips may differ in length or size).
        groups: dict[tuple, list] = {}
        for item in good:
            groups.setdefault(item[1]["video"].shape, []).append(item)
        for group in groups.values():
            seeds = [clip_seed(self.args.seed, c.key) for c, _, _ in group]
            t0 = time.perf_counter()
            try:
                frames = self.pipe.generate(collate([s for _, s, _ in group]), seeds=seeds, z_emb=self.z_emb,
                                            settings=self.settings)["frames"]
            except (RuntimeError, ValueError) as exc:  # e.g. out of memory: a rerun tries again
                for c, _, _ in group:
                    self.job.fail(c, "generation", f"{type(exc).__name__}: {' '.join(str(exc).split())}")
                continue
            self.generate_s += time.perf_counter() - t0
            for (c, source, state), clip_frames, seed in zip(group, frames.numpy(), seeds):
                if state == "done":
                    continue
                self.job.write(c, self._sample(c, source, clip_frames, seed))
                self.generated += 1


def _first_shape(indexes: list[ShardIndex]) -> tuple[int, int, int] | None:
    """(frames, height, width) of the set's first clip that decodes: the size whole clips are translated at."""
    for index in indexes:
        for i in range(len(index)):
            try:
                f, h, w = decode_sample(read_sample(index, i))["video"].shape[:3]
            except (SampleError, ValueError, OSError):
                continue
            return f, h, w
    return None


def check_fitness(args, config: dict, shards: list[str], indexes: list[ShardIndex], clip: dict | None) -> None:
    """The set and the clip size judged by data/fitness.py before the model loads: a refusal is an InputError (one
    line), a warning one line on stderr (rank 0). Whole clips are judged at the first clip's size."""
    found = fitness.found(survey(shards, indexes=dict(zip(shards, indexes))), "translate")
    shape = (clip["num_frames"], clip["height"], clip["width"]) if clip is not None else _first_shape(indexes)
    if shape is not None:
        found.update(fitness.clip_size(config.get("trained_clip"), *shape))
    fitness.judge(found, "translate", fitness.parse_allowed(args.allow_departures, "translate")).enforce(
        f"--shards {args.shards}", error=InputError, say=int(os.environ.get("RANK", "0")) == 0)


def prepare(args) -> dict:
    """Every check that needs no model and writes nothing; a UserError (InputError, ...) otherwise."""
    fitness.parse_allowed(args.allow_departures, "translate")  # a name it does not know: refused first
    if args.batch_size < 1:
        raise InputError(f"--batch-size: {args.batch_size} (needs >= 1)")
    if not args.embodiment.strip():
        raise InputError("--embodiment: an empty label")
    try:
        image = read_image(args.embodiment_image, background=args.image_background)
    except (FileNotFoundError, ValueError) as exc:
        raise InputError(f"--embodiment-image {exc}") from None
    try:
        config = read_export_config(args.export)
    except (FileNotFoundError, ValueError) as exc:
        raise InputError(f"--export {exc}") from None
    try:
        shards = list_shards(args.shards)
    except FileNotFoundError as exc:
        raise InputError(f"--shards: {exc}") from None
    clip = _clip_settings(args)
    settings = _settings(args, config)
    job = Job(args.out, shards, job_identity(export=export_hash(args.export), settings=settings, args=args, clip=clip,
                                             image=image, shards=shards))
    status = check_out(Path(args.out), job.identity_hash, job.identity)
    indexes, damaged = _index(shards) if status != "complete" else ([], [])
    if status != "complete":
        check_fitness(args, config, shards, indexes, clip)
    return dict(image=image, indexes=indexes, damaged=damaged, clip=clip, settings=settings, job=job, status=status)


def _device(args) -> torch.device:
    if args.device:
        return torch.device(args.device)
    if torch.cuda.is_available():
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    return torch.device("cpu")


def run(args) -> dict:
    checked = prepare(args)
    job: Job = checked["job"]
    if checked["status"] == "complete":
        return job.complete()
    device = _device(args)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    pipe = load(args.export, device=device, pretrained=args.pretrained, image_encoder=args.image_encoder)
    if checked["clip"] is not None:  # a cut this model cannot take fails every clip: refused before anything is written
        c = checked["clip"]
        try:
            pipe.check_size(c["num_frames"], c["height"], c["width"])
        except ValueError as exc:
            raise InputError(f"--num-frames, --height, --width: {exc}") from None

    from accelerate import PartialState

    state = PartialState(cpu=device.type == "cpu")
    rank, world = state.process_index, state.num_processes
    held = job.claim(rank)
    clips = clips_of(checked["indexes"])
    mine = rank_batches(clips, args.batch_size, rank, world)
    translator = Translator(pipe=pipe, args=args, job=job, indexes=checked["indexes"], settings=checked["settings"],
                            clip=checked["clip"], image=checked["image"])
    t0 = time.perf_counter()
    from tqdm import tqdm

    with tqdm(total=sum(len(b) for b in mine), unit="clip", disable=args.no_progress or rank != 0,
              file=sys.stderr, desc=f"translate (rank 0 of {world})") as bar:
        for batch in mine:
            translator.run_batch(batch)
            bar.update(len(batch))
    timing = dict(generated=translator.generated, generate_s=translator.generate_s, wall_s=time.perf_counter() - t0)
    timings = gather_timings(timing, world)
    if rank != 0:
        return {}
    return job.finish(held, clips, timings, device=device, damaged=checked["damaged"],
                      max_failed_fraction=args.max_failed_fraction)


@refusing(interrupted_say="the clips finished so far are kept; rerun the same command to go on")
def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    report = run(args)
    if not report:  # a rank other than 0: rank 0 reports
        return 0
    spc, damaged = report.get("seconds_per_clip"), report.get("damaged_shards", [])
    print(f"translated {report.get('done')} of {report.get('clips')} clips, {len(report.get('failed', []))} failed"
          + (f", {len(damaged)} shards unreadable" if damaged else "")
          + (f", {spc:.2f} s per clip" if spc else "") + f"; written to {args.out}", flush=True)
    outcome = verdict(report, Path(args.out), args.max_failed_fraction)
    return fail(outcome[1], outcome[0]) if outcome else 0


if __name__ == "__main__":
    raise SystemExit(main())
