"""core/cli.py, the one exit-status rule every command follows (issue 26): 0 done, 2 bad input, 1 the environment,
130 Ctrl-C; one line, and a traceback only when asked for."""

from __future__ import annotations

import errno

import pytest

from core import cli
from core.outputs import OutputError


@pytest.mark.parametrize("problem, status", [
    (ValueError("--steps: 0"), cli.BAD_INPUT),
    (OutputError("out: holds the output of x"), cli.BAD_INPUT),
    (FileNotFoundError(errno.ENOENT, "No such file or directory", "/no/such"), cli.BAD_INPUT),
    (OSError("shard.tar: member a.mp4 is cut short"), cli.BAD_INPUT),  # the package's word on a file: no errno
    (OSError(errno.ENOSPC, "No space left on device", "/full/x"), cli.ENVIRONMENT),
    (OSError(errno.EROFS, "Read-only file system", "/ro/x"), cli.ENVIRONMENT),
    (PermissionError(errno.EACCES, "Permission denied", "/locked"), cli.ENVIRONMENT),
    (cli.EnvironmentFailure("rank 3 never finished"), cli.ENVIRONMENT),
    (MemoryError(), cli.ENVIRONMENT),
    (RuntimeError("DataLoader worker (pid 123) is killed by signal: Killed."), cli.ENVIRONMENT),
    (RuntimeError("CUDA out of memory. Tried to allocate 2.00 GiB"), cli.ENVIRONMENT),
])
def test_the_status_tells_bad_input_from_the_environment(problem, status):
    assert cli.status_of(problem) == status


def test_an_os_error_is_one_line_naming_the_path_the_cause_and_what_to_do(capsys):
    assert cli.fail(OSError(errno.ENOSPC, "No space left on device", "/full/ckpt")) == cli.ENVIRONMENT
    assert capsys.readouterr().err == ("error: /full/ckpt: no space left on device (the disk is full: free space "
                                       "there, then rerun)\n")
    cli.fail(PermissionError(errno.EACCES, "Permission denied", "/srv/out"))
    assert capsys.readouterr().err.startswith("error: /srv/out: permission denied (check its permissions")


def test_a_traceback_only_when_asked_for(capsys, monkeypatch):
    def main(argv=None):
        raise OSError(errno.EROFS, "Read-only file system", "/ro/out")

    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    assert cli.refusing(ValueError)(main)() == cli.ENVIRONMENT
    err = capsys.readouterr().err
    assert err == "error: /ro/out: read-only file system (a read-only file system: choose a writable folder)\n"
    monkeypatch.setenv(cli.DEBUG_ENV, "1")
    assert cli.refusing(ValueError)(main)() == cli.ENVIRONMENT
    err = capsys.readouterr().err
    assert err.startswith("Traceback (most recent call last):") and err.endswith(err.splitlines()[-1] + "\n")
    assert err.splitlines()[-1].startswith("error: /ro/out: read-only file system")
    monkeypatch.delenv(cli.DEBUG_ENV)
    monkeypatch.setattr(cli, "_debug", False)
    parser = cli.Parser(prog="p")
    parser.add_argument("--n", type=int)
    assert not hasattr(parser.parse_args(["--debug", "--n", "1"]), "debug") and cli.debug()  # not in the namespace


def test_ctrl_c_is_one_line_and_130_and_a_bug_keeps_its_traceback(capsys):
    def interrupted(argv=None):
        raise KeyboardInterrupt

    assert cli.refusing(ValueError, interrupted_say="rerun to go on")(interrupted)() == cli.INTERRUPTED == 130
    assert capsys.readouterr().err == "interrupted: rerun to go on\n"

    def bug(argv=None):
        raise TypeError("a bug")

    with pytest.raises(TypeError):  # neither bad input nor the environment's: not hidden behind one line
        cli.refusing(ValueError)(bug)()
