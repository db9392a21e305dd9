"""How a command fails: one line `error: ...` on stderr and an exit status, no usage dump and no traceback.

- `fail`: prints a failure (a message or the exception that stopped the command) as that one line and returns
  the exit status, for `return fail(...)` in a main() or `raise SystemExit(fail(...))` deeper down.
- `refusing`: a main() whose given exceptions are failures: one escaping it is reported by `fail`.
- `Parser`: argparse with every usage error reported the same way (`error: PROG: MESSAGE`). Number arguments
  take the config's domains (core.config_io.Domain.arg).

The exit statuses are decided here: BAD_INPUT for every failure today (`status_of`); the rule that tells bad
input from a failure of the environment goes into `status_of` alone.
"""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Callable
from typing import TypeVar

BAD_INPUT = 2  # an argument, a file or a folder the command refuses
ENVIRONMENT = 1  # the command could not finish where it ran (another rank that never finished, say)

F = TypeVar("F", bound=Callable[..., int])


def one_line(problem: str | BaseException) -> str:
    """A message, or an exception's (its type's name when it has none), on one line."""
    text = str(problem)
    return " ".join(line.strip() for line in text.splitlines() if line.strip()) or type(problem).__name__


def status_of(problem: str | BaseException) -> int:
    """The exit status of a command stopped by `problem`: BAD_INPUT, whatever stopped it (for now)."""
    return BAD_INPUT


def fail(problem: str | BaseException, status: int | None = None) -> int:
    """Print `problem` as `error: MESSAGE` (one line) on stderr; return the exit status: `status` when given,
    else `status_of(problem)`."""
    print(f"error: {one_line(problem)}", file=sys.stderr)
    return status_of(problem) if status is None else status


def refusing(*errors: type[Exception]) -> Callable[[F], F]:
    """A decorator for a command's main(argv) -> int: one of `errors` escaping it is a failure (`fail`), its
    status returned."""

    def wrap(main: F) -> F:
        @functools.wraps(main)
        def run(*args, **kwargs) -> int:
            try:
                return main(*args, **kwargs)
            except errors as exc:
                return fail(exc)

        return run  # type: ignore[return-value]

    return wrap


class Parser(argparse.ArgumentParser):
    """argparse, with every usage error as `error: PROG: MESSAGE` (one line) and exit status BAD_INPUT."""

    def error(self, message: str):
        raise SystemExit(fail(f"{self.prog}: {' '.join(message.split())}", BAD_INPUT))
