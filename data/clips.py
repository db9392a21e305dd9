"""Fixed-length training clips from decoded samples: frame rate, length, resolution; and the clips of a shard set
as inference edits them (`read_clips`, `clip_from`).

A stored sample holds F frames at `meta.fps`. A training clip is `num_frames` frames at `fps`: the
source is stepped by round(source_fps / fps) frames (a source slower than the target, or not an
integer multiple of it, is refused), the start is drawn by the caller's generator among the starts
that fit, and every per-frame member (video, mask, motion, objects, frame indices) is cut the same
way. Frames are resized so that they cover height x width (aspect kept, area filter for video,
nearest for the mask) and centre-cropped. The embodiment image is left as it is (CLIP's processor
sizes it).
"""

from __future__ import annotations

import math
import sys
import zlib
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from data.masks import coarse_mask
from data.schema import FEATURES, VIDEO, SampleError, decode_sample


def frame_step(source_fps: float, fps: float) -> int:
    step = source_fps / fps
    if step < 1 - 1e-6 or abs(step - round(step)) > 1e-3:
        raise ValueError(f"cannot sample {fps:g} fps from a {source_fps:g} fps source (needs an integer step >= 1)")
    return int(round(step))


def resize_crop(frames: np.ndarray, height: int, width: int, interpolation: int) -> np.ndarray:
    f, h, w = frames.shape[:3]
    if (h, w) == (height, width):
        return frames
    scale = max(height / h, width / w)
    rh, rw = max(height, math.ceil(h * scale - 1e-6)), max(width, math.ceil(w * scale - 1e-6))
    top, left = (rh - height) // 2, (rw - width) // 2
    out = np.empty((f, height, width, *frames.shape[3:]), dtype=frames.dtype)
    for i in range(f):
        resized = cv2.resize(frames[i], (rw, rh), interpolation=interpolation)
        out[i] = resized[top : top + height, left : left + width]
    return out


def cut_clip(sample: dict, *, num_frames: int, fps: float, height: int, width: int, rng: np.random.Generator,
             mask_kind: str = "tracked") -> dict:
    """A decoded sample (data/schema.py) -> the same dict cut to the training clip, its agent mask of `mask_kind`
    (data/masks.py: tracked as stored, or a coarse box); SampleError if it cannot be."""
    meta = sample["meta"]
    try:
        step = frame_step(float(meta["fps"]), fps)
    except (TypeError, ValueError) as exc:
        raise SampleError(url=sample.get("url"), key=sample.get("key"), member="meta.json", problem=str(exc)) from None
    available = sample["video"].shape[0]
    span = (num_frames - 1) * step + 1
    if available < span:
        raise SampleError(
            url=sample.get("url"), key=sample.get("key"), member="video.mp4",
            problem=f"{available} frames at {meta['fps']} fps, a clip needs {span} ({num_frames} at {fps:g} fps)",
        )
    start = int(rng.integers(0, available - span + 1))
    index = slice(start, start + span, step)  # a view: no copy of the frames
    frame_indices = meta.get("frame_indices")
    meta = dict(meta, fps=fps, clip_start=start, frame_step=step)
    if frame_indices is not None:
        meta["frame_indices"] = list(frame_indices[index])
    mask = sample["mask"][index]
    if mask.shape[1:] != (height, width):
        mask = resize_crop(mask.astype(np.uint8), height, width, cv2.INTER_NEAREST).astype(bool)
    if mask_kind != "tracked":
        mask = coarse_mask(mask, mask_kind)
    return dict(
        sample,
        video=resize_crop(sample["video"][index], height, width, cv2.INTER_AREA),
        mask=mask,
        motion=sample["motion"][index],
        objects=sample["objects"][index],
        meta=meta,
    )


def clip_rng(key: str, seed: int) -> np.random.Generator:
    """The start-frame generator of a sample's clip, from (seed, its key): the same cut wherever it is drawn
    (data.precompute, inference.translate, `read_clips`)."""
    return np.random.default_rng([seed, zlib.crc32(key.encode("utf-8"))])


def clip_from(sample: dict, *, clip: dict | None, seed: int, mask_kind: str = "tracked") -> dict:
    """A decoded sample as inference edits it: whole (`clip` None), or cut to `clip` (num_frames, height, width and
    fps, None: the sample's own) from a start drawn from (seed, key), as inference.translate and data.precompute
    draw it; its agent mask of `mask_kind` (data/masks.py). SampleError if it cannot be cut."""
    if clip is not None:
        sample = cut_clip(sample, num_frames=clip["num_frames"], fps=clip.get("fps") or float(sample["meta"]["fps"]),
                          height=clip["height"], width=clip["width"], rng=clip_rng(str(sample["key"]), seed))
    if mask_kind != "tracked":  # the region redrawn: a coarse box hides the human hand's shape
        sample = dict(sample, mask=coarse_mask(sample["mask"], mask_kind))
    return sample


@dataclass(frozen=True)
class ShardClip:
    """One clip of a shard set as `inference.Pipeline.edit` takes it (`inputs`), with where it came from."""

    key: str
    shard: str
    meta: dict
    video: np.ndarray  # uint8 [F, H, W, 3] RGB
    mask: np.ndarray  # bool [F, H, W], the agent
    motion: np.ndarray  # float32 [F, hands, 10]
    objects: np.ndarray  # float32 [F, objects, 9]
    embodiment_image: np.ndarray  # uint8 [h, w, 3]: the source's agent, not a target

    @property
    def prompt(self) -> str:
        return str(self.meta["prompt"])

    @property
    def inputs(self) -> dict:
        """The keyword arguments of `Pipeline.edit` this clip gives: video, mask, motion, objects, prompt."""
        return dict(video=self.video, mask=self.mask, motion=self.motion, objects=self.objects, prompt=self.prompt)


def read_clips(shards: str, *, num_frames: int | None = None, height: int | None = None, width: int | None = None,
               fps: float | None = None, seed: int = 0, mask_kind: str = "tracked",
               max_clips: int | None = None) -> Iterator[ShardClip]:
    """The clips of a raw shard set (a directory of .tar files, a glob or a brace pattern: data.shards.list_shards),
    in shard order, each decoded and checked (data.schema) and given as `Pipeline.edit` takes it:

        for clip in read_clips("runs/demo-heldout"):
            frames = pipe.edit(**clip.inputs, embodiment_image=robot)

    Whole clips, or with num_frames, height and width (and fps) cut as inference.translate cuts them (`clip_from`).
    A sample that does not decode or cut is skipped, said in one line on stderr; shards of precomputed features
    (no video) are a ValueError; no shard matching is a FileNotFoundError."""
    from data.shards import list_shards
    from data.tarindex import index_shard, is_local, iter_raw_samples, read_sample

    sizes = (num_frames, height, width)
    if any(v is None for v in sizes) and any(v is not None for v in sizes):
        raise ValueError("read_clips: give num_frames, height and width together, or none (whole clips)")
    cut = None if num_frames is None else dict(num_frames=num_frames, height=height, width=width, fps=fps)
    given = 0
    for url in list_shards(shards):
        if is_local(url):
            index = index_shard(url)
            raws = (read_sample(index, i) for i in range(len(index)))
        else:
            raws = (raw for _, raw in iter_raw_samples(url))
        for raw in raws:
            if max_clips is not None and given >= max_clips:
                return
            if FEATURES in raw or VIDEO not in raw:
                raise ValueError(f"{url} holds {', '.join(sorted(k for k in raw if not k.startswith('__')))}, not raw "
                                 "clips (precomputed features have no video to edit)")
            try:
                sample = clip_from(decode_sample(raw), clip=cut, seed=seed, mask_kind=mask_kind)
            except SampleError as exc:
                print(f"skipped: {exc}", file=sys.stderr, flush=True)
                continue
            given += 1
            yield ShardClip(key=str(sample["key"]), shard=url, meta=sample["meta"], video=sample["video"],
                            mask=sample["mask"], motion=sample["motion"], objects=sample["objects"],
                            embodiment_image=sample["embodiment_image"])
