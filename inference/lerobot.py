"""Export a translated shard set as a LeRobot dataset (format v3.0), across ranks, resumably.

    python -m inference.lerobot --shards TRANSLATED --out ROOT [--repo-id local/NAME] [--camera head]
    torchrun --nproc_per_node 8 -m inference.lerobot ...          # or: accelerate launch -m inference.lerobot ...

The paper's last step trains a policy (ACT) on the translated videos; robot-learning tools read LeRobot datasets.
Each clip of TRANSLATED (the output of inference.translate, or any raw shard set: local tars, in shard order)
becomes one episode of ROOT, which `lerobot.datasets.lerobot_dataset.LeRobotDataset(repo_id, root=ROOT)` loads:

- `observation.images.<camera>`: the clip's video (translated: the robot drawn in), an mp4 per episode
  (videos/observation.images.<camera>/chunk-CCC/file-FFF.mp4; --vcodec h264 | hevc | libsvtav1, yuv420p, a key
  frame every 2 frames as LeRobot writes them, --crf).
- `observation.state`: the hand / end-effector trajectory of the frame, motion.npy flattened: per hand (PH2D's
  and EgoDex's left then right; the synthetic world's one) position x y z, the 6-D rotation r0..r5 and the grip, in
  the camera frame (docs/data.md).
- `action`: the next frame's state (the pose commanded for t + 1/fps); the last frame's action is its own state
  (hold). ACT predicts chunks of these.
- the task: the clip's prompt; fps: the clips' (one for the whole set); `robot_type`: the clips' embodiment
  (meta.embodiment, which translate sets to the target), or --robot-type when the set mixes several.
- meta/stats.json and per-episode stats (min, max, mean, std, count, q01..q99; images per channel in [0, 1]),
  as LeRobot's own writer computes them: policies normalise with them.
- meta/provenance.json (this package's, beside LeRobot's files): per episode the source shard and key, the
  embodiment it was translated from, the translation's export hash, seed and sampler settings, the mask source and
  the stages the clip went through (data/provenance.py); and how state and action are defined.

Split and resume: clip k goes to rank k mod world size, which writes its video and arrays under ROOT/parts/
(atomically); a rerun with the same inputs and settings keeps the finished clips. Rank 0, once every rank is
done, numbers the finished clips as episodes in shard order, moves their videos in place, writes data/ and meta/,
and removes ROOT/parts. The output does not depend on the number of ranks. The folder follows core.outputs: one
holding anything else is refused.

Before a clip is exported the whole set is checked from its members' headers (`check_set`, no video decoded): the
fitness checks of data/fitness.py (all-ones or empty agent masks of translated clips refused, no objects warned;
--allow-departures NAME,... goes on), one embodiment unless --robot-type names the dataset's, and one frame size,
hand count and fps (the most common): the clips unlike it are refused in one line, nothing written, unless
--max-failed-fraction accepts their share. A clip that cannot be exported then (undecodable, or unlike the set) is
reported and skipped; exit status 2 when any is, unless --max-failed-fraction accepts the share. Exit 2 also for
bad input with nothing written; 1 for the environment (a disk full); Ctrl-C: one line, 130, finished clips kept.
The downstream check, `python bench/lerobot_act.py ROOT` in an environment with `lerobot` (docs/inference.md),
loads ROOT with LeRobotDataset and trains a few steps of LeRobot's ACT on it.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import math
import os
import re
import shutil
import sys
from collections import Counter
from fractions import Fraction
from pathlib import Path

import numpy as np

from core import distributed as D
from core.atomic import atomic_file, write_text
from core.cli import BAD_INPUT, InputError, Parser, fail, refusing, require_extra
from core.config_io import UNIT
from core.outputs import OutputError, check, claim, read_marker
from data import fitness
from data.ingest.episode import HANDS
from data.provenance import Survey, facts_of
from data.schema import FEATURES, META, MOTION, VIDEO, SampleError, decode_sample
from data.shards import list_shards, shard_name
from data.tarindex import index_shard, is_local, read_sample

WRITER = "inference.lerobot"
CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder, LeRobot's default
VCODECS = {"h264": "libx264", "hevc": "libx265", "libsvtav1": "libsvtav1"}  # LeRobot's names -> PyAV encoders
PARTS = "parts"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
ACTION_RULE = "action[t] = observation.state[t + 1]; the last frame's action is its own state (hold)"
AXES = ("x", "y", "z", "r0", "r1", "r2", "r3", "r4", "r5", "grip")
EXTRA_MODULES = ("av", "pyarrow", "pandas")  # the lerobot extra (pyproject)


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m inference.lerobot", description=__doc__.split("\n\n")[0])
    p.add_argument("--shards", required=True, help="translated shards (python -m inference.translate's --out), a "
                                                   "directory of .tar files, a glob or a brace pattern")
    p.add_argument("--out", required=True, help="the LeRobot dataset's root (created; a rerun resumes)")
    p.add_argument("--repo-id", default=None, help="the dataset's name for LeRobot (default: local/<out folder name>)")
    p.add_argument("--camera", default="head", help="the camera's name: the video is observation.images.<camera> "
                                                    "(default head: PH2D and EgoDex film from the head)")
    p.add_argument("--robot-type", default=None, help="info.json's robot_type (default: the clips' embodiment; needed "
                                                      "when the set mixes embodiments)")
    p.add_argument("--vcodec", choices=sorted(VCODECS), default="h264", help="the videos' codec (default h264)")
    p.add_argument("--crf", type=int, default=23, help="the encoder's constant rate factor (default 23; lower: "
                                                       "closer to the translated frames, larger files)")
    p.add_argument("--max-failed-fraction", type=UNIT.arg(float), default=0.0,
                   help="the share of clips that may fail with exit status 0 (default 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    fitness.allow_argument(p, "lerobot")
    return p


# ----------------------------------------------------------------------------------------------- one episode


def state_names(hands: int) -> list[str]:
    prefixes = [f"{h}." for h in HANDS] if hands == len(HANDS) else [f"hand{h}." for h in range(hands)]
    return [p + a for p in (prefixes if hands > 1 else [""]) for a in AXES]


def state_and_action(motion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """motion float32 [F, hands, 10] -> (state [F, hands * 10], action [F, hands * 10]) by ACTION_RULE."""
    state = motion.reshape(len(motion), -1).astype(np.float32)
    return state, np.concatenate([state[1:], state[-1:]])


def encode_video(frames: np.ndarray, path: Path, *, fps: float, vcodec: str, crf: int) -> str:
    """uint8 [F, H, W, 3] -> an mp4 at `path` (atomically), as LeRobot encodes (yuv420p, g=2); returns the stream's
    codec name as LeRobot records it (h264, hevc, av1)."""
    import av  # the lerobot extra (pyproject)

    with atomic_file(path) as tmp:
        with av.open(str(tmp), "w", format="mp4") as container:
            rate = _rate(fps)
            # x264's macroblock-tree rate control wrote other bytes for the same frames now and then (measured at
            # 32x32: 1 clip in 5 took 2-4 encodings over 40 tries, with one thread as with several; none with
            # mbtree=0 or without its assembly): an interrupted and resumed export then differed from an
            # uninterrupted one. Off, every encoding of the same frames is the same file.
            options = dict(g="2", crf=str(crf), **({"x264-params": "mbtree=0"} if vcodec == "h264" else {}))
            stream = container.add_stream(VCODECS[vcodec], rate=rate, options=options)
            stream.pix_fmt, stream.width, stream.height = "yuv420p", frames.shape[2], frames.shape[1]
            for i, frame in enumerate(frames):
                picture = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
                picture.pts, picture.time_base = i, 1 / rate  # frame i at i / fps, as LeRobot's timestamps say
                container.mux(stream.encode(picture))
            container.mux(stream.encode())
            name = stream.codec_context.name
    return {"libx264": "h264", "libx265": "hevc", "libsvtav1": "av1", "libdav1d": "av1"}.get(name, name)


def _rate(fps: float) -> Fraction:
    return Fraction(fps).limit_denominator(1001)


def stats_of(x: np.ndarray) -> dict:
    """LeRobot's per-feature statistics of x [N, D] (over N): min, max, mean, std, count, q01..q99."""
    x = x.astype(np.float64)
    out = dict(min=x.min(0), max=x.max(0), mean=x.mean(0), std=x.std(0), count=np.array([len(x)]))
    out.update({f"q{round(q * 100):02d}": np.quantile(x, q, axis=0) for q in QUANTILES})
    return {k: v.tolist() for k, v in out.items()}


def image_stats(frames: np.ndarray) -> dict:
    """Per-channel statistics of uint8 frames [F, H, W, 3] in [0, 1], shaped [3, 1, 1] as LeRobot keeps them;
    count is the frames."""
    pixels = frames.reshape(-1, 3) / 255.0
    flat = stats_of(pixels)
    return {k: (v if k == "count" else [[[c]] for c in v]) for k, v in flat.items()} | dict(count=[len(frames)])


def aggregate(per_episode: list[dict]) -> dict:
    """Dataset statistics from per-episode ones, as LeRobot's aggregate_stats: min of mins, max of maxes, the
    count-weighted mean, the pooled std, quantiles averaged with count weights."""
    counts = np.array([s["count"][0] for s in per_episode], dtype=np.float64)
    w = counts / counts.sum()
    arr = {k: np.array([s[k] for s in per_episode], dtype=np.float64) for k in per_episode[0] if k != "count"}
    shape = (-1,) + (1,) * (arr["mean"].ndim - 1)
    mean = (arr["mean"] * w.reshape(shape)).sum(0)
    var = ((arr["std"] ** 2 + (arr["mean"] - mean) ** 2) * w.reshape(shape)).sum(0)
    out = dict(min=arr["min"].min(0), max=arr["max"].max(0), mean=mean, std=np.sqrt(var),
               count=np.array([counts.sum()], dtype=np.int64))
    out.update({k: (arr[k] * w.reshape(shape)).sum(0) for k in arr if k.startswith("q")})
    return {k: v.tolist() for k, v in out.items()}


# ----------------------------------------------------------------------------------------------- the job


class Export:
    """The export's records in ROOT: per clip (its position in shard order) parts/<i>.mp4, .npz, .json, or
    .failed.json; `identity` hashes what the parts depend on."""

    def __init__(self, args, shards: list[str]):
        self.args, self.shards, self.out = args, shards, Path(args.out)
        identity = dict(shards=[os.path.abspath(s) for s in shards], camera=args.camera, vcodec=args.vcodec,
                        crf=args.crf)
        self.identity = "sha256:" + hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()
        self.video_key = f"observation.images.{args.camera}"

    def part(self, i: int, suffix: str) -> Path:
        return self.out / PARTS / f"{i:06d}{suffix}"

    def done(self, i: int) -> bool:
        return self.part(i, ".json").is_file()

    def fail(self, i: int, clip: tuple[str, str], reason: str) -> None:
        write_text(self.part(i, ".failed.json"), json.dumps(dict(shard=clip[0], key=clip[1], reason=reason)))
        print(f"failed: {clip[0]}: {clip[1]}: {reason}", file=sys.stderr, flush=True)

    def export_clip(self, i: int, sample: dict, reference: dict) -> None:
        """One clip -> its parts: the video, the arrays, then its record (the json: a clip with a record is whole)."""
        video, motion, meta = sample["video"], sample["motion"], sample["meta"]
        shape = shape_of(sample)
        wrong = [f"{k} {shape[k]} (the set's: {reference[k]})" for k in shape if shape[k] != reference[k]]
        if wrong:
            raise ValueError("not like the rest of the set: " + ", ".join(wrong) + " (a LeRobot dataset has one "
                             "frame size, state size and fps)")
        state, action = state_and_action(motion)
        codec = encode_video(video, self.part(i, ".mp4"), fps=shape["fps"], vcodec=self.args.vcodec, crf=self.args.crf)
        with atomic_file(self.part(i, ".npz")) as tmp, open(tmp, "wb") as f:
            np.savez(f, state=state, action=action)
        translation = meta.get("translation") or {}
        record = dict(key=sample["key"], shard=shard_name(sample["url"]), length=len(video), task=meta["prompt"],
                      embodiment=meta.get("embodiment"), codec=codec, image_stats=image_stats(video),
                      provenance=dict(stages=meta.get("provenance"), mask_source=meta.get("mask_source"),
                                      source_key=translation.get("source_key"),
                                      source_shard=translation.get("source_shard"),
                                      source_embodiment=translation.get("source_embodiment"),
                                      export=translation.get("export"), seed=translation.get("seed"),
                                      settings=translation.get("settings"),
                                      embodiment_image=meta.get("embodiment_image_id")))
        write_text(self.part(i, ".json"), json.dumps(record))
        self.part(i, ".failed.json").unlink(missing_ok=True)


def shape_of(sample: dict) -> dict:
    """What every clip of a LeRobot dataset shares: frame size, hands (the state's size), fps."""
    return dict(size=list(sample["video"].shape[1:3]), hands=int(sample["motion"].shape[1]),
                fps=float(sample["meta"]["fps"]))


def _clips(shards: list[str]):
    """(indexes, [(shard index, position, shard url, key)]) in shard order; InputError for an unusable input."""
    indexes, clips = [], []
    for s, url in enumerate(shards):
        if not is_local(url):
            raise InputError(f"--shards: {url} is not a local tar (the export reads shards by position)")
        index = index_shard(url)
        if index.error:
            raise InputError(f"--shards: {url}: {index.error}; repair or remove the shard")
        if index.samples and (FEATURES in index.samples[0].members or VIDEO not in index.samples[0].members):
            raise InputError(f"--shards: {url} holds {', '.join(sorted(index.samples[0].members))}, not raw clips "
                             "(precomputed features have no video to export)")
        indexes.append(index)
        clips += [(s, p, url, e.key) for p, e in enumerate(index.samples)]
    if not clips:
        raise InputError(f"--shards: no clip in {len(shards)} shard{'s' * (len(shards) != 1)}")
    return indexes, clips


def _headers(raw: dict) -> dict | None:
    """A clip's shape (frame size, hands, fps: `shape_of`) read from its members without decoding the video (the
    mp4's stream header, motion.npy's shape, meta.json's fps); None when one of them does not read."""
    import av

    try:
        with av.open(io.BytesIO(bytes(raw[VIDEO]))) as container:
            stream = container.streams.video[0]
            size = [stream.codec_context.height, stream.codec_context.width]
        hands = int(np.load(io.BytesIO(bytes(raw[MOTION])), allow_pickle=False).shape[1])
        fps = float(json.loads(bytes(raw[META]))["fps"])
    except Exception:  # noqa: BLE001 - a clip that does not read is the export's to report, as a bad sample
        return None
    return dict(size=size, hands=hands, fps=fps)


def check_set(args, indexes, clips) -> dict:
    """What the whole set must pass before a clip is exported, read from every clip's members without decoding a
    video: the fitness checks (data/fitness.py; masks judged on the clips translate wrote), one embodiment unless
    --robot-type names the dataset's, and one frame size, hand count and fps -- the most common; the clips unlike
    it are refused up front unless --max-failed-fraction accepts their share (they are skipped and reported then).
    Returns that shape. InputError (one line) for a refusal; warnings on stderr (rank 0)."""
    found, shapes, embodiments = Survey(of=len(clips)), {}, set()
    for s, p, url, key in clips:
        raw = read_sample(indexes[s], p)
        try:
            meta = json.loads(bytes(raw[META]))
        except (KeyError, ValueError, TypeError):
            continue  # a bad sample: reported by the export
        found.add(facts_of(meta))
        embodiments.add(str(meta.get("embodiment")))
        shape = _headers(raw)
        if shape is not None:
            shapes[(url, key)] = shape
    verdict = fitness.judge(fitness.found(found, "lerobot"), "lerobot",
                            fitness.parse_allowed(args.allow_departures, "lerobot"))
    verdict.enforce(f"--shards {args.shards}", error=InputError, say=False)  # warnings once the set passes
    if args.robot_type is None and len(embodiments) > 1:
        raise InputError(f"--robot-type: the clips are of {len(embodiments)} embodiments "
                         f"({', '.join(sorted(embodiments))}); name the dataset's robot type")
    if not shapes:
        raise InputError(f"--shards: no clip reads (first: {clips[0][2]}: {clips[0][3]})")
    counts = Counter(json.dumps(v) for v in shapes.values())  # keys in shape_of's order
    reference = json.loads(counts.most_common(1)[0][0])
    unlike = [(w, v) for w, v in shapes.items() if v != reference]
    share = len(unlike) / len(clips)
    if unlike and share > args.max_failed_fraction:
        (url, key), first = unlike[0]
        wrong = ", ".join(f"{k} {first[k]}" for k in first if first[k] != reference[k])
        raise InputError(f"--shards: {len(unlike)} of {len(clips)} clips are unlike the rest (first: {url}: {key}: "
                         f"{wrong}; the set's: {', '.join(f'{k} {v}' for k, v in reference.items())}): a LeRobot "
                         "dataset has one frame size, state size and fps; export them apart, or "
                         f"--max-failed-fraction {math.ceil(share * 100) / 100:g} skips them")
    verdict.enforce(f"--shards {args.shards}", say=int(os.environ.get("RANK", "0")) == 0)
    return reference


def _check_args(args) -> None:
    if not re.fullmatch(r"[A-Za-z0-9_\-]+", args.camera):
        raise InputError(f"--camera: {args.camera!r} (letters, digits, _ and - only: it is part of a feature key)")
    if not 0 <= args.crf <= 63:
        raise InputError(f"--crf: {args.crf} (0 to 63)")
    if args.robot_type is not None and not args.robot_type.strip():
        raise InputError("--robot-type: an empty name")


def run(args) -> dict:
    for module in EXTRA_MODULES:  # refused before anything is written, not midway through the export
        require_extra(module, "lerobot", f"python -m {WRITER}")
    _check_args(args)
    try:
        shards = list_shards(args.shards)
    except FileNotFoundError as exc:
        raise InputError(f"--shards: {exc}") from None
    job = Export(args, shards)
    out = job.out
    try:
        owned = check(out, writer=WRITER, identity=job.identity)
    except OutputError as exc:
        raise InputError(f"--out {exc}") from None
    marker = read_marker(out) if owned else None
    if marker and marker.get("identity") != job.identity:
        raise InputError(f"--out {out}: holds another export ({marker.get('identity')}; this one is {job.identity}: "
                         "other shards, camera or codec); choose another folder or remove it")
    if marker and marker.get("state") == "done":
        report = json.loads((out / "meta" / "provenance.json").read_text())["report"]
        print(f"{WRITER}: {out} is complete already ({report['episodes']} episodes)", file=sys.stderr)
        return report
    indexes, clips = _clips(shards)
    reference = check_set(args, indexes, clips)

    from accelerate import PartialState

    state = PartialState(cpu=True)
    rank, world = state.process_index, state.num_processes
    held = None
    if rank == 0:
        held = claim(out, writer=WRITER, identity=job.identity, resume=True)
        (out / PARTS).mkdir(exist_ok=True)
    D.barrier()
    mine = [i for i in range(len(clips)) if i % world == rank and not job.done(i)]
    from tqdm import tqdm

    for i in tqdm(mine, unit="clip", disable=args.no_progress or rank != 0, file=sys.stderr,
                  desc=f"lerobot export (rank 0 of {world})"):
        s, p, url, key = clips[i]
        try:
            job.export_clip(i, decode_sample(read_sample(indexes[s], p)), reference)
        except (SampleError, ValueError) as exc:
            job.fail(i, (url, key), " ".join(str(exc).split()))
    D.barrier()
    if rank != 0:
        D.shutdown()
        return {}
    try:
        report = pack(job, clips, reference)
        held.done()
    finally:
        D.shutdown()
    return report


def pack(job: Export, clips: list, reference: dict) -> dict:
    """Rank 0: the finished clips as episodes 0..N-1 in shard order -> data/, videos/, meta/; parts removed."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    args, out = job.args, job.out
    done = [i for i in range(len(clips)) if job.done(i)]
    failed = [json.loads(job.part(i, ".failed.json").read_text()) for i in range(len(clips))
              if not job.done(i) and job.part(i, ".failed.json").is_file()]
    report = dict(clips=len(clips), episodes=len(done), failed=failed)
    if not done:
        raise InputError(f"--shards: no clip could be exported ({failed[0]['shard']}: {failed[0]['key']}: "
                         f"{failed[0]['reason']})")
    records = [json.loads(job.part(i, ".json").read_text()) for i in done]
    robot_types = sorted({str(r["embodiment"]) for r in records})  # one, unless --robot-type names it (check_set)
    tasks = list(dict.fromkeys(r["task"] for r in records))
    task_index = {t: k for k, t in enumerate(tasks)}
    fps, hands, (height, width) = reference["fps"], reference["hands"], reference["size"]
    fps = int(fps) if float(fps).is_integer() else fps  # LeRobot's datasets keep an integer fps
    names = state_names(hands)
    vector = dict(dtype="float32", shape=[len(names)], names=names)
    key = job.video_key
    features = {key: dict(dtype="video", shape=[height, width, 3], names=["height", "width", "channels"],
                          info={"video.height": height, "video.width": width, "video.codec": records[0]["codec"],
                                "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                                "video.channels": 3, "has_audio": False}),
                "observation.state": vector, "action": dict(vector)}
    features.update({c: dict(dtype="float32" if c == "timestamp" else "int64", shape=[1], names=None)
                     for c in INDEX_COLUMNS})

    start, rows, per_episode, sources = 0, [], [], []
    for e, (i, r) in enumerate(zip(done, records)):
        chunk, file = divmod(e, CHUNKS_SIZE)
        arrays = np.load(job.part(i, ".npz"))
        n = r["length"]
        frame = np.arange(n)
        table = {"observation.state": arrays["state"], "action": arrays["action"],
                 "timestamp": (frame / fps).astype(np.float32), "frame_index": frame,
                 "episode_index": np.full(n, e), "index": start + frame,
                 "task_index": np.full(n, task_index[r["task"]])}
        data = pa.table({c: (pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), v.shape[1]) if v.ndim == 2
                             else pa.array(v)) for c, v in table.items()})
        data_path = out / "data" / f"chunk-{chunk:03d}" / f"file-{file:03d}.parquet"
        data_path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(data_path) as tmp:
            pq.write_table(data, tmp)
        video_path = out / "videos" / key / f"chunk-{chunk:03d}" / f"file-{file:03d}.mp4"
        video_path.parent.mkdir(parents=True, exist_ok=True)
        if job.part(i, ".mp4").is_file():  # else moved by an earlier pack that stopped before its end
            os.replace(job.part(i, ".mp4"), video_path)
        stats = {key: r["image_stats"]} | {c: stats_of(np.asarray(v).reshape(n, -1)) for c, v in table.items()}
        per_episode.append(stats)
        row = {"episode_index": e, "tasks": [r["task"]], "length": n, "data/chunk_index": chunk,
               "data/file_index": file, "dataset_from_index": start, "dataset_to_index": start + n,
               f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
               f"videos/{key}/from_timestamp": 0.0, f"videos/{key}/to_timestamp": n / fps}
        row.update({f"stats/{f}/{s}": v for f, fs in stats.items() for s, v in fs.items()})
        row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        rows.append(row)
        sources.append(dict(episode_index=e, **r["provenance"], key=r["key"], shard=r["shard"],
                            embodiment=r["embodiment"]))
        start += n

    meta = out / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    with atomic_file(meta / "episodes" / "chunk-000" / "file-000.parquet") as tmp:
        pq.write_table(pa.Table.from_pylist(rows), tmp)
    with atomic_file(meta / "tasks.parquet") as tmp:
        pd.DataFrame({"task_index": list(range(len(tasks)))}, index=pd.Index(tasks)).to_parquet(tmp)
    stats = {f: aggregate([s[f] for s in per_episode]) for f in per_episode[0]}
    write_text(meta / "stats.json", json.dumps(stats, indent=1))
    info = dict(codebase_version=CODEBASE_VERSION, robot_type=args.robot_type or robot_types[0],
                total_episodes=len(done), total_frames=start, total_tasks=len(tasks), chunks_size=CHUNKS_SIZE,
                data_files_size_in_mb=100, video_files_size_in_mb=200, fps=fps, splits=dict(train=f"0:{len(done)}"),
                data_path="data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                video_path="videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", features=features)
    write_text(meta / "info.json", json.dumps(info, indent=4))
    report.update(frames=start, tasks=len(tasks), robot_type=info["robot_type"], fps=fps)
    provenance = dict(writer=WRITER, identity=job.identity,
                      state=f"per hand ({', '.join(HANDS) if hands == len(HANDS) else hands}) position x y z, 6-D "
                            "rotation r0..r5, grip, in the camera frame (motion.npy)",
                      action=ACTION_RULE, source_shards=job.shards, episodes=sources, report=report)
    write_text(meta / "provenance.json", json.dumps(provenance, indent=1))
    shutil.rmtree(out / PARTS, ignore_errors=True)
    return report


def repo_id(args) -> str:
    return args.repo_id or f"local/{Path(os.path.abspath(args.out)).name}"


@refusing(interrupted_say="the clips finished so far are kept; rerun the same command to go on")
def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    report = run(args)
    if not report:
        return 0
    failed = report["failed"]
    print(f"exported {report['episodes']} of {report['clips']} clips as LeRobot episodes ({report['frames']} frames, "
          f"{report['tasks']} tasks, robot_type {report['robot_type']}, {report['fps']:g} fps) to {args.out}; load it "
          f"with LeRobotDataset({repo_id(args)!r}, root={args.out!r})", flush=True)
    share = len(failed) / report["clips"]
    if failed and share > args.max_failed_fraction:
        return fail(f"{len(failed)} of {report['clips']} clips failed ({share:.0%}, more than --max-failed-fraction "
                    f"{args.max_failed_fraction:g}; first: {failed[0]['shard']}: {failed[0]['key']}: "
                    f"{failed[0]['reason']}); the dataset holds the rest, see "
                    f"{Path(args.out) / 'meta' / 'provenance.json'}",
                    BAD_INPUT)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
