"""Shard listing, batch collation, labels, and a simple one-pass reader for tools and tests.

Training reads through data/stream.py (rank/worker split, exact resume); `iter_batches` here is a
plain single-process pass over a shard set.

Deterministic for a given (seed, epoch): the shard order and the shuffle buffer are both seeded.
Bad samples are skipped, logged with their shard and key, and counted in `ReaderStats`; they never
stop a run. (No mid-epoch resume and no rank/worker splitting here: that is the streaming loader's job.)
"""

from __future__ import annotations

import glob
import logging
import os
import random
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import webdataset as wds
from braceexpand import braceexpand

from data.schema import SampleError, decode_sample

log = logging.getLogger(__name__)


@dataclass
class ReaderStats:
    """Running counts; pass one in to see what a loop skipped. `skipped` holds (shard, key, why)."""

    samples: int = 0
    batches: int = 0
    skipped: list[tuple[str, str, str]] = field(default_factory=list)

    @property
    def num_skipped(self) -> int:
        return len(self.skipped)


def label_id(s: str) -> int:
    """Stable integer id of a label string (CRC-32 of its UTF-8 bytes): same in every process and run."""
    return zlib.crc32(s.encode("utf-8"))


def list_shards(spec: str) -> list[str]:
    """A directory (its *.tar, sorted), a glob, or a brace pattern -> shard paths/URLs.

    Local paths must exist; URLs (`scheme://...`, `pipe:...`) are passed through unchecked.
    """
    if os.path.isdir(spec):
        shards = sorted(glob.glob(os.path.join(glob.escape(spec), "*.tar")))
    elif any(c in spec for c in "*?[") and "://" not in spec:
        shards = sorted(glob.glob(spec))
    else:
        shards = list(braceexpand(spec))
    local = "://" not in spec and not spec.startswith("pipe:")
    if not shards or (shards == [spec] and local and not os.path.exists(spec)):
        raise FileNotFoundError(f"no shards match {spec!r} (not a directory of .tar files, a glob or a brace pattern)")
    for shard in shards:
        if "://" not in shard and not shard.startswith("pipe:") and not os.path.isfile(shard):
            raise FileNotFoundError(f"shard {shard!r} (from {spec!r}) does not exist")
    return shards


def collate(samples: list[dict]) -> dict:
    """Decoded samples (`decode_sample` output) -> the batch dict the trainer consumes.

    video uint8 [B, F, H, W, 3] RGB and mask bool [B, F, H, W], as decoded (the frozen models' side,
    model/frozen.py, moves them to the device first and converts there: 4x fewer bytes to copy than
    float32 channels-first), motion [B, F, hands, 10], objects [B, F, objects, 9], embodiment_image
    uint8 [B, h, w, 3], task_label / embodiment_label int64 [B], key / prompt / meta lists.
    """
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    kinds = {"features" in s for s in samples}
    if len(kinds) > 1:
        raise ValueError(f"a batch mixes raw and precomputed samples (keys {[s['key'] for s in samples]})")
    if kinds == {True}:
        return _collate_precomputed(samples)

    def stack(name):
        shapes = {s[name].shape for s in samples}
        if len(shapes) > 1:
            raise ValueError(f"{name} shapes differ within a batch: {sorted(shapes)} "
                             f"(keys {[s['key'] for s in samples]})")
        return torch.from_numpy(np.stack([s[name] for s in samples]))

    metas = [s["meta"] for s in samples]
    return {
        "key": [s["key"] for s in samples],
        "video": stack("video"),
        "mask": stack("mask"),
        "motion": stack("motion").to(torch.float32),
        "objects": stack("objects").to(torch.float32),
        "embodiment_image": stack("embodiment_image").to(torch.uint8),
        "prompt": [m["prompt"] for m in metas],
        "task_label": torch.tensor([label_id(m["task"]) for m in metas], dtype=torch.int64),
        "embodiment_label": torch.tensor([label_id(m["embodiment"]) for m in metas], dtype=torch.int64),
        "meta": metas,
    }


def _collate_precomputed(samples: list[dict]) -> dict:
    """Precomputed samples -> {key, features: {name: [B, ...]}, prompt, labels, meta}."""
    names = samples[0]["features"].keys()
    features = {}
    for name in names:
        shapes = {tuple(s["features"][name].shape) for s in samples}
        if len(shapes) > 1:
            raise ValueError(f"features.{name} shapes differ within a batch: {sorted(shapes)}")
        features[name] = torch.stack([s["features"][name] for s in samples])
    metas = [s["meta"] for s in samples]
    return {
        "key": [s["key"] for s in samples],
        "features": features,
        "prompt": [m["prompt"] for m in metas],
        "task_label": torch.tensor([label_id(m["task"]) for m in metas], dtype=torch.int64),
        "embodiment_label": torch.tensor([label_id(m["embodiment"]) for m in metas], dtype=torch.int64),
        "meta": metas,
    }


def iter_batches(
    shards: str | Sequence[str],
    *,
    batch_size: int,
    seed: int,
    epoch: int = 0,
    shuffle: bool = True,
    drop_last: bool = True,
    shuffle_buffer: int = 256,
    stats: ReaderStats | None = None,
) -> Iterator[dict]:
    """One epoch of collated batches; `shards` is a spec for `list_shards` or a list of shards.

    The shard order is a permutation drawn from (seed, epoch) and the sample shuffle buffer is seeded
    from the same pair, so the same arguments give the same batches. Without `shuffle` the shards
    and samples come in their listed order.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be positive, got {batch_size}")
    urls = list_shards(shards) if isinstance(shards, str) else list(shards)
    stats = stats if stats is not None else ReaderStats()
    if shuffle:
        urls = [urls[i] for i in np.random.default_rng([seed, epoch]).permutation(len(urls))]

    current = {"url": "?"}  # the shard being read, so that tar-level errors name it

    def note_shard(sources):
        for source in sources:
            current["url"] = source["url"]
            yield source

    def tar_error(exn: Exception) -> bool:
        log.warning("skipping unreadable tar data in shard %s: %s", current["url"], exn)
        stats.skipped.append((current["url"], "?", f"tar: {exn}"))
        return True

    stages = [wds.SimpleShardList(urls), note_shard, wds.tarfile_to_samples(handler=tar_error)]
    if shuffle:
        stages.append(wds.shuffle(shuffle_buffer, initial=shuffle_buffer, rng=random.Random(f"{seed}/{epoch}")))
    batch = []
    for raw in wds.DataPipeline(*stages):
        try:
            sample = decode_sample(raw)
        except SampleError as exc:
            log.warning("skipping sample: %s", exc)
            stats.skipped.append((exc.url or "?", exc.key or "?", str(exc)))
            continue
        stats.samples += 1
        batch.append(sample)
        if len(batch) == batch_size:
            stats.batches += 1
            yield collate(batch)
            batch = []
    if batch and not drop_last:
        stats.batches += 1
        yield collate(batch)
