"""A run's shard set, listed, opened and judged in one call: what training (train/trainer.py) and its dry run
(train/plan.py) check before a weight is read.

`open_training_set` lists data.shards (and eval.shards whenever it is set: a validation set that names nothing is a
mistake even while eval.every_steps is 0), opens the training stream over it (its tar headers indexed, nothing
decoded), refuses a set smaller than one global batch and one the method cannot learn from (data/fitness.py), and
returns the stream with its steps per epoch and the tasks and embodiments of the provenance survey it judged.
"""

from __future__ import annotations

from dataclasses import dataclass

from core import distributed as dist_utils
from core.config import Config
from core.config_io import ConfigError
from data import fitness, provenance
from data.shards import list_shards
from data.stream import ShardStream


@dataclass
class TrainingSet:
    stream: ShardStream
    steps_per_epoch: float  # optimizer steps per epoch
    tasks: set[str]  # of the clips surveyed (the survey judged): whether a contrastive loss has negatives
    embodiments: set[str]


def global_batch(cfg: Config, world: int) -> int:
    return cfg.data.batch_size * world * cfg.train.grad_accum


def _listed(key: str, pattern: str) -> list[str]:
    try:
        return list_shards(pattern)
    except FileNotFoundError as e:
        raise ConfigError(f"{key}: {e}") from None


def run_shards(cfg: Config) -> list[str]:
    """The training shards; the held-out ones are checked too whenever eval.shards is set."""
    shards = _listed("data.shards", cfg.data.shards)
    if cfg.eval.shards is not None:
        _listed("eval.shards", cfg.eval.shards)
    return shards


def check_samples(cfg: Config, world: int, samples: int) -> float:
    """Refuse a shard set smaller than one global batch; return optimizer steps per epoch (data/stream.py: each
    epoch reads the largest multiple of batch x world samples; accumulation spans epochs)."""
    batch = global_batch(cfg, world)
    if samples < batch:
        raise ConfigError(
            f"data.shards: {cfg.data.shards} holds {samples} samples, fewer than one global batch of {batch} "
            f"(data.batch_size {cfg.data.batch_size} x {world} processes x train.grad_accum {cfg.train.grad_accum})")
    per_rank_batches = samples // (cfg.data.batch_size * world)
    return per_rank_batches / cfg.train.grad_accum


def check_shard_fitness(cfg: Config, urls: list[str], indexes: dict) -> provenance.Survey:
    """Refuse a shard set the method cannot learn from (data/fitness.py: all-ones or empty agent masks, no object
    trajectories, one image per embodiment) unless data.allow_departures names it, in one line naming the fix;
    what it names is said as a warning (rank 0). Returns the survey it judged."""
    found = provenance.survey(urls, indexes=indexes)
    fitness.judge(fitness.found(found), "train", cfg.data.allow_departures).enforce(
        f"data.shards: {cfg.data.shards}", error=ConfigError, say=dist_utils.rank() == 0)
    return found


def open_training_set(cfg: Config, world: int, *, rank: int = 0) -> TrainingSet:
    """The run's shard set as rank `rank` of `world` streams it, refused (ConfigError) where it does not fit."""
    d = cfg.data
    stream = ShardStream(
        run_shards(cfg), batch_size=d.batch_size, seed=cfg.train.seed, num_frames=d.num_frames, height=d.height,
        width=d.width, fps=d.fps, rank=rank, world_size=world, num_workers=d.num_workers, shuffle=d.shuffle,
        chunk_size=d.chunk_size, max_bad_fraction=d.max_bad_fraction, mask_kind=d.mask,
    )
    steps_per_epoch = check_samples(cfg, world, sum(stream.counts))
    found = check_shard_fitness(cfg, stream.urls, stream.indexes)
    return TrainingSet(stream, steps_per_epoch, {f.task for f in found.all()}, set(found.per_embodiment))
