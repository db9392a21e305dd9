"""A simple one-pass reader for tools and tests: `iter_batches`, one epoch of collated batches.

Training reads through data/stream.py (rank/worker split, exact resume); `iter_batches` here is a
plain single-process pass over a shard set (listed by data.shards, batched by data.collate).

Deterministic for a given (seed, epoch): the shard order and the shuffle buffer are both seeded.
Bad samples are skipped, logged with their shard and key, and counted in `ReaderStats`; they never
stop a run. (No mid-epoch resume and no rank/worker splitting here: that is the streaming loader's job.)
"""

from __future__ import annotations

import logging
import random
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import webdataset as wds

from data.collate import collate
from data.schema import SampleError, decode_sample
from data.shards import list_shards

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
