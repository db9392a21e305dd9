"""The console progress bar of rank 0: step, loss, samples/s and ETA (tqdm).

On a terminal it redraws in place; into a log file (SLURM, nohup) it writes an ASCII bar every 30 s instead
of a stream of redraws. The bar and the other console lines (`write`) share stdout, so that a log that
merges stdout and stderr never interleaves them mid-line.
The bar appears with the first finished step, so that an error before it is the only thing printed.
"""

from __future__ import annotations

import sys


class Progress:
    def __init__(self, *, total: int, initial: int, enabled: bool):
        self.bar = None
        self.total, self.initial, self.enabled = total, initial, enabled

    def update(self, step: int, *, loss: float | None = None, samples_per_s: float | None = None) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm

            tty = sys.stdout.isatty()
            self.bar = tqdm(total=self.total, initial=self.initial, desc="train", unit="step", dynamic_ncols=tty,
                            mininterval=0.5 if tty else 30.0, smoothing=0.1, file=sys.stdout, ascii=not tty)
        self.bar.update(step - self.bar.n)
        post = {}
        if loss is not None:
            post["loss"] = f"{loss:.4g}"
        if samples_per_s is not None:
            post["samples/s"] = f"{samples_per_s:.3g}"
        if post:
            self.bar.set_postfix(post, refresh=False)

    def write(self, line: str) -> None:
        if self.bar is None:
            print(line, flush=True)
        else:
            self.bar.write(line, file=sys.stdout)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.bar, self.enabled = None, False
