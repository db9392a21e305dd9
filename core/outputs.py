"""Who owns an output folder: the one policy every command that writes a folder follows.

A command that writes a folder (synthetic data, ingest, precompute, trajectories, evaluation, export,
translation) claims it first. The claim leaves a marker, `.xembody-output.json`, naming the writer, an
identity of what it writes (a config hash, an export hash: whatever makes two calls "the same job"), and,
once the call has finished, the files it wrote. Then:

- a missing or empty folder is claimed;
- a folder holding files but no marker is refused: the command did not write them;
- a folder another command wrote is refused;
- a folder this command wrote before is owned: what the marker lists (everything, if that call never
  finished) is removed, and the command says so on stderr -- unless `resume=True` and the identity is the
  same, when the files stay and the caller carries on (a translation that was stopped midway);
- files present that the finished marker does not list were put there by someone else: refused.

Every refusal is an `OutputError` naming the folder and what is in the way, with advice that works; a folder
this process cannot write (a read-only file system, no permission) is an OSError naming it, found before
anything is written (the environment's failure, exit status 1: core/cli.py).
A writer that makes its folder whole in one rename (an export) uses `claim_whole`; the ranks of a launch
writing one folder `check` it, then rank 0 claims it and the others `wait_for_claim`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from core.atomic import atomic_dir, write_text
from core.cli import UserError

MARKER = ".xembody-output.json"
_WRITING, _DONE = "writing", "done"
_SHOWN = 5  # names shown in a refusal


class OutputError(UserError):
    """An output folder that this command may not write into; the message names the folder and why."""


def _files(folder: Path) -> list[str]:
    """Every file under `folder` (relative, sorted), the marker excluded."""
    found = []
    for root, _, names in os.walk(folder):
        for name in names:
            rel = (Path(root) / name).relative_to(folder).as_posix()
            if rel != MARKER:
                found.append(rel)
    return sorted(found)


def _some(names: list[str]) -> str:
    shown = ", ".join(names[:_SHOWN])
    return shown + (f" and {len(names) - _SHOWN} more" if len(names) > _SHOWN else "")


def read_marker(folder: str | Path) -> dict | None:
    """The folder's marker, or None when it has none. A marker that does not parse is an OutputError."""
    path = Path(folder) / MARKER
    if not path.is_file():
        return None
    try:
        marker = json.loads(path.read_text())
        if not isinstance(marker, dict) or "writer" not in marker:
            raise ValueError("not an output marker")
    except ValueError as err:
        raise OutputError(f"{path}: unreadable output marker ({err}); remove the folder or choose another") from err
    return marker


@dataclasses.dataclass
class Claim:
    """A claimed output folder. `kept` lists the files a resumed earlier call left (empty otherwise).
    Call `done()` when the command has written everything; until then the folder counts as unfinished."""

    path: Path
    writer: str
    identity: str
    kept: list[str]

    def _write(self, state: str, files: list[str]) -> None:
        marker = {"writer": self.writer, "identity": self.identity, "state": state,
                  "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "files": files}
        write_text(self.path / MARKER, json.dumps(marker, indent=1) + "\n")

    def done(self) -> None:
        """Records every file now in the folder as this command's."""
        self._write(_DONE, _files(self.path))


def check_writable(folder: str | Path) -> None:
    """OSError (EROFS or EACCES) naming `folder`, or the nearest folder above it that exists, when this process
    cannot create or write files there."""
    target = Path(os.path.abspath(folder))
    while not target.exists() and target != target.parent:
        target = target.parent
    if not target.is_dir():
        return  # a file in the way: the policy's refusal names it
    if not os.access(target, os.W_OK | os.X_OK):
        code = errno.EROFS if os.statvfs(target).f_flag & os.ST_RDONLY else errno.EACCES
        raise OSError(code, os.strerror(code), str(target))


def _owned(folder: Path, writer: str, identity: str, adopt=None) -> tuple[list[str], dict | None]:
    """(the files present that `writer` wrote there before, its marker); raises the refusals."""
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{folder}: is a file, not a folder; choose a folder for the output")
    present = _files(folder) if folder.is_dir() else []
    marker = read_marker(folder) if folder.is_dir() else None
    if marker is None:
        if present and adopt is not None and adopt(folder):  # written by this writer before it left markers
            return present, {"writer": writer, "identity": "unmarked", "state": _WRITING}
        if present:
            raise OutputError(f"{folder}: not empty and not written by {writer} ({_some(present)}); "
                              f"choose an empty or new folder, or remove these files")
        check_writable(folder)
        return [], None
    other = marker["writer"]
    if other != writer:
        raise OutputError(f"{folder}: holds the output of {other}, not {writer}; choose another folder "
                          f"or remove this one")
    owned = set(present) if marker.get("state") != _DONE else set(marker.get("files", []))
    foreign = sorted(set(present) - owned)
    if foreign:
        raise OutputError(f"{folder}: holds files {writer} did not write ({_some(foreign)}); "
                          f"remove them or choose another folder")
    check_writable(folder)
    return sorted(owned & set(present)), marker


def check(folder: str | Path, *, writer: str, identity: str = "", adopt=None) -> list[str]:
    """What `claim` would meet, changing nothing: raises its OutputError, else returns the files `writer` wrote
    there before (for the ranks of a launch to check before one of them claims)."""
    return _owned(Path(folder), writer, identity, adopt)[0]


def _replacing(writer: str, gone: list[str], folder: Path, marker: dict, identity: str) -> str:
    same = marker.get("identity", "") == identity
    why = "" if same else f" (it was {marker.get('identity') or 'unnamed'}, now {identity or 'unnamed'})"
    return f"{writer}: replacing {len(gone)} files it wrote earlier in {folder}{why}"


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def claim(folder: str | Path, *, writer: str, identity: str = "", resume: bool = False,
          say=None, adopt=None) -> Claim:
    """Claims `folder` for `writer` (see the module's docstring). `say` takes the one line that reports a
    replacement or a resumption (default: stderr). `adopt(folder)`, for a folder without a marker, says whether
    it is this writer's output from before markers existed (then it is owned whole)."""
    folder = Path(folder)
    say = say or _say
    owned, marker = _owned(folder, writer, identity, adopt)
    kept: list[str] = []
    if owned:
        if resume and marker.get("identity", "") == identity:
            # A file half-written when the earlier call was killed (core.atomic's temporary name) is not kept.
            for rel in [r for r in owned if r.endswith(".tmp")]:
                (folder / rel).unlink(missing_ok=True)
            kept = [r for r in owned if not r.endswith(".tmp")]
            say(f"{writer}: resuming in {folder}: {len(kept)} files from the earlier call kept")
        else:
            for rel in owned:
                (folder / rel).unlink()
            _prune(folder)
            say(_replacing(writer, owned, folder, marker, identity))
    folder.mkdir(parents=True, exist_ok=True)
    result = Claim(folder, writer, identity, kept)
    result._write(_WRITING, [])
    return result


@contextlib.contextmanager
def claim_whole(folder: str | Path, *, writer: str, identity: str = "", say=None, adopt=None) -> Iterator[Path]:
    """Claims `folder` for a writer that makes it whole in one rename (core.atomic.atomic_dir): the refusals are
    checked first; the block writes into a temporary sibling, which is marked done inside and then replaces the
    folder, so what goes is exactly what this writer wrote there before."""
    folder = Path(folder)
    owned, marker = _owned(folder, writer, identity, adopt)
    with atomic_dir(folder) as tmp:
        yield tmp
        Claim(tmp, writer, identity, [])._write(_DONE, _files(tmp))
    if owned:
        (say or _say)(_replacing(writer, owned, folder, marker, identity))


def wait_for_claim(folder: str | Path, *, identity: str, timeout_s: float, poll_s: float = 0.5) -> None:
    """For the other ranks of a launch whose rank 0 claims `folder`: waits until its marker carries `identity`
    (so that no rank reads or writes there while rank 0 still removes an earlier call's files)."""
    deadline = time.monotonic() + timeout_s
    while True:
        marker = read_marker(folder) if Path(folder).is_dir() else None
        if marker is not None and marker.get("identity", "") == identity:
            return
        if time.monotonic() >= deadline:
            raise OutputError(f"{folder}: rank 0 did not claim it within {timeout_s:.0f} s; is it running?")
        time.sleep(poll_s)


def _prune(folder: Path) -> None:
    """Removes the empty subfolders left after the owned files went (never `folder` itself)."""
    for root, dirs, _ in os.walk(folder, topdown=False):
        for name in dirs:
            path = Path(root) / name
            if path.is_dir() and not path.is_symlink() and not any(path.iterdir()):
                path.rmdir()
