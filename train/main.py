"""Entry point: `python train/main.py --config FILE [dotted.key=value ...]`, or the same under `accelerate launch`.

    core/config.py          what can be set (defaults, help)   train/trainer.py     the loop and its stop policy
    model/conditioned.py    the conditioned Wan2.1-VACE model  train/step.py        one optimizer step
    model/build.py          how it is built from the config    train/objective.py   FM, SupCon, CLUB + its AdamW
    data/stream.py          shards -> batches, resumable       checkpoints/         checkpoints, export format
"""

from __future__ import annotations

import sys

from core import distributed as dist_utils
from core.config import Config
from core.config_io import field_help, run_cli
from checkpoints.state import CheckpointError
from data.stream import DataError
from train.preemption import PreemptionFlag
from train.trainer import TrainingError, train


def _run(cfg: Config) -> None:
    with PreemptionFlag() as preemption:  # from start-up: a SIGUSR1/SIGTERM while the models load is kept
        result = train(cfg, preemption)
    rank = dist_utils.rank()
    dist_utils.shutdown()
    if rank != 0:
        return
    print(f"run directory: {result.run_dir}")
    if result.stopped_early:
        print(f"stopped at step {result.num_steps}; resume with the same command (train.resume=auto): {result.checkpoint}")
    else:
        print(f"exported weights: {result.export_dir}")


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if "-h" in argv or "--help" in argv:
        print(__doc__)
        for key, text in field_help(Config).items():
            print(f"  {key:32s} {text}")
        return
    run_cli(Config, argv, _run, user_errors=(FileNotFoundError, TrainingError, DataError, CheckpointError))


if __name__ == "__main__":
    main()
