"""A held-out clip's counterparts (data.synthetic --counterparts), cut as the stream cut the clip.

The stream (data/stream.py, data/clips.py `cut_clip`) resamples a clip to the run's fps and frame count from
a start it records in meta (clip_start, frame_step) and resizes-and-crops it to the run's size; a
counterpart must go through the same cut to be compared frame for frame with what the model renders.
"""

from __future__ import annotations

import cv2
import numpy as np

from data.clips import resize_crop
from data.schema import COUNTERPART_PREFIX, decode_counterparts
from data.shards import list_shards
from data.tarindex import index_shard, is_local, read_sample


def counterparts_of(shards: str, keys) -> tuple[dict, str | None]:
    """({key: {embodiment: {"video", "mask"}}} for the samples among `keys` that hold counterparts, None or why
    none could be looked for (shards that are not local files are not indexed)."""
    keys, found = set(keys), {}
    urls = list_shards(shards)
    if not all(is_local(u) for u in urls):
        return found, "the held-out shards are not local files (counterparts are looked up through the tar index)"
    for url in urls:
        index = index_shard(url)
        with open(url, "rb") as f:
            for i, entry in enumerate(index.samples):
                if entry.key in keys and any(m.startswith(COUNTERPART_PREFIX) for m in entry.members):
                    found[entry.key] = decode_counterparts(read_sample(index, i, f))
    return found, None


def cut_like(counterpart: dict, meta: dict, *, num_frames: int, height: int, width: int) -> dict:
    """A counterpart {"video", "mask"} cut as the clip whose (cut) meta is `meta` (clip_start, frame_step)."""
    start, step = int(meta.get("clip_start", 0)), int(meta.get("frame_step", 1))
    index = slice(start, start + (num_frames - 1) * step + 1, step)
    video, mask = counterpart["video"][index], counterpart["mask"][index]
    if len(video) != num_frames or len(mask) != num_frames:
        raise ValueError(f"counterpart has {len(video)} frames from {start} step {step}, the clip {num_frames}")
    return {"video": resize_crop(video, height, width, cv2.INTER_AREA),
            "mask": resize_crop(mask.astype(np.uint8), height, width, cv2.INTER_NEAREST).astype(bool)}
