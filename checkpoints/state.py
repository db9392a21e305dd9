"""Training checkpoints: a dict of named Stateful parts, written so that a reader never sees half.

A checkpoint holds `Parts`: named objects with `state_dict()` / `load_state_dict()` (torchtitan's
Stateful), in two kinds. `tensors` (the trainable weights, the main optimizer, the objective with its
CLUB estimator, its AdamW and schedule) go through torch.distributed.checkpoint, sharded where they are
and loadable on any number of ranks; `records` (the main LR schedule, the data stream's position on every
rank, the step and counters) are small JSON states rank 0 writes into meta.json. Adding state to a run is
one more entry in one of them.

    <run>/checkpoints/step-00000040/
        dcp/             torch.distributed.checkpoint: one key per tensor part
        rng-rank-00000.pt  one per rank: python, numpy, torch (CPU and CUDA) RNG states
                         (torch.save of tensors, ints and lists: weights_only loads it)
        meta.json        the records, the world size, the format; written last
        config.yaml      the resolved config (what checkpoints/resume.py compares a resuming run with)
    <run>/checkpoints/latest   the name of the newest complete checkpoint, updated after it is complete

Every rank writes into `step-N.tmp/`; when all are done rank 0 writes meta.json and renames the directory,
then updates `latest`, then deletes the oldest complete checkpoints beyond `keep` (never before the new
one is complete). A directory without meta.json, or still named *.tmp, is incomplete and never loaded;
whether a run may continue one is checkpoints/resume.py's rule.

A checkpoint that cannot be written (a full disk: torch reports it as `unexpected pos ...`, DCP as an OSError)
is a `CheckpointWriteError` (the environment's failure, exit status 1) naming the checkpoint, the cause, the
space left on its disk against the size of the previous checkpoint, and the newest complete checkpoint, which
stays the newest: its `*.tmp` is removed, nothing older is deleted.
"""

from __future__ import annotations

import contextlib
import errno
import json
import random
import re
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
import torch.distributed.checkpoint as dcp
from torch.distributed.checkpoint.api import CheckpointException
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_optimizer_state_dict,
    set_model_state_dict,
    set_optimizer_state_dict,
)

from core import atomic
from core import distributed as dist_utils
from core import watchdog
from core.cli import EnvironmentFailure, UserError, one_line

FORMAT = "xembody-checkpoint"
FORMAT_VERSION = 2
_NAME = re.compile(r"^step-(\d{8})$")

# The parts' names, the same for save, load and export: tensors (DCP keys) ...
MODEL, OPTIM, OBJECTIVE = "model", "optim", "objective"
# ... and records (meta.json `records`).
SCHEDULE, STREAM, TRAIN_STATE = "schedule", "stream", "train_state"
DCP = "dcp"  # meta.json `engine` of a checkpoint whose tensors are all in dcp/ (no native part)


class CheckpointError(UserError):
    """A checkpoint that cannot be used for this run (foreign, incomplete, unreadable)."""


class CheckpointWriteError(EnvironmentFailure):
    """A checkpoint that could not be written (a full disk, say); the previous complete one is still the newest."""


def _size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) if path.is_dir() else 0


def _mib(n: int) -> str:
    return f"{n / 2**20:.1f} MiB" if n >= 2**20 else f"{n / 2**10:.0f} KiB"


def _write_failed(exc: BaseException, final: Path, tmp: Path, run_dir) -> CheckpointWriteError:
    """The error of a checkpoint write that failed with `exc`, once its temporary directory is removed."""
    if isinstance(exc, CheckpointException) and exc.failures:  # DCP's: each failed rank's exception inside
        rank, (exc, _) = sorted(exc.failures.items())[0]
    try:
        free = shutil.disk_usage(root(run_dir)).free  # before the partial write goes: what the write met
    except OSError:
        free = None
    shutil.rmtree(tmp, ignore_errors=True)
    previous = latest_complete(run_dir)
    needed = _size(previous) if previous is not None else 0
    full = getattr(exc, "errno", None) == errno.ENOSPC or (free is not None and free < max(needed, 2**20))
    cause = one_line(exc)
    cause = cause if isinstance(exc, OSError) else f"{type(exc).__name__}: {cause[:300]}"
    space = "" if free is None else (f"; {_mib(free)} was free on its disk" + (
        f", the previous checkpoint took {_mib(needed)}" if needed else "") + (": the disk is full" if full else ""))
    return CheckpointWriteError(
        f"checkpoint {final} could not be written ({cause}){space}; the newest complete checkpoint is still "
        f"{previous or 'none'}: {'free space there' if full else 'fix the cause'} and resume with the same command")


@dataclass
class Found:
    path: Path
    step: int


@contextlib.contextmanager
def _single_process_quiet():
    """DCP warns on every save and load without a process group, which one process is meant to do (no_dist)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="torch.distributed is disabled, unavailable or uninitialized")
        yield

def root(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def step_dir(run_dir: str | Path, step: int) -> Path:
    return root(run_dir) / f"step-{step:08d}"


def is_complete(path: Path) -> bool:
    return _NAME.match(path.name) is not None and (path / "meta.json").is_file() and (path / "dcp").is_dir()


def complete_checkpoints(run_dir: str | Path) -> list[Found]:
    """The complete checkpoints of a run, oldest first; incomplete ones are reported and skipped."""
    out = []
    base = root(run_dir)
    if not base.is_dir():
        return out
    for path in sorted(base.iterdir()):
        if not path.is_dir():
            continue
        if is_complete(path):
            out.append(Found(path, int(_NAME.match(path.name).group(1))))
        elif dist_utils.rank() == 0:
            print(f"checkpoint {path}: incomplete (no meta.json or still being written), skipped", flush=True)
    return sorted(out, key=lambda f: f.step)


def latest_complete(run_dir: str | Path) -> Path | None:
    """The checkpoint `latest` names, if it is complete; says nothing (safe to call from a signal handler)."""
    try:
        path = root(run_dir) / (root(run_dir) / "latest").read_text().strip()
    except OSError:
        return None
    return path if is_complete(path) else None


def read_meta(path: Path) -> dict:
    try:
        meta = json.loads((path / "meta.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"checkpoint {path}: unreadable meta.json ({exc})") from None
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path}: not a {FORMAT} v{FORMAT_VERSION} checkpoint (format "
                              f"{meta.get('format')!r} v{meta.get('format_version')})")
    return meta


def _options(full: bool = False, strict: bool = True) -> StateDictOptions:
    return StateDictOptions(ignore_frozen_params=True, full_state_dict=full, cpu_offload=full, strict=strict)


def _set_trainable(model, weights: dict, where: Path) -> None:
    """Load trainable weights (the frozen backbone is not in checkpoints); any other missing key is an error."""
    result = set_model_state_dict(model, weights, options=_options(strict=False))
    missing = [k for k in result.missing_keys if not k.startswith("backbone.")]
    if missing or result.unexpected_keys:
        raise CheckpointError(
            f"checkpoint {where}: missing {missing[:5]}, unexpected {list(result.unexpected_keys)[:5]}")


class TrainableWeights:
    """Stateful: the conditioned model's trainable weights (sharded under FSDP2), keyed by parameter names."""

    def __init__(self, model, where: str = "checkpoint"):
        self.model, self.where = model, where

    def state_dict(self) -> dict:
        return get_model_state_dict(self.model, options=_options())

    def load_state_dict(self, state: dict) -> None:
        _set_trainable(self.model, state, Path(self.where))


class OptimizerState:
    """Stateful: an optimizer's state, keyed by the parameter names of its model (resharded by DCP)."""

    def __init__(self, model, opt):
        self.model, self.opt = model, opt

    def state_dict(self) -> dict:
        return get_optimizer_state_dict(self.model, self.opt, options=_options())

    def load_state_dict(self, state: dict) -> None:
        set_optimizer_state_dict(self.model, self.opt, state, options=_options())


class NativePart(Protocol):
    """A part that writes its own files into a checkpoint (a DeepSpeed engine's model and optimizer:
    train/backend.py), beside the DCP tensors."""

    kind: str  # meta.json `engine`: a run resumes only a checkpoint whose native part is of its own kind
    name: str  # what an error calls its checkpoints
    reshards: bool  # loadable on another number of ranks
    weights: tuple[str, str]  # (file in the checkpoint, key): its whole trainable weights, read by export

    def save(self, directory: Path) -> None: ...

    def load(self, directory: Path) -> None: ...


@dataclass
class Parts:
    """The named Stateful parts of a checkpoint: `tensors` through DCP, `records` as JSON in meta.json, and a
    `native` part that writes its own files (then the model and its optimizer are not among the tensors)."""

    tensors: dict
    records: dict
    native: NativePart | None = None


def full_trainable_weights(model) -> dict[str, torch.Tensor]:
    """Unsharded float32 CPU copies of the trainable weights (a collective under FSDP2)."""
    state = get_model_state_dict(model, options=_options(full=True))
    return {k: v.detach().float().cpu() for k, v in state.items() if not k.startswith("backbone.")}


def rng_state() -> dict:
    np_state = np.random.get_state()
    state = {
        "python": random.getstate(),
        "numpy": [np_state[0], torch.from_numpy(np_state[1].copy()), int(np_state[2]), int(np_state[3]),
                  float(np_state[4])],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save(run_dir: str | Path, step: int, parts: Parts, *, meta: dict, keep: int, config_yaml: str,
         async_group=None) -> "Write":
    """Write checkpoint `step` collectively; returns its `Write` on every rank (`path`: after the rename).

    `meta` (where the run was seeded from, ...) is stored beside the records; `config_yaml`, the resolved
    config, is what a resuming run is compared with (checkpoints/resume.py). With `async_group` (a
    process group of its own, so that the writer thread's collectives never interleave with training's)
    the tensor files are written by a background thread once the state is staged in host memory, and the
    write returned is pending: its `finish()` (collective) waits for it and completes the rename; call it
    before the next save and before exit (on a write that is complete it does nothing).
    """
    final = step_dir(run_dir, step)
    tmp = atomic.tmp_sibling(final)
    try:
        return _save(run_dir, step, parts, meta=meta, keep=keep, config_yaml=config_yaml, async_group=async_group,
                     final=final, tmp=tmp)
    except (OSError, RuntimeError, CheckpointException) as exc:  # DCP's exception is a BaseException
        raise _write_failed(exc, final, tmp, run_dir) from None


def _save(run_dir, step: int, parts: Parts, *, meta: dict, keep: int, config_yaml: str, async_group, final: Path,
          tmp: Path):
    watchdog.mark("checkpoint: making its directory")
    if dist_utils.rank() == 0:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    dist_utils.barrier()
    watchdog.mark("checkpoint: writing this rank's files")
    r = dist_utils.rank()
    torch.save(rng_state(), tmp / f"rng-rank-{r:05d}.pt")
    if r == 0:
        (tmp / "config.yaml").write_text(config_yaml)
    state = {name: part.state_dict() for name, part in parts.tensors.items()}
    records = {name: part.state_dict() for name, part in parts.records.items()}  # may be collectives
    native = parts.native
    meta = dict(meta, format=FORMAT, format_version=FORMAT_VERSION, step=step,
                world_size=dist_utils.world_size(), engine=native.kind if native is not None else DCP,
                records=records)
    if native is not None:
        meta["native_weights"] = list(native.weights)
        native.save(tmp)
        async_group = None
    if async_group is not None:
        future = dcp.async_save(state, checkpoint_id=str(tmp / "dcp"), process_group=async_group)
        return Write(final, _Pending(future, tmp, meta, keep, run_dir))
    watchdog.mark("checkpoint: writing the tensors (torch.distributed.checkpoint)")
    with _single_process_quiet():
        dcp.save(state, checkpoint_id=str(tmp / "dcp"), no_dist=not dist_utils.is_distributed())
    _complete(tmp, final, meta, keep, run_dir)
    return Write(final)


@dataclass
class _Pending:
    future: object
    tmp: Path
    meta: dict
    keep: int
    run_dir: Path


@dataclass
class Write:
    """A checkpoint written (`path`), or still being written in the background (`pending`) until `finish()`."""

    path: Path
    pending: _Pending | None = None

    def finish(self) -> Path:
        """Wait for the background write and complete it (collective); a complete write returns at once."""
        p, self.pending = self.pending, None
        if p is not None:
            try:
                (p.future.result if hasattr(p.future, "result") else p.future.upload_completion.result)()
                _complete(p.tmp, self.path, p.meta, p.keep, p.run_dir)
            except (OSError, RuntimeError, CheckpointException) as exc:
                raise _write_failed(exc, self.path, p.tmp, p.run_dir) from None
        return self.path


def _complete(tmp: Path, final: Path, meta: dict, keep: int, run_dir) -> None:
    watchdog.mark("checkpoint: written, waiting for the other ranks")
    dist_utils.barrier()
    if dist_utils.rank() == 0:
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1, default=str))
        atomic.replace(tmp, final)
        atomic.write_text(root(run_dir) / "latest", final.name + "\n")
        for old in complete_checkpoints(run_dir)[:-keep]:
            shutil.rmtree(old.path, ignore_errors=True)
    dist_utils.barrier()


def _load_tensors(path: Path, parts: Parts) -> None:
    """Read the tensor parts in place (DCP reshards them onto this run's ranks), then hand them over."""
    states = {name: part.state_dict() for name, part in parts.tensors.items()}
    with _single_process_quiet():
        dcp.load(states, checkpoint_id=str(path / "dcp"), no_dist=not dist_utils.is_distributed())
    for name, part in parts.tensors.items():
        part.load_state_dict(states[name])


def load(path: Path, parts: Parts) -> dict:
    """Load a checkpoint into the (already parallelized) parts; returns its meta.

    Weights and optimizer state load on any number of ranks (DCP reshards). RNG states are per rank:
    a rank that has no file in the checkpoint (the run grew) keeps its fresh seeding.
    """
    meta = read_meta(path)
    native = parts.native
    written_by, ours = meta.get("engine", DCP), native.kind if native is not None else DCP
    if written_by != ours:
        raise CheckpointError(f"checkpoint {path}: written by the {written_by} path, this run uses the {ours} one "
                              "(train.parallelism)")
    if native is not None and not native.reshards and meta["world_size"] != dist_utils.world_size():
        raise CheckpointError(f"checkpoint {path}: a {native.name} checkpoint of {meta['world_size']} ranks cannot "
                              f"resume on {dist_utils.world_size()} (FSDP2 checkpoints can)")
    _load_tensors(path, parts)
    if native is not None:
        native.load(path)
    for name, part in parts.records.items():
        part.load_state_dict(meta["records"][name])
    rng_file = path / f"rng-rank-{dist_utils.rank():05d}.pt"
    if meta["world_size"] == dist_utils.world_size() and rng_file.is_file():
        set_rng_state(torch.load(rng_file, weights_only=True))
    elif dist_utils.rank() == 0:
        print(f"checkpoint {path}: written by {meta['world_size']} ranks, resumed on {dist_utils.world_size()}: "
              "RNG streams start afresh", flush=True)
    return meta


def load_trainable_weights(path: Path, model) -> None:
    """Load only the trainable weights of a checkpoint into a single-process model (for export).

    From a checkpoint with a native part these are the weights its file holds (`native_weights`): a DeepSpeed
    engine's module weights, bf16 (the compute copy, not the float32 masters in the ZeRO partitions) when it
    trained in bf16.
    """
    native = read_meta(path).get("native_weights")
    if native is not None:
        file, key = native
        module = torch.load(path / file, weights_only=True)[key]
        _set_trainable(model, {k: v.float() for k, v in module.items() if not k.startswith("backbone.")}, path)
        return
    state = {MODEL: get_model_state_dict(model, options=_options())}
    with _single_process_quiet():
        dcp.load(state, checkpoint_id=str(path / "dcp"), no_dist=True)
    _set_trainable(model, state[MODEL], path)


def load_estimator_weights(path: Path, club) -> None:
    """Load only the CLUB estimator's weights of a checkpoint (for export)."""
    read_meta(path)
    state = {OBJECTIVE: {"estimator": get_model_state_dict(club)}}
    with _single_process_quiet():
        dcp.load(state, checkpoint_id=str(path / "dcp"), no_dist=True)
    set_model_state_dict(club, state[OBJECTIVE]["estimator"])
