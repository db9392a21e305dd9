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
  removes OUT/parts (`Job.finish`); a job whose manifest is written is complete (`Job.complete`). A job with
  failed generations beyond the share it accepts is not packed: its report is written, its parts stay, and a
  rerun tries those clips again.
- Outcome: the share of the input that failed (`failed_share`: failed clips and unreadable shards, each of those
  counted as one clip) against --max-failed-fraction decides the exit status (`verdict`).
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
from core.cli import BAD_INPUT, ENVIRONMENT, InputError
from core.outputs import Claim, OutputError, check, claim, read_marker
from data.shards import shard_name, write_manifest, write_shard
from data.tarindex import ShardIndex, index_shard, read_sample
from inference.pipeline import Settings, image_hash

WRITER = "inference.translate"
PARTS = "parts"
JOB_RECORD = "job.json"  # under PARTS while the job runs: its identity, for a rerun that differs to name what
REPORT = "report.json"
MANIFEST_FORMAT = "xembody-translation"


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


def _holds_no_clips(out: Path) -> bool:
    """An earlier translation in `out` that translated nothing (every clip failed): nothing of value to keep."""
    return not any(out.glob("*.tar")) and not any((out / PARTS).rglob("*.tar"))


# How each part of a job's identity is set on the command line, for a refusal that names what differs.
_OPTIONS = dict(export="--export", seed="--seed", batch_size="--batch-size", embodiment="--embodiment",
                embodiment_image="--embodiment-image", mask="--mask", shards="--shards",
                **{f"settings.{k}": f"--{k.replace('_', '-')}" for k in ("steps", "guidance_scale", "negative_prompt",
                                                                          "scheduler", "shift", "vace_scale",
                                                                          "agent_words")},
                **{f"clip.{k}": f"--{k.replace('_', '-')}" for k in ("num_frames", "height", "width", "fps")})


def _flat(identity: dict) -> dict:
    """An identity with its settings and clip cut flattened to `settings.steps`, `clip.height`, ..."""
    flat = {}
    for key, value in identity.items():
        if key in ("settings", "clip") and isinstance(value, dict):
            flat.update({f"{key}.{k}": v for k, v in value.items()})
        elif key == "clip" and value is None:
            flat.update({f"clip.{k}": "whole clips" for k in ("num_frames", "height", "width", "fps")})
        else:
            flat[key] = value
    return flat


def _shown(value) -> str:
    text = value if isinstance(value, str) else json.dumps(value)
    return text if len(text) <= 40 else text[:19] + "..."


def identity_changes(old: dict, new: dict) -> list[str]:
    """What differs between two jobs' identities, as the options that set it: `--steps 3 (now 5)`."""
    a, b = _flat(old), _flat(new)
    changes = []
    for key in dict.fromkeys([*b, *a]):  # in this job's order
        if a.get(key) != b.get(key):
            name = _OPTIONS.get(key, key)
            if key == "shards":
                changes.append(f"{name}: other input shards")
            elif key in ("export", "embodiment_image"):
                changes.append(f"{name}: another {'export' if key == 'export' else 'image'} ({_shown(a.get(key))}, "
                               f"now {_shown(b.get(key))})")
            else:
                changes.append(f"{name} {_shown(a.get(key))} (now {_shown(b.get(key))})")
    return changes


def _recorded_identity(out: Path) -> dict | None:
    """The identity of the job whose results `out` holds: its job record, or its manifest once complete."""
    for path, key in ((out / PARTS / JOB_RECORD, "identity"), (out / "manifest.json", "run")):
        try:
            return json.loads(path.read_text())[key]
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return None


def check_out(out: Path, identity: str, settings: dict | None = None) -> str:
    """'new', 'resume', 'complete' or 'replace' for an out folder this translation may use; InputError otherwise
    (nothing written). The folder policy is core.outputs' (foreign files, another writer's output); a translation
    of another identity is refused rather than replaced, since its clips may have cost hours -- unless it
    translated none ('replace': a corrected rerun after a job whose every clip failed). The refusal names the
    settings that differ from `settings` (this job's identity), as the options that set them."""
    try:
        owned = check(out, writer=WRITER, identity=identity)
    except OutputError as exc:
        raise InputError(f"--out {exc}") from None
    if not owned:
        return "new"
    marker = read_marker(out)
    if marker.get("identity") != identity:
        if _holds_no_clips(out):
            return "replace"
        recorded = _recorded_identity(out)
        changes = identity_changes(recorded, settings) if recorded is not None and settings is not None else []
        what = ", ".join(changes) if changes else (f"{marker.get('identity')}, this one is {identity}: another "
                                                   "export, settings, image or inputs")
        raise InputError(f"--out {out}: holds another translation's results, made with other settings ({what}); "
                         "rerun with those to resume it, or choose another folder or remove it")
    # The manifest is written once every output shard is: complete, even if the cleanup after it was cut short.
    manifest = out / "manifest.json"
    if manifest.is_file() and json.loads(manifest.read_text()).get("identity") == identity:
        return "complete"
    return "resume"


def failed_share(report: dict) -> float:
    """The share of the input a translation lost: failed clips and unreadable shards (each counted as one clip)
    over the clips plus those shards."""
    damaged = len(report.get("damaged_shards", []))
    items = report.get("clips", 0) + damaged
    return (len(report.get("failed", [])) + damaged) / items if items else 0.0


def verdict(report: dict, out: Path, max_failed_fraction: float) -> tuple[int, str] | None:
    """(exit status, the one line saying why) of a translation whose report is `report`, or None when it did what
    was asked: every clip translated, or the failed share within `max_failed_fraction`."""
    share = failed_share(report)
    if share <= max_failed_fraction:
        return None
    failed, damaged = report.get("failed", []), report.get("damaged_shards", [])
    lost = []
    if failed:
        kinds = sorted({f.get("kind", "?") for f in failed})
        lost.append(f"{len(failed)} clip{'s' * (len(failed) != 1)} failed ({', '.join(kinds)})")
    if damaged:
        lost.append(f"{len(damaged)} shard{'s' * (len(damaged) != 1)} unreadable")
    first = (f"{failed[0]['shard']}: {failed[0]['key']}: {failed[0]['reason']}" if failed
             else f"{damaged[0]['shard']}: {damaged[0]['reason']}")
    head = (f"translated {report.get('done', 0)} of {report.get('clips', 0)} clips: {' and '.join(lost)}, "
            f"{share:.0%} of the input, more than --max-failed-fraction {max_failed_fraction:g} accepts "
            f"(first: {first})")
    if not report.get("complete", True):
        return ENVIRONMENT, (f"{head}; rerun the same command to generate the failed clips again (the finished "
                             f"ones in {out / PARTS} are kept); report: {out / REPORT}")
    status = BAD_INPUT if damaged or any(f.get("kind") != "generation" for f in failed) else ENVIRONMENT
    return status, f"{head}; {out} holds the rest; report: {out / REPORT}"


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
        if rank == 0:
            write_text(self.out / PARTS / JOB_RECORD, json.dumps(dict(identity=self.identity), sort_keys=True))
        return held

    def complete(self) -> dict:
        """The report of a job found complete (its cleanup finished now if it was cut short); says so on stderr."""
        out = self.out
        if (out / PARTS).exists() or read_marker(out).get("state") != "done":
            self._finish(claim(out, writer=WRITER, identity=self.identity_hash, resume=True, say=lambda _: None))
        report = json.loads((out / REPORT).read_text()) if (out / REPORT).is_file() else {}
        lost = len(report.get("failed", [])), len(report.get("damaged_shards", []))
        print(f"{WRITER}: {out} is complete already ({report.get('done', '?')} of {report.get('clips', '?')} clips"
              + (f", {lost[0]} failed" if lost[0] else "") + (f", {lost[1]} shards unreadable" if lost[1] else "")
              + ")", file=sys.stderr)
        return report

    def finish(self, held: Claim, clips: list[Clip], timings: list[dict], *, device: torch.device,
               damaged: list[dict], max_failed_fraction: float) -> dict:
        """Rank 0, once every rank is done: the report (clips done, failed, unreadable input shards, seconds per clip
        generated over the ranks' `timings`) written to OUT/report.json; then the parts packed, the manifest written
        and the parts removed -- unless generations failed beyond `max_failed_fraction`, when the parts stay for a
        rerun to try again (report["complete"] False). Returns the report."""
        failed = self._failures(clips)
        generated = sum(t["generated"] for t in timings)
        report = dict(done=sum(self.part(c).is_file() for c in clips), failed=failed, damaged_shards=damaged,
                      clips=len(clips), generated_this_call=generated,
                      seconds_per_clip=(sum(t["generate_s"] for t in timings) / generated) if generated else None,
                      wall_s=max(t["wall_s"] for t in timings), world_size=len(timings), device=str(device),
                      identity=self.identity_hash, export=self.identity["export"], settings=self.identity["settings"])
        retry = any(f["kind"] == "generation" for f in failed)
        report["complete"] = not (retry and failed_share(report) > max_failed_fraction)
        if not report["complete"]:
            write_text(self.out / REPORT, json.dumps(report, indent=1, default=str))
            return report
        report["done"] = self._pack(clips, failed, damaged)
        write_text(self.out / REPORT, json.dumps(report, indent=1, default=str))
        self._finish(held)
        return report

    def _failures(self, clips: list[Clip]) -> list[dict]:
        """The failure records of the clips not done, in shard order."""
        return [json.loads(self.part(c, ".failed.json").read_text()) for c in clips
                if not self.part(c).is_file() and self.part(c, ".failed.json").is_file()]

    def _pack(self, clips: list[Clip], failed: list[dict], damaged: list[dict]) -> int:
        """The parts -> OUT/<input shard name> tars in order, the manifest; returns the clips packed."""
        out, shards = self.out, self.shards
        counts: dict[str, int] = {}
        for s, url in enumerate(shards):
            done = [c for c in clips if c.shard == s and self.part(c).is_file()]
            if not done:
                continue
            name = shard_name(url)
            with write_shard(out / name) as writer:
                for c in done:
                    raw = read_sample(index_shard(str(self.part(c))), 0)
                    writer.write({k: v for k, v in raw.items() if k != "__url__"})
            counts[name] = len(done)
        manifest = dict(format=MANIFEST_FORMAT, identity=self.identity_hash, clips=sum(counts.values()), shards=counts,
                        failed=len(failed), damaged_shards=[d["shard"] for d in damaged], run=self.identity)
        write_manifest(out, manifest)
        return sum(counts.values())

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
