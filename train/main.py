"""Entry point: `python train/main.py --config FILE [dotted.key=value ...]`, or the same under `accelerate launch`.

    --dry-run          check everything a run meets before its first step (model references, layouts and
                       dimensions, shards, batch sizes, GPUs) without reading a weight, print the plan
                       (parameters, tokens, FLOPs, memory per GPU, time per epoch) and exit: 0 = it would start
    --world-size N     with --dry-run: plan an N-process run (default: the launcher's WORLD_SIZE, else 1)

    core/config.py          what can be set (defaults, help)   train/trainer.py     the loop and its stop policy
    model/conditioned.py    the conditioned Wan2.1-VACE model  train/step.py        one optimizer step
    model/build.py          how it is built from the config    train/objective.py   FM, SupCon, CLUB + its AdamW
    data/stream.py          shards -> batches, resumable       checkpoints/         checkpoints, export format
"""

from __future__ import annotations

import signal
import sys

from core import distributed as dist_utils
from core.cli import fail
from core.config import Config
from core.config_io import field_help, run_cli
from checkpoints.state import CheckpointError
from data.stream import DataError
from train import plan, setup
from train.preemption import INTERRUPTED, PreemptionFlag
from train.trainer import TrainingError, train


def _run(cfg: Config) -> None:
    # From start-up: a SIGUSR1/SIGTERM/SIGINT while the models load is kept.
    with PreemptionFlag(run_dir=setup.run_dir_of(cfg)) as preemption:
        result = train(cfg, preemption)
    rank = dist_utils.rank()
    dist_utils.shutdown()
    if rank == 0:
        print(f"run directory: {result.run_dir}")
        if result.stopped_early:
            print(f"stopped at step {result.num_steps}; resume with the same command (train.resume=auto): "
                  f"{result.checkpoint}", flush=True)
        else:
            print(f"exported weights: {result.export_dir}")
    if result.stopped_early and preemption.signal == signal.SIGINT:
        raise SystemExit(INTERRUPTED)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if "-h" in argv or "--help" in argv:
        print(__doc__)
        for key, text in field_help(Config).items():
            print(f"  {key:32s} {text}")
        return
    argv, dry, world_size = _preflight_args(argv)
    if dry:
        run_cli(Config, argv, lambda cfg: plan.dry_run(cfg, world_size=world_size), user_errors=(FileNotFoundError,))
        return
    run_cli(Config, argv, _run, user_errors=(FileNotFoundError, TrainingError, DataError, CheckpointError))


def _preflight_args(argv: list[str]) -> tuple[list[str], bool, int | None]:
    """(the config arguments, --dry-run given, --world-size N or None)."""
    rest, dry, world_size, args = [], False, None, iter(argv)
    for arg in args:
        if arg == "--dry-run":
            dry = True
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
