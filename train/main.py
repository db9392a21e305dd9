"""Entry point: `python train/main.py --config FILE [dotted.key=value ...]`, or the same under `accelerate launch`.

    --dry-run          check everything a run meets before its first step (model references, layouts and
                       dimensions, shards, batch sizes, GPUs) without reading a weight, print the plan
                       (parameters, tokens, FLOPs, memory per GPU, time per epoch) and exit: 0 = it would start
    --world-size N     with --dry-run: plan an N-process run (default: the launcher's WORLD_SIZE, else 1)
    --debug            a failure prints its traceback too (or set XEMBODY_DEBUG=1)

Exit status (core/cli.py): 0 trained to train.max_steps and exported, or stopped by a preemption signal (a
checkpoint to resume from), or nothing left to train (said in one line, nothing rewritten); 2 bad input, in one
line, with nothing written; 1 the environment (a disk full or read-only: one line naming the path; a checkpoint
that cannot be written leaves the previous one the newest); 130 Ctrl-C (after a checkpoint).
In a run of several processes a failing rank (killed, stopped, stuck, or failing itself) ends every rank within
the collective timeouts (comm.*), with one line for the whole job naming the rank and the cause
(core/watchdog.py); the launcher then exits non-zero.

    core/config.py          what can be set (defaults, help)   train/trainer.py     the loop and its stop policy
    model/conditioned.py    the conditioned Wan2.1-VACE model  train/step.py        one optimizer step
    model/build.py          how it is built from the config    train/objective.py   FM, SupCon, CLUB + its AdamW
    data/stream.py          shards -> batches, resumable       checkpoints/         checkpoints, export format
"""

from __future__ import annotations

import contextlib
import signal
import sys

# Only the config's modules at import time, so that --help answers at once; the run's (torch, diffusers) load in
# main().
from core.cli import fail, foreseen, refusing, set_debug
from core.config import Config
from core.config_io import field_help, load_config


def _run(cfg: Config) -> None:
    from core import distributed as dist_utils
    from train import setup
    from train.preemption import INTERRUPTED, PreemptionFlag
    from train.trainer import train

    # From start-up: a SIGUSR1/SIGTERM/SIGINT while the models load is kept.
    with PreemptionFlag(run_dir=setup.run_dir_of(cfg)) as preemption:
        result = train(cfg, preemption)
    rank = dist_utils.rank()
    from core import watchdog

    watch = watchdog.current()
    with watch.phase("shutdown") if watch is not None else contextlib.nullcontext():
        dist_utils.shutdown()
    if watch is not None:
        watch.stop()
    if rank == 0 and result.nothing_to_train:
        print(result.nothing_to_train, flush=True)
        return
    if rank == 0:
        print(f"run directory: {result.run_dir}")
        if result.stopped_early:
            print(f"stopped at step {result.num_steps}; resume with the same command (train.resume=auto): "
                  f"{result.checkpoint}", flush=True)
        else:
            print(f"exported weights: {result.export_dir}")
    if result.stopped_early and preemption.signal == signal.SIGINT:
        raise SystemExit(INTERRUPTED)


def _help() -> None:
    print(__doc__)
    print("Config keys (dotted.key=value on the command line; after --config FILE, which sets them first):")
    for key, text in field_help(Config, defaults=True).items():
        print(f"  {key:32s} {text}")


def main(argv: list[str] | None = None) -> None:
    """The command (core/cli.py's `refusing`, as every command): returns when it did what was asked, else exits
    (SystemExit) with its status; a bug keeps its traceback."""
    status = _main(sys.argv[1:] if argv is None else argv)
    if status:
        raise SystemExit(status)


@refusing()
def _main(argv: list[str]) -> int:
    if "-h" in argv or "--help" in argv:
        _help()
        return 0
    argv, dry, world_size = _preflight_args(argv)
    cfg = load_config(Config, argv)  # a bad config is one line at once, before torch loads
    if dry:
        from train import plan

        plan.dry_run(cfg, world_size=world_size)
        return 0
    with _watched():
        _run(cfg)
    return 0


@contextlib.contextmanager
def _watched():
    """In a run of several processes a failure goes to the rank's watchdog, which says it once for the job and ends
    the process (a foreseen one in its line and status, a bug with its traceback); alone, it goes on to `refusing`."""
    from core import watchdog

    try:
        yield
    except Exception as e:
        if (watch := watchdog.current()) is not None:
            watch.failed(e, foreseen=foreseen(e))
        raise


def _preflight_args(argv: list[str]) -> tuple[list[str], bool, int | None]:
    """(the config arguments, --dry-run given, --world-size N or None); --debug turns tracebacks on."""
    rest, dry, world_size, args = [], False, None, iter(argv)
    for arg in args:
        if arg == "--dry-run":
            dry = True
        elif arg == "--debug":
            set_debug(True)
        elif arg == "--world-size" or arg.startswith("--world-size="):
            value = arg.split("=", 1)[1] if "=" in arg else next(args, "")
            if not value.isdigit() or int(value) < 1:
                raise SystemExit(fail(f"--world-size: expected a number of processes >= 1, got {value!r}"))
            world_size = int(value)
        else:
            rest.append(arg)
    if world_size is not None and not dry:
        raise SystemExit(fail("--world-size: only with --dry-run (a run's world size is its launcher's)"))
    return rest, dry, world_size


if __name__ == "__main__":
    main()
