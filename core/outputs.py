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

Every refusal is an `OutputError` naming the folder and what is in the way, with advice that works.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

from core.atomic import write_text

MARKER = ".xembody-output.json"
_WRITING, _DONE = "writing", "done"
_SHOWN = 5  # names shown in a refusal


class OutputError(ValueError):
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


def claim(folder: str | Path, *, writer: str, identity: str = "", resume: bool = False,
          say=None) -> Claim:
    """Claims `folder` for `writer` (see the module's docstring). `say` takes the one line that reports a
    replacement or a resumption (default: stderr)."""
    folder = Path(folder)
    say = say or (lambda line: print(line, file=sys.stderr, flush=True))
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{folder}: is a file, not a folder; choose a folder for the output")
    present = _files(folder) if folder.is_dir() else []
    marker = read_marker(folder) if folder.is_dir() else None
    kept: list[str] = []
    if marker is None:
        if present:
            raise OutputError(f"{folder}: not empty and not written by {writer} ({_some(present)}); "
                              f"choose an empty or new folder, or remove these files")
    else:
        other = marker["writer"]
        if other != writer:
            raise OutputError(f"{folder}: holds the output of {other}, not {writer}; choose another folder "
                              f"or remove this one")
        owned = set(present) if marker.get("state") != _DONE else set(marker.get("files", []))
        foreign = sorted(set(present) - owned)
        if foreign:
            raise OutputError(f"{folder}: holds files {writer} did not write ({_some(foreign)}); "
                              f"remove them or choose another folder")
        same = marker.get("identity", "") == identity
        if resume and same:
            kept = sorted(owned & set(present))
            if kept:
                say(f"{writer}: resuming in {folder}: {len(kept)} files from the earlier call kept")
        elif owned & set(present):
            gone = sorted(owned & set(present))
            for rel in gone:
                (folder / rel).unlink()
            _prune(folder)
            why = "" if same else f" (it was {marker.get('identity') or 'unnamed'}, now {identity or 'unnamed'})"
            say(f"{writer}: replacing {len(gone)} files it wrote earlier in {folder}{why}")
    folder.mkdir(parents=True, exist_ok=True)
    result = Claim(folder, writer, identity, kept)
    result._write(_WRITING, [])
    return result


def _prune(folder: Path) -> None:
    """Removes the empty subfolders left after the owned files went (never `folder` itself)."""
    for root, dirs, _ in os.walk(folder, topdown=False):
        for name in dirs:
            path = Path(root) / name
            if path.is_dir() and not path.is_symlink() and not any(path.iterdir()):
                path.rmdir()
