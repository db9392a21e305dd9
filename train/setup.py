"""What a run settles before its first step: the device, the parallelism, the run directory.

The model, optimizers and objective of a run are built by `training_step` -- the same function the
benchmark (bench/train.py) builds its step with, so that it times what training runs.
"""

from __future__ import annotations

import dataclasses
import os
import random
from pathlib import Path

import numpy as np
import torch
import yaml

from core import distributed as dist_utils
from checkpoints import state as ckpt
from core.config import LOCATION, PREDATING, RESUMABLE_CHANGES, Config
from core.config_io import ConfigError, config_hash, dump_yaml, to_dict
from core.lock import Busy, FolderLock
from data.shards import list_shards
from model import build, parallelize
from model.conditioned import ConditionedVACE
from model.frozen import FrozenModels
from train.objective import Objective
from train.optim import main_optimizer
from train.step import TrainStep


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def use_cpu(cfg: Config) -> bool:
    return cfg.train.device == "cpu" or (cfg.train.device == "auto" and not torch.cuda.is_available())


def choose_parallelism(cfg: Config, world: int, *, deepspeed_launch: bool = False) -> str:
    """fsdp | deepspeed | single for `train.parallelism` and this launch; refuses batch sizes and process
    counts that do not fit the config."""
    parallelism = cfg.train.parallelism
    if parallelism == "auto":
        parallelism = "deepspeed" if deepspeed_launch else "fsdp" if world > 1 else "single"
    if parallelism == "single" and world > 1:
        raise ConfigError(f"train.parallelism: single, but {world} processes were launched")
    if parallelism == "deepspeed" and cfg.train.grad_accum != 1:
        raise ConfigError("train.grad_accum: the DeepSpeed path steps once per micro-batch (set 1 and raise "
                          "data.batch_size, or use FSDP2 for gradient accumulation)")
    batch = global_batch(cfg, world)
    if cfg.data.global_batch_size is not None and cfg.data.global_batch_size != batch:
        raise ConfigError(
            f"data.global_batch_size: {cfg.data.global_batch_size} != data.batch_size {cfg.data.batch_size} x "
            f"{world} processes x train.grad_accum {cfg.train.grad_accum} = {batch}"
        )
    return parallelism


def check_devices(cfg: Config, *, local_processes: int, visible_gpus: int) -> None:
    """A CUDA run needs one GPU per process on each node: refuse more processes than this node's visible GPUs.
    (With none visible a CUDA run is refused by the trainer; a dry run on a login node only notes it.)"""
    cuda = cfg.train.device == "cuda" or (cfg.train.device == "auto" and visible_gpus > 0)
    if cuda and visible_gpus and local_processes > visible_gpus:
        raise ConfigError(
            f"train.device: {cfg.train.device}, but {local_processes} processes were launched on this node and it has "
            f"{visible_gpus} visible GPU{'s' * (visible_gpus > 1)} (CUDA_VISIBLE_DEVICES="
            f"{os.environ.get('CUDA_VISIBLE_DEVICES', 'unset')}); launch at most {visible_gpus} processes per node")


def _listed(key: str, pattern: str) -> list[str]:
    try:
        return list_shards(pattern)
    except FileNotFoundError as e:
        raise ConfigError(f"{key}: {e}") from None


def run_shards(cfg: Config) -> list[str]:
    """The training shards; the held-out ones are checked too whenever eval.shards is set (a validation set that
    names nothing is a mistake even while eval.every_steps is 0)."""
    shards = _listed("data.shards", cfg.data.shards)
    if cfg.eval.shards is not None:
        _listed("eval.shards", cfg.eval.shards)
    return shards


def global_batch(cfg: Config, world: int) -> int:
    return cfg.data.batch_size * world * cfg.train.grad_accum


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


def run_dir_of(cfg: Config) -> Path:
    return Path(cfg.train.output_dir or Path("runs") / cfg.train.name)


def run_identity(cfg: Config) -> str:
    """The config hash a checkpoint must match to be resumed: what the run is, not where it sits."""
    return config_hash(cfg, exclude=RESUMABLE_CHANGES + LOCATION)


def _checkpoint_config(path: Path) -> dict:
    try:
        config = yaml.safe_load((path / "config.yaml").read_text())
    except (OSError, yaml.YAMLError):
        return {}
    return config if isinstance(config, dict) else {}


def legacy_identity(cfg: Config, path: Path) -> str:
    """The hash an identity-version-1 checkpoint was written with, had this config run where it ran (its own
    train.output_dir and train.name, from its config.yaml)."""
    theirs = _checkpoint_config(path).get("train") or {}
    train = dataclasses.replace(cfg.train, output_dir=theirs.get("output_dir"), name=theirs.get("name", cfg.train.name))
    return config_hash(dataclasses.replace(cfg, train=train), exclude=RESUMABLE_CHANGES)


def _flat(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict) and value:
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def predating_identity(cfg: Config, path: Path) -> str | None:
    """The hash a checkpoint written before some keys of core.config.PREDATING existed would match: this config's
    hash without those keys, when each holds the value that behaves as before; None when none is absent there or
    one holds another value."""
    theirs = _flat(_checkpoint_config(path))
    absent = [k for k in PREDATING if theirs and k not in theirs]
    ours = _flat(to_dict(cfg))
    if not absent or any(ours.get(k) != PREDATING[k] for k in absent):
        return None
    return config_hash(cfg, exclude=RESUMABLE_CHANGES + LOCATION + tuple(absent))


def identity_diff(cfg: Config, path: Path) -> str:
    """`; it differs in optim.lr (0.0005 here, 0.001 there): set them back to continue it` for a refused
    checkpoint, from its config.yaml ("" when that cannot be read)."""
    theirs = _checkpoint_config(path)
    if not theirs:
        return ""
    ours, theirs = _flat(to_dict(cfg)), _flat(theirs)
    free = RESUMABLE_CHANGES + LOCATION
    keys = sorted(k for k in ours.keys() | theirs.keys()
                  if ours.get(k) != theirs.get(k) and not any(k == f or k.startswith(f + ".") for f in free))
    if not keys:
        return ""
    def one(k: str) -> str:
        if k in theirs:
            return f"{k} ({ours.get(k)!r} here, {theirs.get(k)!r} there)"
        before = f"; {k}={PREDATING[k]} behaves as it did" if k in PREDATING else ""
        return f"{k} ({ours.get(k)!r} here; the checkpoint predates the key{before})"

    shown = ", ".join(one(k) for k in keys[:4])
    more = f" and {len(keys) - 4} more" if len(keys) > 4 else ""
    return f"; it differs in {shown}{more}: set them back to continue it"


def lock_run_dir(run_dir: Path, device: torch.device) -> FolderLock | None:
    """Rank 0 takes the run directory's lock (core/lock.py); every rank refuses the run when it is held."""
    lock, holder = None, None
    if dist_utils.rank() == 0:
        try:
            lock = FolderLock(run_dir).acquire()
        except Busy as e:
            holder = str(e)
    if dist_utils.any_true_each([holder is not None], device)[0]:
        if lock is not None:
            lock.release()
        raise ConfigError(f"train.output_dir: {run_dir} is in use by another run ({holder or 'see rank 0'}); wait for "
                          "it to end or stop it, or choose another train.output_dir")
    return lock


def resume_point(cfg: Config, run_dir: Path, identity: str) -> tuple[Path | None, str | None]:
    """(the checkpoint to load, the checkpoint of another run this one was seeded from) for train.resume.

    train.resume=PATH outside the run directory seeds a new one: it must hold no checkpoints yet, except those
    of this very seeding (a requeued or restarted job, which continues from its own newest)."""
    check = dict(legacy_hash=lambda p: legacy_identity(cfg, p), explain=lambda p: identity_diff(cfg, p),
                 predating_hash=lambda p: predating_identity(cfg, p))
    resume, own = cfg.train.resume, ckpt.complete_checkpoints(run_dir)
    if resume in ("auto", "never"):
        path = ckpt.find_resume(run_dir, resume, identity, **check)
        if path is None and own:
            raise ConfigError(
                f"train.resume: {resume}, but {run_dir} holds checkpoints of an earlier run; a fresh run there would mix "
                "with them: resume it (train.resume=auto), remove them, or choose another train.output_dir")
        seeded = ckpt.read_meta(path).get("seeded_from") if path is not None else None
        return path, seeded
    given = Path(resume)
    if given.resolve().parent == ckpt.root(run_dir).resolve():  # one of this run's own checkpoints
        path = ckpt.find_resume(run_dir, resume, identity, **check)
        return path, ckpt.read_meta(path).get("seeded_from")
    seed = str(given.resolve())
    if own:
        newest = own[-1].path
        if ckpt.read_meta(newest).get("seeded_from") != seed:
            raise ConfigError(
                f"train.resume: {resume} would seed {run_dir}, which holds checkpoints already (not seeded from it); "
                "choose a new, empty train.output_dir, or resume this one with train.resume=auto")
        if dist_utils.rank() == 0:
            print(f"train.resume: {resume} seeded this run; continuing from its own newest checkpoint {newest}", flush=True)
        return ckpt.find_resume(run_dir, "auto", identity, **check), seed
    return ckpt.find_resume(run_dir, resume, identity, **check), seed


def prepare_run_dir(cfg: Config, run_dir: Path, *, fresh: bool) -> None:
    """Rank 0 writes the resolved config; a fresh run removes the records of an earlier attempt (collective)."""
    if dist_utils.rank() == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
        dump_yaml(cfg, run_dir / "config.yaml")
        if fresh:
            for old in [run_dir / "metrics.jsonl", *run_dir.glob("keys-rank-*.jsonl")]:
                old.unlink(missing_ok=True)
    dist_utils.barrier()


def training_step(cfg: Config, model: ConditionedVACE, frozen: FrozenModels, device: torch.device, *,
                  parallelism: str = "single", accelerator=None) -> TrainStep:
    """The step of a run around a built model: parallelism applied (activation checkpointing -> compile ->
    FSDP2), the main AdamW and its schedule (DeepSpeed wraps both), the objective with its CLUB estimator."""
    bf16_compute = device.type == "cuda" and cfg.model.backbone_dtype == "bfloat16"
    parallelize.parallelize(model, cfg.model, device=device, fsdp=parallelism == "fsdp", bf16_compute=bf16_compute)
    objective = Objective(cfg, build.club_estimator(cfg.model, cfg.club), device=device)
    opt, sched = main_optimizer(model.trainable_named_parameters(), cfg.optim, total_steps=cfg.train.max_steps)
    engine = None
    if parallelism == "deepspeed":
        engine = parallelize.init_deepspeed(model, opt, cfg, accelerator)
    return TrainStep(cfg=cfg, model=model, frozen=frozen, objective=objective, opt=opt, sched=sched, device=device,
                     engine=engine)
