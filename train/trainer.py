"""The training loop, in one process or many (FSDP2 or DeepSpeed over accelerate's process group).

Data flows one way: shard stream -> batch -> the step (train/step.py: frozen features -> conditioned
model -> objective -> both optimizers) -> metrics / checkpoints / export. This file holds the run around
the step: building it (train/setup.py), resuming it, the loop and its stop policy (max_steps, preemption,
train.stop_after_steps, repeated non-finite steps), validation, checkpoints and the export.

A run that would train no step (resumed at train.max_steps with its export written) says so and changes
nothing (TrainResult.nothing_to_train); one whose train.max_steps is below its checkpoint's step is refused; a
refusal before the first step leaves a run directory it created behind as it found it (none).

Steps are numbered from 1: step N is the N-th optimizer step, and its metrics, media and validation are
logged as step N, the checkpoint after it is `step-N`, an export written then records N steps (wandb's step
too). A step whose loss or gradient is not finite on any rank is skipped on every rank, counted and logged
with the ranks that saw it; `train.max_nonfinite` in a row stop the run. In a run of several processes a
failing rank ends the whole job within the collective timeouts (core/watchdog.py, `comm.*`). Checkpoints
(checkpoints/state.py) hold the run's named
Stateful parts; where a run starts, when it saves and the write in flight are its checkpointer's
(checkpoints/checkpointer.py); `train.resume=auto` continues from the newest complete one. SIGUSR1/SIGTERM save
and stop at the next step boundary (train/preemption.py).
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from accelerate import Accelerator
from accelerate.utils import DistributedType, InitProcessGroupKwargs

from checkpoints import state as ckpt
from checkpoints.checkpointer import Checkpointer, resume_point
from checkpoints.export import trained_clip, write_export
from core import atomic
from core import distributed as dist_utils
from core import watchdog
from core.cli import UserError
from core.config import Config
from core.config_io import ConfigError, yaml_text
from data.training_set import open_training_set
from evaluation.validation import Validator
from model import build
from model import flops as flop_model
from train import setup, throughput
from train.metrics_log import MetricsLog
from train.preemption import PreemptionFlag
from train.progress import Progress


class TrainingError(UserError):
    """A run that cannot go on (repeated non-finite steps, data that does not fit the config). `collective`: every rank
    raises it at the same step, by the same agreement (its message names the ranks at fault)."""

    def __init__(self, message: str, *, collective: bool = False):
        super().__init__(message)
        self.collective = collective


def _step_of(record: str) -> float:
    """The step of one line of a run's JSON-lines records; a line cut short by a killed process is past any step."""
    try:
        return json.loads(record).get("step", 0)
    except ValueError:
        return float("inf")


@dataclass
class TrainResult:
    run_dir: Path
    export_dir: Path | None
    num_steps: int
    metrics: dict
    stopped_early: bool = False
    checkpoint: Path | None = None
    nothing_to_train: str | None = None  # the run was finished already: what was said, nothing rewritten


@dataclass
class Loop:
    """What the loop carries from one step to the next (Trainer.loop / Trainer.iteration)."""

    flag: PreemptionFlag
    progress: Progress
    log: MetricsLog
    start: int  # the step this invocation started at
    t_last: float  # perf_counter at the last log
    step_last: int  # the step of the last log
    metrics: dict = field(default_factory=dict)


@dataclass
class TrainState:
    """Stateful: the run's counters (a checkpoint record)."""

    step: int = 0
    samples_seen: int = 0
    skipped_steps: int = 0
    nonfinite_in_a_row: int = 0
    wandb_id: str | None = None

    def state_dict(self) -> dict:
        return asdict(self)

    def load_state_dict(self, state: dict) -> None:
        for key, value in state.items():
            setattr(self, key, value)


class Trainer:
    """One run: the step and its state, the stream, validation; `run()` trains to cfg.train.max_steps."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        setup.check_devices(cfg, local_processes=int(os.environ.get("LOCAL_WORLD_SIZE", 1)),
                            visible_gpus=torch.cuda.device_count() if torch.cuda.is_available() else 0)
        # The process group's collective timeout is comm.init_timeout_s until the first step is done, then
        # comm.train_timeout_s (core/watchdog.py).
        self.accelerator = Accelerator(cpu=setup.use_cpu(cfg), kwargs_handlers=[
            InitProcessGroupKwargs(timeout=datetime.timedelta(seconds=cfg.comm.init_timeout_s))])
        if cfg.train.device == "cuda" and self.accelerator.device.type != "cuda":
            raise ConfigError("train.device: cuda requested but no CUDA device is visible")
        self.device = self.accelerator.device
        self.rank, self.world = dist_utils.rank(), dist_utils.world_size()
        self.watch = watchdog.Watchdog(rank=self.rank, world=self.world, init_timeout_s=cfg.comm.init_timeout_s,
                                       train_timeout_s=cfg.comm.train_timeout_s,
                                       run_dir=setup.run_dir_of(cfg)).start()
        self.parallelism = setup.choose_parallelism(
            cfg, self.world, deepspeed_launch=self.accelerator.distributed_type == DistributedType.DEEPSPEED)
        self.run_dir = setup.run_dir_of(cfg)
        # The data is checked before the run directory is touched: a refusal leaves nothing there.
        data = open_training_set(cfg, self.world, rank=self.rank)
        self.stream = data.stream
        # What every batch leaves a loss without is said now; what some batch does, the first time it happens.
        self._unpaired_said = setup.unpaired_losses(cfg, self.world, data)
        self._say = lambda line: print(line, file=sys.stderr, flush=True)
        for line in self._unpaired_said.values():
            self._warn(line)
        created = not self.run_dir.exists()
        had_lock = (self.run_dir / "run.lock").exists()
        # One writer per run directory, taken before anything in it is touched; released by close().
        self._lock = setup.lock_run_dir(self.run_dir, self.device)
        try:
            self._build(cfg)
        except BaseException:
            self._undo(created, had_lock)
            raise

    def _undo(self, created: bool, had_lock: bool) -> None:
        """After a refusal before the first step: the run directory as it was found (none, if this run made it)."""
        if self.rank == 0 and self._lock is not None:
            if created:
                shutil.rmtree(self.run_dir, ignore_errors=True)
            elif not had_lock:
                (self.run_dir / "run.lock").unlink(missing_ok=True)  # while it is held: no one else holds this file
        self.close()

    def _build(self, cfg: Config) -> None:
        self.resume = resume_point(cfg, self.run_dir)
        self.seeded_from = self.resume.seeded_from
        if self.resume.finished:  # nothing built, nothing touched: run() says so
            return
        d = cfg.data
        self.validator = None
        if cfg.eval.shards and cfg.eval.every_steps:
            self.validator = Validator(cfg.eval.shards, max_clips=cfg.eval.max_clips, steps=cfg.eval.steps,
                                       num_frames=d.num_frames, height=d.height, width=d.width, fps=d.fps,
                                       seed=cfg.train.seed, swap_clips=cfg.eval.swap_clips, mask_kind=d.mask)
        setup.seed_everything(cfg.train.seed)
        # Precomputed shards carry the frozen encoders' outputs: then only the backbone is loaded.
        encoders = self.stream.kind != "precomputed" or self.validator is not None  # validation reads raw clips
        model, frozen = build.build(cfg.model, self.device, encoders=encoders)
        self.stepper = setup.training_step(cfg, model, frozen, self.device, parallelism=self.parallelism,
                                           accelerator=self.accelerator)
        # Once the model is built: nothing to refuse after. A seeded run starts its own records, as a fresh one does.
        setup.prepare_run_dir(cfg, self.run_dir, fresh=not self.resume.own)
        if cfg.train.record_keys:
            self.stepper.on_batch = self._record_keys
        # Noise and sigmas are drawn per sample from (seed, step, index in the global batch): the same for any
        # split of the global batch over ranks, and reproduced exactly on resume. The global RNGs (anything
        # else random) are reseeded per rank and checkpointed.
        setup.seed_rank(cfg.train.seed, self.rank)
        self.peak_tflops = cfg.train.peak_tflops or (
            flop_model.peak_tflops_of(torch.cuda.get_device_name(self.device)) if self.device.type == "cuda" else None
        )
        self.state = TrainState()
        self.checkpointer = Checkpointer(self.checkpoint_parts(), cfg.checkpoint, self.run_dir,
                                         meta=dict(seeded_from=self.seeded_from), config_yaml=yaml_text(cfg),
                                         watch=self.watch, export=self.export, timeout_s=cfg.comm.init_timeout_s)
        if self.resume.path is not None:
            self._load(self.resume.path)
            if self.resume.own:
                self._trim_records()

    def close(self) -> None:
        """Frees the run directory for the next run (run() does, at its end)."""
        if self._lock is not None:
            self._lock.release()

    # ------------------------------------------------------------------ parts of the step, for readers and tests
    @property
    def model(self):
        return self.stepper.model

    @property
    def frozen(self):
        return self.stepper.frozen

    @property
    def club(self):
        return self.stepper.objective.club

    @property
    def step(self) -> int:
        return self.state.step

    @step.setter
    def step(self, value: int) -> None:
        self.state.step = value

    @property
    def num_skipped(self) -> int:
        return self.state.skipped_steps

    @property
    def num_nonfinite(self) -> int:
        return self.state.nonfinite_in_a_row

    # ------------------------------------------------------------------ state
    def checkpoint_parts(self) -> ckpt.Parts:
        """The run's named Stateful parts: what a checkpoint holds and a resume restores (the model and its optimizer
        as its backend keeps them, train/backend.py)."""
        s = self.stepper
        tensors = {**s.backend.tensors(), ckpt.OBJECTIVE: s.objective}
        records = {ckpt.SCHEDULE: s.sched, ckpt.STREAM: self.stream, ckpt.TRAIN_STATE: self.state}
        return ckpt.Parts(tensors=tensors, records=records, native=s.backend.native())

    def _load(self, path: Path) -> None:
        meta = self.checkpointer.load(path)
        if meta["world_size"] != self.world:  # global RNG states could not be restored: derive them from the step
            setup.seed_rank(self.cfg.train.seed, self.rank, self.step)
        if self.rank == 0:
            seeded = f" into a new run directory, {self.run_dir}" if self.seeded_from == str(path.resolve()) else ""
            print(f"resumed from {path} at step {self.step}{seeded}", flush=True)

    def _trim_records(self) -> None:
        """A run that resumes at step N after it was stopped later than its checkpoint (killed, a rank failed) drops
        its records of the steps after N, which it trains again: each step is recorded once."""
        paths = [self.run_dir / f"keys-rank-{self.rank}.jsonl"] + ([self.run_dir / "metrics.jsonl"] if self.rank == 0
                                                                      else [])
        for path in paths:
            if not path.is_file():
                continue
            lines = path.read_text().splitlines(keepends=True)
            kept = [line for line in lines if _step_of(line) <= self.step]
            if len(kept) != len(lines):
                atomic.write_text(path, "".join(kept))

    def export(self, out_dir: Path) -> Path:
        with self.watch.phase(f"export to {out_dir}", step=self.step):
            return self._export(out_dir)

    def _export(self, out_dir: Path) -> Path:
        s = self.stepper
        weights = s.backend.full_weights()  # a collective under FSDP2
        if self.rank == 0:
            write_export(
                out_dir, model=s.model, club=s.objective.club, weights=weights,
                model_config=self.cfg.model, club_config=self.cfg.club, sampler=self.cfg.sampler,
                clip=trained_clip(self.cfg.data),
                training=dict(num_steps=self.step, skipped_steps=self.num_skipped, run_dir=os.fspath(self.run_dir),
                              world_size=self.world, seeded_from=self.seeded_from),
            )
        dist_utils.barrier()
        return out_dir

    # ------------------------------------------------------------------ the step
    def _warn(self, line: str) -> None:
        if self.rank == 0:
            self._say(f"warning: {line}")

    def _unpaired(self, names: tuple[str, ...]) -> None:
        """Say, the first time, which loss this step's batches left without pairs (train.objective.UNPAIRED)."""
        lc, batch = self.cfg.loss, self.cfg.data.batch_size * self.world
        on = {space: loss for loss, weight, space in setup.PAIRED_LOSSES if getattr(lc, weight) > 0}
        if "batches_of_one_clip" in names:  # one clip has neither a positive nor a negative: said as one
            names = ("batches_of_one_clip",)
        for name in names:
            if name in self._unpaired_said:
                continue
            if name == "batches_of_one_clip":
                line = f"a batch of 1 clip: {', '.join(on.values())} have no pairs and are 0" if on else None
            else:
                space = name.rsplit("_", 1)[1]
                loss, what = on.get(space), "a task" if space == "task" else "an embodiment"
                line = None if loss is None else (
                    f"no two clips of a batch ({batch} over all ranks) share {what}: {loss} has no positive pair and "
                    "is 0" if "positive" in name else
                    f"every clip of a batch ({batch} over all ranks) is of one {what.split()[1]}: {loss} has no "
                    "negative and gives no gradient")
            self._unpaired_said[name] = line
            if line is not None:
                self._warn(f"step {self.step}: {line} (said once; the share of such batches is logged as {name})")

    def train_step(self, batches) -> dict:
        """One optimizer step of both optimizers (train/step.py) and its stop policy; returns its metrics. The step's
        number is self.step + 1 (the loop counts it done afterwards)."""
        self.watch.step_phase(self.step + 1, "step")
        metrics = self.stepper(batches, self.step)
        self._unpaired(metrics.pop("unpaired", ()))
        if metrics["applied"]:
            self.state.nonfinite_in_a_row = 0
            return metrics
        self.state.nonfinite_in_a_row += 1
        self.state.skipped_steps += 1
        n, limit = self.num_nonfinite, self.cfg.train.max_nonfinite
        agreement = metrics["agreement"]
        # The ranks whose own samples' loss was not finite (else every rank's: the gradient or a global term).
        ranks = [r for r, ok in enumerate(agreement.per_rank["own_finite"]) if not ok] or agreement.nonfinite_ranks
        where = f"rank{'s' * (len(ranks) > 1)} {', '.join(map(str, ranks))} of {self.world}" if self.world > 1 else ""
        if self.rank == 0:
            print(f"step {self.step + 1}: non-finite loss or gradient{' on ' + where if where else ''}, step skipped"
                  f"{' on all ranks' if where else ''} ({n} in a row)", flush=True)
        if n >= limit:
            raise TrainingError(f"{where + ': ' if where else ''}non-finite loss or gradient in {n} consecutive "
                                f"step{'s' * (n > 1)} (the last: step "
                                f"{self.step + 1}; train.max_nonfinite={limit}); lower optim.lr or check the data",
                                collective=True)
        return metrics

    def _record_keys(self, batch: dict, step: int, micro: int) -> None:
        """`step` is the step's index (from 0, as the stepper counts); recorded by its number (from 1)."""
        with (self.run_dir / f"keys-rank-{self.rank}.jsonl").open("a") as f:
            f.write(json.dumps(dict(step=step + 1, micro=micro, keys=batch["key"])) + "\n")

    # ------------------------------------------------------------------ the loop
    def run(self, preemption: PreemptionFlag | None = None) -> TrainResult:
        """Train to cfg.train.max_steps; `preemption`, a flag installed earlier (train/main.py installs one at
        start-up, so a signal during model loading is not lost), or one installed for the loop."""
        try:
            return self._run(preemption)
        finally:
            self.close()

    def _run(self, preemption: PreemptionFlag | None) -> TrainResult:
        if self.resume.finished:  # its export as it stands
            return TrainResult(run_dir=self.run_dir, export_dir=self.run_dir / "export", num_steps=self.resume.step,
                               metrics={}, nothing_to_train=self.resume.finished)
        with contextlib.ExitStack() as stack:
            flag = preemption if preemption is not None else stack.enter_context(PreemptionFlag())
            progress = Progress(total=self.cfg.train.max_steps, initial=self.step,
                                enabled=self.rank == 0 and self.cfg.logging.progress)
            self._say = progress.write  # above the progress bar
            log = MetricsLog(self.run_dir, self.cfg, enabled=self.rank == 0, resume_id=self.state.wandb_id,
                             echo=progress.write)
            self.state.wandb_id = self.state.wandb_id or log.run_id
            with self._closing(log, progress):  # the bar ends before any error is shown
                stopped, metrics = self._loop(flag, progress, log)
        export_dir = None
        if self.rank == 0:  # a failure of an earlier attempt is behind it now (core/watchdog.py wrote the record)
            (self.run_dir / "failed.json").unlink(missing_ok=True)
        if not stopped:
            if self.rank == 0:
                (self.run_dir / "preempted.json").unlink(missing_ok=True)
            export_dir = self.export(self.run_dir / "export")
        return TrainResult(run_dir=self.run_dir, export_dir=export_dir, num_steps=self.step, metrics=metrics,
                           stopped_early=stopped, checkpoint=self.checkpointer.latest)

    @contextlib.contextmanager
    def _closing(self, *things):
        """Close `things` at the end of the block, however it ends, as one long phase: wandb's finish may upload
        for a while on rank 0 (the other ranks wait for it at the export, within comm.init_timeout_s)."""
        failing = True
        try:
            yield
            failing = False
        finally:
            with self.watch.phase("closing the logs", failing=failing):
                for thing in things:
                    thing.close()

    def _loop(self, flag: PreemptionFlag, progress: Progress, log: MetricsLog) -> tuple[bool, dict]:
        """(stopped early, the last logged metrics); every rank runs the same steps."""
        n = sum(p.numel() for p in self.stepper.params)  # a DTensor's numel is its global size
        if self.rank == 0:
            progress.write(f"run directory: {self.run_dir}  trainable parameters: {n:,}  device: {self.device}  "
                           f"processes: {self.world} ({self.parallelism})")
        batches = iter(self.stream)
        loop = self.loop(flag, progress, log)
        try:
            while self.step < self.cfg.train.max_steps:
                if self.iteration(loop, batches):
                    return True, loop.metrics
        finally:
            self.stepper.loop = None
        self.checkpointer.finish()
        return False, loop.metrics

    def loop(self, flag: PreemptionFlag, progress: Progress, log: MetricsLog) -> "Loop":
        """The loop's state, for `iteration` (bench/audit.py audits one iteration of it)."""
        self.model.train()
        self.stepper.stats.data_wait_s = 0.0
        self.checkpointer.restart_clock()
        self.stepper.loop = lambda: self._loop_values(flag)  # the loop's part of the step's one agreement
        return Loop(flag=flag, progress=progress, log=log, start=self.step, t_last=time.perf_counter(),
                    step_last=self.step)

    def iteration(self, loop: "Loop", batches) -> bool:
        """One step of the loop and what follows it (logs, validation, checkpoint, stop); True: stop here."""
        cfg = self.cfg
        step_metrics = self.train_step(batches)
        self.step += 1
        step = self.step
        if step == loop.start + 1:
            self.watch.train_timeouts()  # after the first step: comm.train_timeout_s
        if step % cfg.logging.every == 0 or step == cfg.train.max_steps:
            now = time.perf_counter()
            loop.metrics = self._log_metrics(step_metrics, elapsed_s=now - loop.t_last, steps=step - loop.step_last)
            loop.t_last, loop.step_last = now, step
            loop.log.log(step, loop.metrics)
            loop.progress.update(step, loss=loop.metrics["loss"], samples_per_s=loop.metrics["samples_per_s"])
        else:
            loop.progress.update(step)
        if self.validator is not None and step % cfg.eval.every_steps == 0:
            loop.t_last += self._validate(step, loop.log)  # validation time is not training throughput
        flags = step_metrics["agreement"].flags  # agreed in the step: a signal on any rank, rank 0's clock
        preempted = flags["preempted"]
        stop_here = cfg.train.stop_after_steps is not None and step - loop.start >= cfg.train.stop_after_steps
        self.state.samples_seen = step * cfg.data.batch_size * self.world * cfg.train.grad_accum
        self.checkpointer.maybe_save(step, last=preempted or stop_here or step == cfg.train.max_steps,
                                     due=flags["time_due"])
        if preempted or (stop_here and step < cfg.train.max_steps):
            reason = f"signal {loop.flag.signal}" if preempted else "train.stop_after_steps"
            self._stopped(reason, loop.progress)
            return True
        return False

    def _loop_values(self, flag: PreemptionFlag) -> tuple[dict, dict, dict]:
        """This rank's flags and scalars for the step's agreement (train/step.py): a preemption signal, whether a
        timed checkpoint is due (rank 0's clock decides), the data wait, the gates, peak memory."""
        time_due = self.rank == 0 and self.checkpointer.due()
        means = dict(data_wait_s=self.stepper.stats.data_wait_s, **throughput.gate_sums(self.model))
        return (dict(preempted=flag.requested, time_due=time_due), means,
                dict(peak_memory_gib=throughput.peak_memory_gib(self.device)))

    def _stopped(self, reason: str, progress: Progress) -> None:
        checkpoint = self.checkpointer.finish()
        if self.rank == 0:
            (self.run_dir / "preempted.json").write_text(json.dumps(
                dict(step=self.step, checkpoint=str(checkpoint), reason=reason)))
            progress.write(f"stopped at step {self.step} ({reason}); checkpoint: {checkpoint}")

    def _log_metrics(self, step_metrics: dict, *, elapsed_s: float, steps: int) -> dict[str, float]:
        metrics = throughput.step_metrics(step_metrics, self.stepper, elapsed_s=elapsed_s, steps=steps,
                                          peak_tflops=self.peak_tflops)
        metrics.update(skipped_steps=self.num_skipped, epoch=self.stream.epoch, bad_samples=self.stream.stats.bad,
                       bad_shards=self.stream.stats.bad_shards)
        return metrics

    def _validate(self, step: int, log: MetricsLog) -> float:
        """Validation on the held-out set at this step (a collective); returns the seconds it took."""
        e, t0 = self.cfg.eval, time.perf_counter()
        with self.watch.phase("validation", step=step):
            val = self.validator.run(self.model, self.frozen, self.club, self.device, videos=e.videos, plots=e.plots,
                                     media_dir=self.run_dir / "media" / f"step-{step:08d}", fps=self.cfg.data.fps)
        log.log(step, val.metrics)
        log.log_media(step, {f"val/{k}": v for k, v in val.images.items()},
                      {f"val/{k}": v for k, v in val.videos.items()})
        return time.perf_counter() - t0


def train(cfg: Config, preemption: PreemptionFlag | None = None) -> TrainResult:
    """Train `cfg`'s run to train.max_steps; a run finished already returns its export untouched (`nothing_to_train`
    says so)."""
    return Trainer(cfg).run(preemption)
