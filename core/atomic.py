"""Writes a reader never sees half of: into a temporary sibling, then one rename.

Every writer of the package goes through here: checkpoints, exports, shards, per-clip results, pointer
files. A temporary sibling is `<name>.tmp` (a directory or a file) in the same folder, so the final
`os.replace` is one rename on one file system; a crash leaves only `*.tmp`, which readers ignore and the
next write replaces.

What is renamed into place gets the modes the process's umask gives a new file or folder (0644 / 0755 under
the usual 022), whatever the library that wrote it chose: safetensors writes through a private 0600
temporary file, which would leave exported weights unreadable to the rest of a shared project's group.

A file's checksum is read here too (`sha256_of`, `stream_into`): in blocks, so a weights file is never read whole.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import stat
from collections.abc import Iterator
from pathlib import Path


def tmp_sibling(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".tmp")


def umask() -> int:
    """The process's umask, read without changing it (os.umask sets it, racing with writer threads)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def share_modes(path: str | Path) -> None:
    """Give `path` (and, for a folder, everything in it) the modes a new file or folder gets under the umask;
    symlinks are left alone."""
    path = Path(path)
    mask = umask()
    paths = [path]
    if path.is_dir() and not path.is_symlink():
        paths += [Path(root) / name for root, dirs, files in os.walk(path) for name in dirs + files]
    for p in paths:
        st = p.lstat()
        if stat.S_ISDIR(st.st_mode):
            os.chmod(p, 0o777 & ~mask)
        elif stat.S_ISREG(st.st_mode):
            os.chmod(p, (0o666 | (st.st_mode & 0o111)) & ~mask)


def replace(tmp: str | Path, final: str | Path) -> Path:
    """Move a completed `tmp` (file or directory) to `final`, replacing what was there; it gets the umask's
    modes first (`share_modes`)."""
    tmp, final = Path(tmp), Path(final)
    share_modes(tmp)
    if final.is_dir() and not final.is_symlink():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


@contextlib.contextmanager
def atomic_dir(final: str | Path) -> Iterator[Path]:
    """Yields an empty temporary directory; when the block ends without an error it becomes `final`
    (replacing an older one), otherwise it is removed and `final` is left as it was."""
    tmp = tmp_sibling(final)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    replace(tmp, final)


@contextlib.contextmanager
def atomic_file(final: str | Path) -> Iterator[Path]:
    """Yields a temporary path to write; it becomes `final` when the block ends without an error.

    A `final` that is a symlink or not a regular file (/dev/stdout, a named pipe) is yielded itself and written
    through: replacing it would replace the link or the device."""
    final = Path(final)
    if final.is_symlink() or (final.exists() and not final.is_file()):
        yield final
        return
    tmp = tmp_sibling(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    replace(tmp, final)


def write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_file(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    return write_bytes(path, text.encode("utf-8"))


def stream_into(digest, path: str | Path):
    """`digest` (a hashlib object) updated with the bytes of the file at `path`, read 16 MiB at a time."""
    with open(path, "rb") as f:
        while chunk := f.read(1 << 24):
            digest.update(chunk)
    return digest


def sha256_of(path: str | Path) -> str:
    """"sha256:<hex>" of a file's bytes."""
    return "sha256:" + stream_into(hashlib.sha256(), path).hexdigest()
