"""SIGUSR1 / SIGTERM / SIGINT set a flag; the trainer reads it at step boundaries (all ranks agree by an
all-reduce), saves a checkpoint and stops. The run directory then holds `preempted.json`, which the SLURM script
reads to requeue the job; after SIGUSR1 / SIGTERM the processes exit 0 so that torchrun's agent neither fails nor
restarts them. Ctrl-C (SIGINT) does the same and exits 130, as an interrupted command does. A second Ctrl-C
stops the process at once (exit 130), saying which complete checkpoint a resume would start from: at once means
from inside the handler (os._exit), since an exception raised there may land in a library that catches
everything (torch.distributed.checkpoint turns it into its own error mid-save). What it leaves half-written is
a `*.tmp` checkpoint, which is never loaded; the run directory's lock goes with the process.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

from checkpoints import state as ckpt

SIGNALS = (signal.SIGUSR1, signal.SIGTERM, signal.SIGINT)
from core.cli import INTERRUPTED  # noqa: E402 - the exit status of a command stopped by Ctrl-C (130)


class PreemptionFlag:
    """`run_dir` (set by whoever knows it) is where a second Ctrl-C looks for the last complete checkpoint."""

    def __init__(self, run_dir: str | Path | None = None) -> None:
        self.requested = False
        self.signal: int | None = None  # the first signal's number
        self.interrupts = 0
        self.run_dir = run_dir
        self._previous: dict[int, object] = {}

    def _handle(self, signum, frame) -> None:
        if signum == signal.SIGINT:
            self.interrupts += 1
            if self.interrupts > 1:
                self._stop_now()
            _say("interrupted: saving a checkpoint at the next step boundary, then stopping (Ctrl-C again to stop "
                 "at once)")
        if not self.requested:
            self.requested, self.signal = True, signum

    def _stop_now(self) -> None:
        last = ckpt.latest_complete(self.run_dir) if self.run_dir is not None else None
        _say(f"interrupted again: stopped at once; last complete checkpoint: {last or 'none'}"
             + (" (resume with the same command, train.resume=auto)" if last else ""))
        try:
            sys.stdout.flush()
        except Exception:  # noqa: BLE001 - stdout may be mid-write in the interrupted frame; nothing to save then
            pass
        os._exit(INTERRUPTED)

    def __enter__(self) -> "PreemptionFlag":
        for sig in SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _say(line: str) -> None:
    """One line on stderr from rank 0 only (the terminal signals every rank); os.write: safe in a handler."""
    if os.environ.get("RANK", "0") == "0":
        os.write(2, (line + "\n").encode())
