"""core/cli.py, the one exit-status rule every command follows: 0 done, 2 bad input, 1 the environment,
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
    assert cli.refusing()(main)() == cli.ENVIRONMENT
    err = capsys.readouterr().err
    assert err == "error: /ro/out: read-only file system (a read-only file system: choose a writable folder)\n"
    monkeypatch.setenv(cli.DEBUG_ENV, "1")
    assert cli.refusing()(main)() == cli.ENVIRONMENT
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

    assert cli.refusing(interrupted_say="rerun to go on")(interrupted)() == cli.INTERRUPTED == 130
    assert capsys.readouterr().err == "interrupted: rerun to go on\n"

    def bug(argv=None):
        raise TypeError("a bug")

    with pytest.raises(TypeError):  # neither bad input nor the environment's: not hidden behind one line
        cli.refusing()(bug)()


def _domain_errors():
    from checkpoints.export import ExportError
    from checkpoints.state import CheckpointError
    from core.config_io import ConfigError
    from core.lock import Busy
    from data.embodiment_image import CatalogueError, NotAnImage
    from data.stream import DataError
    from train.trainer import TrainingError

    return [ConfigError, OutputError, CheckpointError, ExportError, DataError, TrainingError, CatalogueError,
            NotAnImage, Busy, cli.InputError]


def test_every_domain_error_is_bad_input_and_one_line(capsys):
    for error in _domain_errors():
        assert issubclass(error, cli.UserError), error

        def main(argv=None):
            raise error("--shards /x: a refusal\nnaming it")

        assert cli.refusing()(main)() == cli.BAD_INPUT, error
        assert capsys.readouterr().err == "error: --shards /x: a refusal naming it\n", error


@pytest.mark.parametrize("bug", [
    RuntimeError("The size of tensor a (4) must match the size of tensor b (3) at non-singleton dimension 1"),
    RuntimeError("expected scalar type Float but found Half"),
    ValueError("too many values to unpack (expected 2)"),
    KeyError("shape"),
    AttributeError("'NoneType' object has no attribute 'shape'"),
])
def test_a_bug_keeps_its_traceback_whatever_its_type(bug, capsys):
    def main(argv=None):
        raise bug

    assert not cli.foreseen(bug)
    with pytest.raises(type(bug)):
        cli.refusing()(main)()
    assert capsys.readouterr().err == ""  # not said as an error line either


def test_the_environment_and_a_missing_file_are_foreseen():
    for problem in (OSError(errno.ENOSPC, "No space left on device", "/full/x"), cli.EnvironmentFailure("rank 3"),
                    FileNotFoundError(errno.ENOENT, "No such file or directory", "/no/such"),
                    RuntimeError("DataLoader worker (pid 123) is killed by signal: Killed."), MemoryError()):
        assert cli.foreseen(problem), problem


def test_a_missing_optional_extra_is_one_line_naming_the_install_command(monkeypatch):
    import sys

    cli.require_extra("json", "lerobot")  # installed: nothing said
    monkeypatch.setitem(sys.modules, "av", None)  # as Python marks a module that cannot be imported
    with pytest.raises(cli.UserError, match=r"python -m x needs the optional 'lerobot' dependencies \(av is not "
                                            r"installed\): pip install '\.\[lerobot\]'"):
        cli.require_extra("av", "lerobot", "python -m x")
    with pytest.raises(cli.UserError, match="no_such_module_here"):
        cli.require_extra("no_such_module_here.sub", "extra")
