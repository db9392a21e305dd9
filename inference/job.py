"""The bookkeeping of a translation job (inference.translate): resumable, split across ranks.

- Identity: what makes two calls the same job, the export's hash, the settings, the seed, the batch size, the
  target (label and image hash), the clip cut and the input shards (`job_identity`, hashed by `identity_hash`).
- The out folder follows core.outputs (`check_out`, `Job.claim`): one that holds anything else (another
  translation's results, another command's output, foreign files) is refused, one written by this job is resumed.
- Split: the clips, in shard order, form batches of --batch-size; batch k goes to rank k mod world size
  (`rank_batches`).
- Records: each finished clip is its own one-sample tar, OUT/parts/<shard>/<pos>.tar (written atomically: a
  temporary name, then rename), a failed one OUT/parts/<shard>/<pos>.failed.json (`Job.state`, `Job.fail`,
  `Job.write`). A rerun keeps the finished clips and bad samples, and tries the failed generations again.
- Packing: rank 0 packs the parts into OUT/<input shard name>, writes OUT/manifest.json and OUT/report.json, and
  removes OUT/parts (`Job.finish`); a job whose manifest is written is complete (`Job.complete`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from core import distributed as D
from core.atomic import write_text
from core.outputs import Claim, OutputError, check, claim, read_marker
from data.shards import shard_name, write_manifest, write_shard
from data.tarindex import ShardIndex, index_shard, read_sample
from inference.pipeline import Settings, image_hash

WRITER = "inference.translate"
PARTS = "parts"
REPORT = "report.json"
MANIFEST_FORMAT = "xembody-translation"


class InputError(ValueError):
    """Bad input to the command: reported as one line, exit status 2."""


@dataclass(frozen=True)
class Clip:
    shard: int  # index into the shard list
    position: int  # sample position in that shard
    key: str


def clips_of(indexes: list[ShardIndex]) -> list[Clip]:
    """Every clip of the shards, in shard order."""
    return [Clip(s, i, e.key) for s, index in enumerate(indexes) for i, e in enumerate(index.samples)]


def rank_batches(clips: list[Clip], batch_size: int, rank: int, world: int) -> list[list[Clip]]:
    """This rank's batches: batch k of --batch-size clips goes to rank k mod world size, so the batches are the
    same for any number of ranks."""
    batches = [clips[i:i + batch_size] for i in range(0, len(clips), batch_size)]
    return batches[rank::world]


def job_identity(*, export: str, settings: Settings, args, clip: dict | None, image: np.ndarray,
                 shards: list[str]) -> dict:
    return dict(export=export, settings=settings.to_dict(), seed=args.seed, batch_size=args.batch_size,
                embodiment=args.embodiment, embodiment_image=image_hash(image), clip=clip, mask=args.mask,
                shards=[os.path.abspath(s) for s in shards])


def identity_hash(identity: dict) -> str:
    return "sha256:" + hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()


def check_out(out: Path, identity: str) -> str:
    """'new', 'resume' or 'complete' for an out folder this translation may use; InputError otherwise (nothing written).
    The folder policy is core.outputs' (foreign files, another writer's output); a translation of another identity
    is refused rather than replaced, since its clips may have cost hours."""
    try:
        owned = check(out, writer=WRITER, identity=identity)
    except OutputError as exc:
        raise InputError(f"--out {exc}") from None
    if not owned:
        return "new"
    marker = read_marker(out)
    if marker.get("identity") != identity:
        raise InputError(f"--out {out}: holds another translation's results ({marker.get('identity')}, this one is "
                         f"{identity}: another export, settings, image or inputs); choose another folder or remove it")
    # The manifest is written once every output shard is: complete, even if the cleanup after it was cut short.
    manifest = out / "manifest.json"
    if manifest.is_file() and json.loads(manifest.read_text()).get("identity") == identity:
        return "complete"
    return "resume"


class Job:
    """A translation's records in its out folder: `shards` (the input shard list) and `identity` (`job_identity`)."""

    def __init__(self, out: str | Path, shards: list[str], identity: dict):
        self.out, self.shards, self.identity = Path(out), shards, identity
        self.identity_hash = identity_hash(identity)

    def part(self, clip: Clip, suffix: str = ".tar") -> Path:
        stem = shard_name(self.shards[clip.shard]).removesuffix(".tar")
        return self.out / PARTS / stem / f"{clip.position:06d}{suffix}"

    def state(self, clip: Clip) -> str:
        """'done', 'bad' (a bad sample: not retried) or 'todo'."""
        if self.part(clip).is_file():
            return "done"
        failed = self.part(clip, ".failed.json")
        if failed.is_file() and json.loads(failed.read_text()).get("kind") == "bad_sample":
            return "bad"
        return "todo"

    def fail(self, clip: Clip, kind: str, reason: str) -> None:
        record = dict(shard=self.shards[clip.shard], key=clip.key, position=clip.position, kind=kind, reason=reason)
        write_text(self.part(clip, ".failed.json"), json.dumps(record, sort_keys=True))
        print(f"failed: {self.shards[clip.shard]}: {clip.key}: {reason}", file=sys.stderr, flush=True)

    def write(self, clip: Clip, sample: dict) -> None:
        """A finished clip's translated sample, as its part; its failure record, if any, removed."""
        with write_shard(self.part(clip)) as writer:
            writer.write(sample)
        self.part(clip, ".failed.json").unlink(missing_ok=True)

    def claim(self, rank: int) -> Claim | None:
        """Rank 0 claims the out folder (resuming this job's parts); a refusal reaches every rank as InputError.
        A collective when distributed: every rank calls it."""
        error, held = None, None
        if rank == 0:
            try:
                held = claim(self.out, writer=WRITER, identity=self.identity_hash, resume=True)
            except OutputError as exc:
                error = str(exc)
        if D.is_distributed():
            box = [error]
            torch.distributed.broadcast_object_list(box, src=0)
            error = box[0]
        if error:
            raise InputError(f"--out {error}")
        return held

    def complete(self) -> dict:
        """The report of a job found complete (its cleanup finished now if it was cut short); says so on stderr."""
        out = self.out
        if (out / PARTS).exists() or read_marker(out).get("state") != "done":
            self._finish(claim(out, writer=WRITER, identity=self.identity_hash, resume=True, say=lambda _: None))
        report = json.loads((out / REPORT).read_text()) if (out / REPORT).is_file() else {}
        print(f"{WRITER}: {out} is complete already ({report.get('done', '?')} clips)", file=sys.stderr)
        return report

    def finish(self, held: Claim, clips: list[Clip], timings: list[dict], *, device: torch.device) -> dict:
        """Rank 0, once every rank is done: the parts packed, the manifest and OUT/report.json written (clips done,
        failed, seconds per clip generated over the ranks' `timings`), the parts removed; returns the report."""
        packed = self._pack(clips)
        generated = sum(t["generated"] for t in timings)
        report = dict(done=packed["done"], failed=packed["failed"], clips=len(clips), generated_this_call=generated,
                      seconds_per_clip=(sum(t["generate_s"] for t in timings) / generated) if generated else None,
                      wall_s=max(t["wall_s"] for t in timings), world_size=len(timings), device=str(device),
                      identity=self.identity_hash, export=self.identity["export"], settings=self.identity["settings"])
        write_text(self.out / REPORT, json.dumps(report, indent=1, default=str))
        self._finish(held)
        return report

    def _pack(self, clips: list[Clip]) -> dict:
        """The parts -> OUT/<input shard name> tars in order, the manifest; returns what the report needs."""
        out, shards = self.out, self.shards
        counts: dict[str, int] = {}
        failed = []
        for s, url in enumerate(shards):
            mine = [c for c in clips if c.shard == s]
            done = [c for c in mine if self.part(c).is_file()]
            for c in mine:
                path = self.part(c, ".failed.json")
                if not self.part(c).is_file() and path.is_file():
                    failed.append(json.loads(path.read_text()))
            if not done:
                continue
            name = shard_name(url)
            with write_shard(out / name) as writer:
                for c in done:
                    raw = read_sample(index_shard(str(self.part(c))), 0)
                    writer.write({k: v for k, v in raw.items() if k != "__url__"})
            counts[name] = len(done)
        manifest = dict(format=MANIFEST_FORMAT, identity=self.identity_hash, clips=sum(counts.values()), shards=counts,
                        failed=len(failed), run=self.identity)
        write_manifest(out, manifest)
        return dict(done=sum(counts.values()), failed=failed)

    def _finish(self, held: Claim) -> None:
        """After the manifest: remove the parts, mark the folder finished (core.outputs)."""
        shutil.rmtree(self.out / PARTS, ignore_errors=True)
        held.done()


def gather_timings(timing: dict, world: int) -> list[dict]:
    """Every rank's timing, on every rank; the last collective of the job (the process group is closed after it)."""
    if not D.is_distributed():
        return [timing]
    timings = [None] * world
    torch.distributed.all_gather_object(timings, timing)  # every rank is done: no collective after this one
    torch.distributed.destroy_process_group()
    return timings
