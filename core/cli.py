"""How a command fails: one line `error: ...` on stderr and an exit status, no usage dump and no traceback.

The exit status, for every command (README, "Errors and exit status"):

- 0: the command did what was asked (a job with failed parts is not a success unless a flag accepts them);
- BAD_INPUT (2): an argument, a file or a folder the command refuses, reported before anything is written;
- ENVIRONMENT (1): the command could not finish where it ran: a disk that is full or read-only, a permission,
  a killed worker, another rank that never finished; the line names the path and the cause;
- INTERRUPTED (130): Ctrl-C, reported in one line.

Bad input is a `UserError` (a ValueError): every error the package raises about what it was given derives from it
(ConfigError, OutputError, CheckpointError, DataError, TrainingError, ...; `InputError` for a command's own checks).
`foreseen` is the one rule of what a command reports in one line: a UserError, an OSError, or a failure of the
environment; anything else (a torch shape or dtype error, a plain ValueError, RuntimeError or TypeError) is a bug
and keeps its traceback. `status_of` is the one place that tells the first two kinds apart: an OSError of the
system other than a missing file is the environment's (one the package raises about a file's content, without an
errno, is not), as are EnvironmentFailure, running out of memory and a killed worker. No traceback is printed
unless asked for: `--debug` (every Parser has it) or XEMBODY_DEBUG=1 in the environment.

- `fail`: prints a failure (a message or the exception that stopped the command) as that one line and returns
  the exit status, for `return fail(...)` in a main() or `raise SystemExit(fail(...))` deeper down.
- `refusing`: the one wrapper of every command's main(): a foreseen failure escaping it is reported by `fail`,
  Ctrl-C by `interrupted`; anything else propagates with its traceback.
- `require_extra`: an optional dependency that is not installed, refused in one line naming the install command
  (before the command writes anything).
- `Parser`: argparse with every usage error reported the same way (`error: PROG: MESSAGE`). Number arguments
  take the config's domains (core.config_io.Domain.arg).
"""

from __future__ import annotations

import argparse
import errno
import functools
import importlib.util
import os
import re
import sys
import traceback
from collections.abc import Callable
from typing import TypeVar

BAD_INPUT = 2  # an argument, a file or a folder the command refuses
ENVIRONMENT = 1  # the command could not finish where it ran (a full disk, a permission, another rank, ...)
INTERRUPTED = 130  # Ctrl-C (128 + SIGINT), as a shell reports an interrupted command
DEBUG_ENV = "XEMBODY_DEBUG"  # set (to anything but 0 or empty) to print the traceback of a failure

F = TypeVar("F", bound=Callable[..., int])


class EnvironmentFailure(RuntimeError):
    """The command could not finish where it ran (a disk, a worker, another rank); its status is ENVIRONMENT."""


class UserError(ValueError):
    """Bad input: an argument, a file or a folder a command refuses, in one line naming it; its status is BAD_INPUT.
    The base of every error the package raises about what it was given."""


class InputError(UserError):
    """A command's own check of its arguments and inputs failed (the message names the flag or the file)."""


# A missing file or folder is an input the user named wrongly; every other OSError is the environment's.
_INPUT_OS_ERRORS = (FileNotFoundError, NotADirectoryError, IsADirectoryError, FileExistsError)
_KILLED_WORKER = re.compile(r"DataLoader worker \(pid|killed by signal|out of memory", re.IGNORECASE)
_OS_HINTS = {
    errno.ENOSPC: "the disk is full: free space there, then rerun",
    errno.EDQUOT: "the disk quota is used up: free space there, then rerun",
    errno.EROFS: "a read-only file system: choose a writable folder",
    errno.EACCES: "check its permissions, or choose another folder",
    errno.EPERM: "check its permissions, or choose another folder",
}

_debug = False  # set by --debug (Parser) or train/main.py's --debug


def debug() -> bool:
    """Whether a failure prints its traceback too: --debug was given, or XEMBODY_DEBUG is set (not 0)."""
    return _debug or os.environ.get(DEBUG_ENV, "") not in ("", "0")


def set_debug(on: bool = True) -> None:
    global _debug
    _debug = on


def os_error_line(exc: OSError) -> str:
    """`PATH: the cause (what to do)` of an OSError raised by the system; its own text when it has no errno."""
    if exc.strerror is None:
        return " ".join(str(exc).split()) or type(exc).__name__
    where = exc.filename if exc.filename is None or exc.filename2 is None else f"{exc.filename} -> {exc.filename2}"
    hint = _OS_HINTS.get(exc.errno)
    cause = exc.strerror[:1].lower() + exc.strerror[1:]
    return (f"{where}: " if where is not None else "") + cause + (f" ({hint})" if hint else "")


def one_line(problem: str | BaseException) -> str:
    """A message, or an exception's (its type's name when it has none), on one line; an OSError of the system as
    `PATH: cause (what to do)`."""
    if isinstance(problem, OSError) and problem.strerror is not None and problem.filename is not None:
        return os_error_line(problem)
    text = str(problem)
    return " ".join(line.strip() for line in text.splitlines() if line.strip()) or type(problem).__name__


def is_environment(problem: str | BaseException) -> bool:
    """A failure of where the command ran rather than of what it was given (see the module's docstring)."""
    if isinstance(problem, (EnvironmentFailure, MemoryError)):
        return True
    if isinstance(problem, OSError):  # one without an errno is the package's own word on a file's content
        return problem.errno is not None and not isinstance(problem, _INPUT_OS_ERRORS)
    if type(problem).__name__ == "OutOfMemoryError":  # torch.OutOfMemoryError (a RuntimeError)
        return True
    return isinstance(problem, RuntimeError) and bool(_KILLED_WORKER.search(str(problem)))


def foreseen(problem: BaseException) -> bool:
    """Whether a command reports `problem` in one line (bad input, a UserError; or the environment's failure, an
    OSError among them) rather than let it keep its traceback as a bug."""
    return isinstance(problem, (UserError, OSError)) or is_environment(problem)


def status_of(problem: str | BaseException) -> int:
    """The exit status of a command stopped by `problem`: ENVIRONMENT for the environment's failures, else
    BAD_INPUT."""
    return ENVIRONMENT if is_environment(problem) else BAD_INPUT


def fail(problem: str | BaseException, status: int | None = None) -> int:
    """Print `problem` as `error: MESSAGE` (one line) on stderr, after its traceback when `debug()`; return the exit
    status: `status` when given, else `status_of(problem)`."""
    if isinstance(problem, BaseException) and debug():
        traceback.print_exception(problem, file=sys.stderr)
    print(f"error: {one_line(problem)}", file=sys.stderr, flush=True)
    return status_of(problem) if status is None else status


def interrupted(what: str = "") -> int:
    """Report Ctrl-C in one line (`interrupted: WHAT`) on stderr; returns INTERRUPTED."""
    print(f"interrupted{': ' + what if what else ''}", file=sys.stderr, flush=True)
    return INTERRUPTED


def refusing(*, interrupted_say: str = "") -> Callable[[F], F]:
    """A decorator for a command's main(argv) -> int: a `foreseen` failure escaping it is reported by `fail` and its
    status returned; Ctrl-C is reported in one line (`interrupted_say`: what the user has and can do then) and
    returns INTERRUPTED; any other exception (a bug) propagates with its traceback. A usage error (Parser) stays a
    SystemExit with its status."""

    def wrap(main: F) -> F:
        @functools.wraps(main)
        def run(*args, **kwargs) -> int:
            try:
                return main(*args, **kwargs)
            except KeyboardInterrupt:
                return interrupted(interrupted_say)
            except Exception as exc:
                if foreseen(exc):
                    return fail(exc)
                raise

        return run  # type: ignore[return-value]

    return wrap


def require_extra(module: str, extra: str, what: str = "") -> None:
    """Refuse (InputError, one line) when the optional dependency `module` is not installed: the message names
    `pip install '.[EXTRA]'`. `what`: the command or feature that needs it, for the message."""
    try:
        found = importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a parent package missing, or a module imported without a spec
        found = False
    if not found:
        raise InputError(f"{what or module} needs the optional {extra!r} dependencies ({module} is not installed): "
                         f"pip install '.[{extra}]'")


class _Debug(argparse.Action):
    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, nargs=0, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        set_debug(True)


class Parser(argparse.ArgumentParser):
    """argparse, with every usage error as `error: PROG: MESSAGE` (one line) and exit status BAD_INPUT, and a
    `--debug` flag (a failure prints its traceback too)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.add_argument("--debug", action=_Debug, help=f"print the traceback of a failure too (or set {DEBUG_ENV}=1)")

    def error(self, message: str):
        raise SystemExit(fail(f"{self.prog}: {' '.join(message.split())}", BAD_INPUT))
