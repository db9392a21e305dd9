"""Fixed-length training clips from decoded samples: frame rate, length, resolution.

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

import cv2
import numpy as np

from data.masks import coarse_mask
from data.schema import SampleError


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
