"""SIGUSR1 / SIGTERM set a flag; the trainer reads it at step boundaries (all ranks agree by an all-reduce),
saves a checkpoint and stops. The run directory then holds `preempted.json`, which the SLURM script reads
to requeue the job; the processes exit 0 so that torchrun's agent neither fails nor restarts them."""

from __future__ import annotations

import signal

SIGNALS = (signal.SIGUSR1, signal.SIGTERM)


class PreemptionFlag:
    def __init__(self) -> None:
        self.requested = False
        self.signal: int | None = None
        self._previous: dict[int, object] = {}

    def _handle(self, signum, frame) -> None:
        self.requested, self.signal = True, signum

    def __enter__(self) -> "PreemptionFlag":
        for sig in SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
