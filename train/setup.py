"""What a run settles before its first step: the device, the parallelism, the run directory.

The model, optimizers and objective of a run are built by `training_step` -- the same function the
benchmark (bench/train.py) builds its step with, so that it times what training runs.
"""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import torch

from core import distributed as dist_utils
from core.config import Config
from core.config_io import ConfigError, dump_yaml
from core.lock import Busy, FolderLock
from data.training_set import TrainingSet, global_batch
from model import build, parallelize
from model.conditioned import ConditionedVACE
from model.frozen import FrozenModels
from train import backend
from train.objective import Objective
from train.optim import main_optimizer
from train.step import TrainStep


def seed_everything(seed: int) -> None:
    """The same on every rank: identical initial weights."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def seed_rank(seed: int, rank: int, step: int = 0) -> None:
    """The global torch RNG of one rank from the step on (anything random but the per-sample noise and sigmas,
    which are drawn from (seed, step, index in the global batch)): reseeded per rank once the model is built, and
    derived from the step where a checkpoint could not restore it (resumed on another number of ranks)."""
    torch.manual_seed(seed * 1_000_003 + rank + 7919 * step)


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


# The losses that need pairs in a batch (the contrastive ones gathered over the ranks, the bound over its pairs), the
# weight that turns each on, and the label its pairs share.
PAIRED_LOSSES = (("L_task_contrast", "lambda_task", "task"), ("L_emb_contrast", "lambda_emb", "emb"),
                 ("L_disentangle", "lambda_dis", None))


def unpaired_losses(cfg: Config, world: int, data: TrainingSet) -> dict[str, str]:
    """Before the first step, what every batch of the run will leave without pairs, {train.objective.UNPAIRED
    name: one line}: a micro-batch of one clip over all ranks (every loss that needs pairs is 0), or a set of one
    task or one embodiment (its contrastive loss has no negative in any batch). Only the losses that are on."""
    on = [name for name, weight, _ in PAIRED_LOSSES if getattr(cfg.loss, weight) > 0]
    batch = cfg.data.batch_size * world
    if not on:
        return {}
    if batch == 1:
        return {"batches_of_one_clip": (
            f"data.batch_size {cfg.data.batch_size} x {world} process{'es' * (world > 1)}: every batch is 1 clip, so "
            f"{', '.join(on)} have no pairs and are 0 at every step (the model learns from flow matching alone); "
            "raise data.batch_size to at least 2")}
    out = {}
    labels = {"task": data.tasks, "emb": data.embodiments}
    for name, _, space in PAIRED_LOSSES:
        if space is not None and name in on and len(labels[space]) == 1:
            what = "task" if space == "task" else "embodiment"
            out[f"batches_without_negative_{space}"] = (
                f"data.shards: every clip surveyed is of one {what} ({next(iter(labels[space]))}): {name} has no "
                "negative in any batch and gives no gradient")
    return out


def run_dir_of(cfg: Config) -> Path:
    return Path(cfg.train.output_dir or Path("runs") / cfg.train.name)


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
    FSDP2), the main AdamW and its schedule with the backend that steps them (train/backend.py: a DeepSpeed engine
    wraps both), the objective with its CLUB estimator."""
    bf16_compute = device.type == "cuda" and cfg.model.backbone_dtype == "bfloat16"
    parallelize.parallelize(model, cfg.model, device=device, fsdp=parallelism == "fsdp", bf16_compute=bf16_compute)
    named = model.trainable_named_parameters()
    club = build.club_estimator(cfg.model, cfg.club).to(device)
    dist_utils.broadcast_module(club)  # replicated: identical on every rank
    objective = Objective(cfg, club, device=device)
    opt, sched = main_optimizer(named, cfg.optim, total_steps=cfg.train.max_steps)
    return TrainStep(cfg=cfg, model=model, frozen=frozen, objective=objective, opt=opt, sched=sched, device=device,
                     backend=backend.make(cfg, model, opt, parallelism=parallelism, accelerator=accelerator))
