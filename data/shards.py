"""Shard sets: listing them and writing them.

A shard set is WebDataset tars (`shard-000000.tar`, ... for the sets this package writes, with a
manifest.json beside them). Every tar the package writes goes through here: its members get the
fixed mtime TAR_MTIME (the same samples give the same bytes), and the tar is written under a
temporary sibling name and renamed once complete (core.atomic), so that a reader listing `*.tar`
never sees half a shard.

    list_shards(spec)          a directory, glob or brace pattern -> shard paths/URLs
    write_shard(path)          one tar, written atomically (a TarWriter in a `with` block)
    ShardSetWriter(out, ...)   samples -> numbered shards, rolled over by sample count and/or bytes
    write_manifest(out, m)     OUT/manifest.json, written atomically
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
from collections.abc import Iterator
from pathlib import Path

import webdataset as wds
from braceexpand import braceexpand

from core.atomic import atomic_file, write_text

TAR_MTIME = 1_577_836_800  # fixed member mtime (2020-01-01): same input, same tars
SHARD_PATTERN = "shard-%06d.tar"
MANIFEST = "manifest.json"


def list_shards(spec: str) -> list[str]:
    """A directory (its *.tar, sorted), a glob, or a brace pattern -> shard paths/URLs.

    Local paths must exist; URLs (`scheme://...`, `pipe:...`) are passed through unchecked.
    """
    if os.path.isdir(spec):
        shards = sorted(glob.glob(os.path.join(glob.escape(spec), "*.tar")))
    elif any(c in spec for c in "*?[") and "://" not in spec:
        shards = sorted(glob.glob(spec))
    else:
        shards = list(braceexpand(spec))
    local = "://" not in spec and not spec.startswith("pipe:")
    if not shards or (shards == [spec] and local and not os.path.exists(spec)):
        raise FileNotFoundError(f"no shards match {spec!r} (not a directory of .tar files, a glob or a brace pattern)")
    for shard in shards:
        if "://" not in shard and not shard.startswith("pipe:") and not os.path.isfile(shard):
            raise FileNotFoundError(f"shard {shard!r} (from {spec!r}) does not exist")
    return shards


def shard_name(url: str) -> str:
    """The file name an output shard made from input shard `url` gets (a path, URL or `pipe:` command)."""
    return os.path.basename(url.rstrip("/").split(" ")[-1]) or "shard.tar"


@contextlib.contextmanager
def write_shard(path: str | Path, *, mtime: float = TAR_MTIME) -> Iterator[wds.TarWriter]:
    """A TarWriter whose tar becomes `path` when the block ends without an error (removed otherwise)."""
    with atomic_file(path) as tmp, open(tmp, "wb") as stream:
        writer = wds.TarWriter(stream, mtime=mtime)
        try:
            yield writer
        finally:
            writer.close()


class ShardSetWriter:
    """Samples -> OUT/shard-000000.tar, shard-000001.tar, ..., each written with `write_shard`.

    A new shard starts before a sample once the current one holds `max_count` samples or `max_bytes`
    bytes of member data (either limit, both, or neither: one shard). The first shard opens on the
    first sample, so nothing written means no shard. `names` lists the finished shards (file names,
    in order) for the manifest. As a context manager, a block ending in an error discards the shard
    in progress (the finished ones stay).
    """

    def __init__(self, out: str | Path, *, max_count: int | None = None, max_bytes: float | None = None,
                 pattern: str = SHARD_PATTERN, mtime: float = TAR_MTIME):
        self.out, self.pattern, self.mtime = str(out), pattern, mtime
        self.max_count, self.max_bytes = max_count, max_bytes
        self.names: list[str] = []
        self._shard: contextlib.ExitStack | None = None
        self._writer: wds.TarWriter | None = None
        self._name = ""
        self._count = self._bytes = 0

    def write(self, sample: dict) -> None:
        if self._writer is None or self._full():
            self._next()
        self._bytes += self._writer.write(sample)
        self._count += 1

    def close(self) -> None:
        self._finish()

    def __enter__(self) -> ShardSetWriter:
        return self

    def __exit__(self, *exc_info) -> None:
        self._finish(*exc_info)

    def _full(self) -> bool:
        return ((self.max_count is not None and self._count >= self.max_count)
                or (self.max_bytes is not None and self._bytes >= self.max_bytes))

    def _next(self) -> None:
        self._finish()
        self._name = self.pattern % len(self.names)
        self._shard = contextlib.ExitStack()
        self._writer = self._shard.enter_context(write_shard(os.path.join(self.out, self._name), mtime=self.mtime))
        self._count = self._bytes = 0

    def _finish(self, *exc_info) -> None:
        """Close the shard in progress: renamed into place, or (with an exception) removed."""
        if self._shard is None:
            return
        shard, self._shard, self._writer = self._shard, None, None
        shard.__exit__(*(exc_info or (None, None, None)))
        if not exc_info or exc_info[0] is None:
            self.names.append(self._name)


def write_manifest(out: str | Path, manifest: dict) -> Path:
    """OUT/manifest.json (indented, keys sorted), written atomically."""
    return write_text(Path(out) / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True))
