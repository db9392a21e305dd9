"""Shard sets: listing them.

A shard set is WebDataset tars (`shard-000000.tar`, ... for the sets this package writes, with a
manifest.json beside them).

    list_shards(spec)          a directory, glob or brace pattern -> shard paths/URLs
"""

from __future__ import annotations

import glob
import os

from braceexpand import braceexpand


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
