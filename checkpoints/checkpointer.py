"""A run's checkpoint lifecycle in one place: where it resumes from, when it saves, the one write in flight.

`resume_point(cfg, run_dir)` says, before anything is built, which checkpoint a run continues from (the rule of
checkpoints/resume.py), refuses one the run may not continue (train.max_steps below its step: a run does not go
back), and whether the run is finished (at train.max_steps, and the export of that step is written: relaunching it
trains nothing and rewrites nothing).

`Checkpointer`, built once from the run's parts (checkpoints/state.py `Parts`), its `checkpoint.*` settings and the
run directory, owns the rest: the cadence (`maybe_save(step, last=, due=)`: every checkpoint.every_steps, when a
timed one is `due()`, and the last one of an invocation, which is written before it returns), the one asynchronous
write in flight (finished before the next begins and by `finish()`), keep-last-K (checkpoint.keep: the oldest
complete ones are deleted once the new one is complete), an export beside every checkpoint
(checkpoint.export_every_save) and `load`.
"""

from __future__ import annotations

import contextlib
import datetime
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch.distributed as dist

from checkpoints import state as ckpt
from checkpoints.export import read_export_config
from checkpoints.resume import find_resume
from core import distributed as dist_utils
from core.config import CheckpointConfig, Config
from core.config_io import ConfigError


@dataclass
class ResumePoint:
    """Where a run starts: `path`, the checkpoint to load (None: a fresh run) at `step`; `seeded_from`, the checkpoint
    of another run this one was seeded from; `own`, whether `path` is of this run directory (a seeded run starts its
    own records, as a fresh one does); `finished`, what a finished run says (else None)."""

    path: Path | None
    seeded_from: str | None
    own: bool = False
    step: int = 0
    finished: str | None = None


def exported_step(export_dir: Path) -> int | None:
    """The step a complete export in `export_dir` was written at (its config.json training.num_steps), if it is one."""
    try:
        return int(read_export_config(export_dir)["training"]["num_steps"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _checkpoint(cfg: Config, run_dir: Path) -> tuple[Path | None, str | None]:
    """(the checkpoint to load, the checkpoint of another run this one was seeded from) for train.resume.

    train.resume=PATH outside the run directory seeds a new one: it must hold no checkpoints yet, except those
    of this very seeding (a requeued or restarted job, which continues from its own newest)."""
    resume, own = cfg.train.resume, ckpt.complete_checkpoints(run_dir)
    if resume in ("auto", "never"):
        path = find_resume(cfg, run_dir, resume)
        if path is None and own:
            raise ConfigError(
                f"train.resume: {resume}, but {run_dir} holds checkpoints of an earlier run; a fresh run there "
                "would mix "
                "with them: resume it (train.resume=auto), remove them, or choose another train.output_dir")
        return path, ckpt.read_meta(path).get("seeded_from") if path is not None else None
    given = Path(resume)
    if given.resolve().parent == ckpt.root(run_dir).resolve():  # one of this run's own checkpoints
        path = find_resume(cfg, run_dir, resume)
        return path, ckpt.read_meta(path).get("seeded_from")
    seed = str(given.resolve())
    if own:
        newest = own[-1].path
        if ckpt.read_meta(newest).get("seeded_from") != seed:
            raise ConfigError(
                f"train.resume: {resume} would seed {run_dir}, which holds checkpoints already (not seeded from it); "
                "choose a new, empty train.output_dir, or resume this one with train.resume=auto")
        if dist_utils.rank() == 0:
            print(f"train.resume: {resume} seeded this run; continuing from its own newest checkpoint {newest}",
                  flush=True)
        return find_resume(cfg, run_dir, "auto"), seed
    return find_resume(cfg, run_dir, resume), seed


def resume_point(cfg: Config, run_dir: Path) -> ResumePoint:
    """Where the run of `cfg` in `run_dir` starts (ConfigError / CheckpointError when it may not start there)."""
    path, seeded_from = _checkpoint(cfg, run_dir)
    if path is None:
        return ResumePoint(None, seeded_from)
    step, max_steps = ckpt.read_meta(path)["step"], cfg.train.max_steps
    if step > max_steps:
        raise ConfigError(f"train.max_steps: {max_steps}, but {path} is at step {step}: nothing to train and a "
                          f"run does not go back; raise train.max_steps above {step} to train on, or start a new run "
                          "in another train.output_dir")
    export, finished = run_dir / "export", None
    if step == max_steps and exported_step(export) == step:
        finished = (f"{run_dir}: finished at step {step} (train.max_steps {max_steps}): nothing to train, nothing "
                    f"rewritten; exported weights: {export} (raise train.max_steps to train on)")
    own = path.resolve().parent == ckpt.root(run_dir).resolve()
    return ResumePoint(path, seeded_from, own=own, step=step, finished=finished)


class Checkpointer:
    """The checkpoints of one run (see the module's docstring). `meta`, stored in every checkpoint beside its records;
    `config_yaml`, the resolved config a resuming run is compared with; `watch`, the rank's watchdog (a write is one
    long phase); `export(out_dir)`, what writes an export (checkpoint.export_every_save); `timeout_s`, the collective
    timeout of the asynchronous writer's own process group."""

    def __init__(self, parts: ckpt.Parts, settings: CheckpointConfig, run_dir: Path, *, meta: dict, config_yaml: str,
                 watch=None, export: Callable[[Path], Path] | None = None, timeout_s: float = 300.0):
        self.parts, self.settings, self.run_dir = parts, settings, Path(run_dir)
        self.meta, self.config_yaml, self.watch, self.export = meta, config_yaml, watch, export
        self.latest: Path | None = None  # the newest checkpoint this run wrote
        self._step: int | None = None  # its step
        self._write: ckpt.Write | None = None  # the last write, pending while its files are written in the background
        self._last_save = time.monotonic()
        self._async_group = None
        if settings.async_save and dist.is_available() and dist.is_initialized():  # async needs a process group
            self._async_group = dist.new_group(  # the writer thread's own collectives
                backend="gloo", timeout=datetime.timedelta(seconds=timeout_s))

    def due(self) -> bool:
        """Whether a timed checkpoint is due by this rank's clock (the step's agreement takes rank 0's)."""
        minutes = self.settings.every_minutes
        return minutes > 0 and time.monotonic() - self._last_save >= minutes * 60

    def restart_clock(self) -> None:
        """The timed cadence counts from now (the loop's start)."""
        self._last_save = time.monotonic()

    def maybe_save(self, step: int, *, last: bool = False, due: bool = False) -> Path | None:
        """Checkpoint `step` if it is `last` (written before this returns), a timed one is `due`, or it is a multiple of
        checkpoint.every_steps; returns its path, or None when none is written."""
        every = self.settings.every_steps
        if not (last or due or (every and step % every == 0)):
            return None
        return self.save(step, wait=last)

    def save(self, step: int, *, wait: bool = True) -> Path:
        """Checkpoint `step` (collective); with checkpoint.async_save and not `wait`, its files are written later."""
        with self._phase(f"checkpoint step-{step:08d}", step):
            self._finish()  # one write at a time
            self._write = ckpt.save(self.run_dir, step, self.parts, meta=self.meta, keep=self.settings.keep,
                                    config_yaml=self.config_yaml, async_group=None if wait else self._async_group)
            self.latest, self._step = self._write.path, step
            if self.settings.export_every_save and self.export is not None:
                self.export(self.run_dir / "exports" / self.latest.name)
        self._last_save = time.monotonic()
        return self.latest

    def finish(self) -> Path | None:
        """The write in flight completed (collective); returns the newest checkpoint this run wrote."""
        with self._phase("the last checkpoint write", self._step):
            self._finish()
        return self.latest

    def load(self, path: Path) -> dict:
        """Load checkpoint `path` into the parts; returns its meta."""
        return ckpt.load(path, self.parts)

    def _finish(self) -> None:
        if self._write is not None:
            self._write.finish()

    def _phase(self, what: str, step: int | None):
        return self.watch.phase(what, step=step) if self.watch is not None else contextlib.nullcontext()
