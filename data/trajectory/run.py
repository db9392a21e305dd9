"""The run: clips split across ranks, one resumable result per clip, then the merge into shards.

Work unit: one shard sample (a clip of an ingested episode), numbered in shard order; rank r of
world w takes the samples i with i % w == r (RANK / WORLD_SIZE as `accelerate launch` and torchrun
set them; LOCAL_RANK picks the GPU). Each clip's result goes to OUT/clips/<quoted key>.json (status,
reasons, statistics) and, when kept, .npz (objects float32 [F, 1, 9], the packed agent mask), each
written atomically (core.atomic), the .json last: a clip whose .json exists is finished and a
rerun skips it (`--retry-failed` redoes the failed ones). No process group is needed: rank 0, once
done, waits for every rank's marker (OUT/clips/rank-RRR-of-WWW.json) and merges.

The merge writes OUT/<input shard name> for every input shard, holding the kept clips with
objects.npy and mask.mp4 replaced, embodiment.png re-derived (every other member byte for byte as it was;
meta.json gains a `trajectory` summary), and OUT/trajectory-report.json: counts, clips kept per episode, every
clip's status and statistics, and the clips left out with the reason (failed quality, failed stage, bad sample,
not processed).

The embodiment image (data/embodiment_image.py): the catalogue's image for a catalogued embodiment (`--catalogue`;
one stored by data.ingest from a catalogue is kept), else a crop of the tracked agents' bbox in the frame where
they are largest (`stats.agent_box`), else the input's image as it was (counted and warned when that is a first
frame).
"""

from __future__ import annotations

import io
import json
import os
import sys
import time
import traceback
from collections import Counter
from pathlib import Path
from urllib.parse import quote

import numpy as np
import torch

from data.embodiment_image import KEPT, SOURCES, Catalogue, box_crop, catalogue_note
from data.provenance import stamp
from data.schema import (EMBODIMENT, KEY, MASK, META, OBJECTS, SampleError, decode_image, decode_sample, encode_array,
                         encode_image, encode_mask)
from data.shards import shard_name, write_shard
from data.tarindex import index_shard, is_local, iter_raw_samples, read_sample
from data.trajectory.config import TrajectoryConfig, intrinsics_problem
from data.trajectory.pipeline import ClipResult, load_models, process_clip
from core.atomic import write_bytes
from core.config_io import ConfigError, to_dict

CLIPS = "clips"
REPORT = "trajectory-report.json"


def world() -> tuple[int, int, int]:
    """(rank, world size, local rank) from the launcher's environment; (0, 1, 0) without one."""
    env = os.environ
    return int(env.get("RANK", 0)), int(env.get("WORLD_SIZE", 1)), int(env.get("LOCAL_RANK", 0))


def device_of(cfg: TrajectoryConfig, local_rank: int) -> torch.device:
    if cfg.run.device != "auto":
        return torch.device(cfg.run.device)
    return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")


def iter_samples(shards: list[str], *, positions=None):
    """(global index, shard, raw sample) in shard order; `positions(i)` False skips reading sample i."""
    offset = 0
    for url in shards:
        if is_local(url):
            index = index_shard(url)
            with open(url, "rb") as f:
                for i in range(len(index)):
                    if positions is None or positions(offset + i):
                        yield offset + i, url, read_sample(index, i, f)
            offset += len(index)
        else:
            count = 0
            for i, raw in iter_raw_samples(url):
                count = i + 1
                if positions is None or positions(offset + i):
                    yield offset + i, url, raw
            offset += count


def result_paths(out: Path, key: str) -> tuple[Path, Path]:
    name = quote(key, safe="")
    return out / CLIPS / f"{name}.json", out / CLIPS / f"{name}.npz"


def save_result(out: Path, shard: str, result: ClipResult, seconds: float) -> None:
    json_path, npz_path = result_paths(out, result.key)
    if result.ok:
        buffer = io.BytesIO()
        np.savez(buffer, objects=result.objects, mask=np.packbits(result.mask, axis=-1),
                 mask_shape=np.array(result.mask.shape))
        write_bytes(npz_path, buffer.getvalue())
    record = {"key": result.key, "shard": shard, "status": "ok" if result.ok else "failed", "reasons": result.reasons,
              "stats": result.stats, "seconds": round(seconds, 3)}
    write_bytes(json_path, json.dumps(record, indent=1).encode("utf-8"))


def load_arrays(out: Path, key: str) -> tuple[np.ndarray, np.ndarray]:
    with np.load(result_paths(out, key)[1]) as data:
        shape = tuple(data["mask_shape"])
        mask = np.unpackbits(data["mask"], axis=-1, count=shape[-1]).astype(bool).reshape(shape)
        return data["objects"], mask


class GaveUp(Exception):
    """A rank's first clips all failed (run.give_up_after): the message names the likely cause."""


# The likely cause of a stage that fails every clip, by what its most common reason says (pipeline.process_clip's
# reasons), most specific first.
CAUSES = (
    ("hand anchors in view", "the wrists project outside the frame or behind the camera: the intrinsics are likely "
                             "wrong (K must be for the clips as stored, {size}: camera.intrinsics for PH2D, else the "
                             "clips' meta.intrinsics), or the motion is not in the camera frame"),
    ("camera:", "no intrinsics: set camera.intrinsics, the 3x3 K of the clips as stored ({size})"),
    ("detection: no box", "the detector finds no object: check detection.model, detection.box_threshold, or set "
                          "detection.object_text"),
    ("detection: no agent", "the detector finds no agent: check detection.agent_text and detection.box_threshold"),
    ("registration:", "the object fits fail the quality bar: check depth.model and the quality.* thresholds"),
    ("depth:", "the depth does not fit the wrists: check depth.model, camera.fit_shift and the intrinsics"),
    ("bad sample", "the input shards are bad: python -m data.inspect names what"),
    ("error:", "a stage raised an error (its traceback is above)"),
)


def likely_cause(reasons: list[str], size: str) -> str:
    """What a rank's failed clips' first reasons most often say, and what that likely means."""
    top = Counter(reasons).most_common(1)[0][0]
    cause = next((text for said, text in CAUSES if said in top), "see the reasons in the clip results")
    return f"{top}; likely cause: {cause.format(size=size)}"


def process(cfg: TrajectoryConfig, shards: list[str], out: Path, *, rank: int = 0, world_size: int = 1,
            retry_failed: bool = False, log=None) -> dict:
    """This rank's clips; the models load only when a clip needs them (a finished rerun loads nothing). GaveUp when
    the first run.give_up_after clips processed all fail and none was kept before (the rank's marker says so)."""
    log = log if log is not None else sys.stderr
    (out / CLIPS).mkdir(parents=True, exist_ok=True)
    counts = {"done": 0, "ok": 0, "failed": 0, "skipped": 0}
    models, device = None, device_of(cfg, world()[2])
    t0 = time.perf_counter()
    kept_before, first_reasons, size = False, [], "unknown size"
    for _, shard, raw in iter_samples(shards, positions=lambda i: i % world_size == rank):
        key = str(raw.get(KEY))
        json_path, _ = result_paths(out, key)
        if json_path.exists():
            ok = json.loads(json_path.read_text())["status"] == "ok"
            kept_before = kept_before or ok
            if not retry_failed or ok:
                counts["skipped"] += 1
                continue
        start = time.perf_counter()
        try:
            sample = decode_sample(raw)
        except SampleError as exc:
            result = ClipResult(key=key, ok=False, reasons=[f"bad sample: {exc.problem} ({exc.member})"])
        else:
            size = "{2}x{1}".format(*sample["video"].shape)  # as stored: what the intrinsics must be for
            if models is None:
                models = load_models(cfg, device)
            try:
                result = process_clip(sample, models, cfg)
            except Exception as exc:  # noqa: BLE001 - one clip's crash is that clip's failure, with the traceback logged
                traceback.print_exc(file=log)
                result = ClipResult(key=key, ok=False, reasons=[f"error: {type(exc).__name__}: {exc}"])
        save_result(out, shard, result, time.perf_counter() - start)
        counts["done"] += 1
        counts["ok" if result.ok else "failed"] += 1
        print(f"rank {rank}: {key}: {'ok' if result.ok else 'failed: ' + result.reasons[0]}", file=log, flush=True)
        if not result.ok and not counts["ok"] and not kept_before:
            first_reasons.append(result.reasons[0])
            if cfg.run.give_up_after and len(first_reasons) >= cfg.run.give_up_after:
                gave_up = (f"the first {len(first_reasons)} clips of rank {rank} all failed: "
                           f"{likely_cause(first_reasons, size)}; stopped (run.give_up_after="
                           f"{cfg.run.give_up_after}; 0 processes every clip)")
                _write_marker(out, dict(rank=rank, world_size=world_size,
                                        seconds=round(time.perf_counter() - t0, 3), **counts, gave_up=gave_up))
                raise GaveUp(gave_up)
    summary = dict(rank=rank, world_size=world_size, seconds=round(time.perf_counter() - t0, 3), **counts)
    _write_marker(out, summary)
    return summary


def _write_marker(out: Path, summary: dict) -> None:
    """The rank's marker (rank 0 merges once every rank has one): its counts, and why it gave up if it did."""
    name = f"rank-{summary['rank']:03d}-of-{summary['world_size']:03d}.json"
    write_bytes(out / CLIPS / name, json.dumps(summary).encode("utf-8"))


def check_intrinsics(cfg: TrajectoryConfig, shards: list[str]) -> None:
    """Before any clip: when the first clip that decodes stores no intrinsics (PH2D), camera.intrinsics must be set
    and plausible for its size (config.intrinsics_problem); ConfigError naming what is wrong."""
    for _, url, raw in iter_samples(shards):
        try:
            sample = decode_sample(raw)
        except SampleError:
            continue
        if sample["meta"].get("intrinsics") is not None:
            return
        _, h, w = sample["video"].shape[:3]
        if cfg.camera.intrinsics is None:
            raise ConfigError(f"camera.intrinsics: not set, and the clips store none ({url}: {sample['key']}: "
                              f"meta.intrinsics is null, as PH2D's); set the 3x3 K of the {w}x{h} clips as stored")
        problem = intrinsics_problem(cfg.camera.intrinsics, h, w)
        if problem:
            raise ConfigError(problem)
        return


def gave_up(out: Path, world_size: int) -> list[str]:
    """What the ranks that gave up said (their markers)."""
    paths = [out / CLIPS / f"rank-{r:03d}-of-{world_size:03d}.json" for r in range(world_size)]
    markers = [json.loads(p.read_text()) for p in paths if p.is_file()]
    return [m["gave_up"] for m in markers if "gave_up" in m]


def wait_for_ranks(out: Path, world_size: int, timeout_s: float, *, since: float, poll_s: float = 5.0) -> list[int]:
    """Wait for every rank's marker written after `since` (a time.time(); older ones are from an earlier
    run); returns the ranks still missing at the timeout."""
    deadline = time.monotonic() + timeout_s

    def done(r: int) -> bool:
        marker = out / CLIPS / f"rank-{r:03d}-of-{world_size:03d}.json"
        return marker.exists() and marker.stat().st_mtime >= since

    while True:
        missing = [r for r in range(world_size) if not done(r)]
        if not missing or time.monotonic() >= deadline:
            return missing
        time.sleep(poll_s)


def _embodiment_image(raw: dict, meta: dict, record: dict,
                      catalogue: Catalogue | None) -> tuple[bytes, str, str | None]:
    """The kept clip's embodiment.png bytes, its source (SOURCES) and how it was made (None: unchanged)."""
    key, old = str(raw[KEY]), raw[EMBODIMENT]
    size = decode_image(old)
    size = size.shape[0] if size is not None else 224
    entry = catalogue.choose(str(meta.get("embodiment")), key) if catalogue is not None else None
    if entry is not None:
        return encode_image(catalogue.image(entry, size)), "catalogue", catalogue_note(catalogue, entry)
    previous = meta.get("embodiment_image_source", "first_frame")
    if previous in KEPT:
        return old, previous, None
    box = record["stats"].get("agent_box")
    if box is None:
        return old, previous if previous in SOURCES else "first_frame", None  # (an agent crop from ingest stays)
    frame, (x0, y0, x1, y1) = box
    video = decode_sample(raw)["video"]
    return (encode_image(box_crop(video[frame], [x0, y0, x1, y1], size)), "agent_crop",
            f"data.trajectories: the tracked agents' bbox [x0, y0, x1, y1] = {[x0, y0, x1, y1]} in clip frame "
            f"{frame} (where they are largest), letterboxed")


def _merged_meta(raw_meta: bytes, record: dict, image: tuple[str, str | None], *, mask: np.ndarray,
                 image_png: bytes) -> bytes:
    meta = stamp(json.loads(bytes(raw_meta).decode("utf-8")), "data.trajectories", mask_source="tracked", mask=mask,
                 objects_source="tracked", image_png=image_png)
    source, note = image
    meta["embodiment_image_source"] = source
    if note is not None:
        meta.setdefault("derived", {})["embodiment_image"] = note
    if source == "agent_crop" and note is not None:
        meta["embodiment_image_box"] = record["stats"]["agent_box"]
    s = record["stats"]
    meta["trajectory"] = {k: s[k] for k in ("object_phrase", "object_score", "detection_frame", "depth_kind", "anchors",
                                            "good_fraction", "rms_mm_median") if k in s}
    if isinstance(meta.get("missing"), list):
        meta["missing"] = [m for m in meta["missing"] if m not in ("objects", "mask")]
    if isinstance(meta.get("derived"), dict):
        meta["derived"]["objects"] = ("data.trajectories: Grounding DINO box, SAM2 mask, Depth Anything depth made "
                                      "metric from the wrists, trimmed ICP; camera frame, origin the first frame's "
                                      "cloud centroid, rotation identity at the first frame")
        meta["derived"]["mask"] = "data.trajectories: SAM2-tracked agent masks, dilated"
    return json.dumps(meta, sort_keys=True).encode("utf-8")


def merge(cfg: TrajectoryConfig, shards: list[str], out: Path, *, catalogue: Catalogue | None = None,
          log=None) -> dict:
    """Write the output shards and the report (see the module docstring); returns the report."""
    log = log if log is not None else sys.stderr
    images = dict.fromkeys(SOURCES, 0)
    names = [shard_name(s) for s in shards]
    clips, left_out, seen = [], [], set()
    counts = {"clips": 0, "kept": 0, "failed": 0, "bad": 0, "not_processed": 0, "duplicate": 0}
    for url, name in zip(shards, names):
        path = out / name
        kept_here = 0
        with write_shard(path) as writer:
            for _, _, raw in iter_samples([url]):
                key = str(raw.get(KEY))
                counts["clips"] += 1
                json_path, _ = result_paths(out, key)
                if key in seen:
                    counts["duplicate"] += 1
                    left_out.append({"key": key, "shard": url, "reason": "duplicate key (an earlier sample has it)"})
                    continue
                seen.add(key)
                if not json_path.exists():
                    counts["not_processed"] += 1
                    left_out.append({"key": key, "shard": url, "reason": "not processed (no result file)"})
                    continue
                record = json.loads(json_path.read_text())
                clips.append(record)
                if record["status"] != "ok":
                    bad = record["reasons"] and record["reasons"][0].startswith("bad sample")
                    counts["bad" if bad else "failed"] += 1
                    left_out.append({"key": key, "shard": url, "reason": "; ".join(record["reasons"][:3])})
                    continue
                objects, mask = load_arrays(out, key)
                sample = {k: v for k, v in raw.items() if not k.startswith("__") or k == KEY}
                sample[OBJECTS] = encode_array(objects)
                meta = json.loads(bytes(raw[META]).decode("utf-8"))
                sample[MASK] = encode_mask(mask, fps=float(meta["fps"]))
                sample[EMBODIMENT], source, note = _embodiment_image(raw, meta, record, catalogue)
                images[source] = images.get(source, 0) + 1
                sample[META] = _merged_meta(raw[META], record, (source, note), mask=mask, image_png=sample[EMBODIMENT])
                writer.write(sample)
                kept_here += 1
        counts["kept"] += kept_here
        print(f"{url}: kept {kept_here} -> {path}", file=log)
    episodes: dict[str, dict] = {}  # a key is <episode>/<clip start>
    for record in clips:
        entry = episodes.setdefault(record["key"].rsplit("/", 1)[0], {"clips": 0, "kept": 0})
        entry["clips"] += 1
        entry["kept"] += record["status"] == "ok"
    if images["first_frame"]:
        print("warning: embodiment image: the clip's first frame (the scene, not the agent) in "
              f"{images['first_frame']} kept clips (no tracked agent, no catalogue entry)", file=log)
    report = {"counts": counts, "embodiment_images": images, "shards": names, "episodes": episodes,
              "left_out": left_out, "clips": clips, "config": to_dict(cfg)}
    write_bytes(out / REPORT, json.dumps(report, indent=1).encode("utf-8"))
    return report
