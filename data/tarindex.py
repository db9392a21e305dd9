"""Random access to the samples of a WebDataset tar: which samples a shard holds, and sample i's bytes.

A local shard is indexed once from its tar headers (no member data is read): the samples in stored
order, each a key and the byte ranges of its members, grouped as webdataset groups them (a key is the
member name up to the first dot of its last path component). Reading sample i then seeks straight to
its members, so a stream can start anywhere in a shard. Shards given as URLs or `pipe:` commands
cannot seek: they are read sequentially from the start and the samples before i are passed over
without decoding.

A tar that ends early or is damaged is indexed up to the damage: the samples wholly before it stay
usable, and `ShardIndex.error` says what stopped the index.
"""

from __future__ import annotations

import mmap
import os
import tarfile
from dataclasses import dataclass, field

from webdataset import tariterators

from data.schema import KEY, URL


@dataclass
class SampleEntry:
    key: str
    members: dict[str, tuple[int, int]]  # member suffix -> (data offset, size)


@dataclass
class ShardIndex:
    url: str
    samples: list[SampleEntry] = field(default_factory=list)
    error: str | None = None

    def __len__(self) -> int:
        return len(self.samples)


def is_local(url: str) -> bool:
    return "://" not in url and not url.startswith("pipe:")


def index_shard(url: str) -> ShardIndex:
    """Index a local tar by its headers; a damaged tar keeps the complete samples before the damage."""
    index = ShardIndex(url)
    if not is_local(url):
        raise ValueError(f"shard {url}: only local tars can be indexed; give sample counts for URLs")
    entries: list[SampleEntry] = []
    try:
        size = os.path.getsize(url)
        with tarfile.open(url, mode="r:") as tar:
            for info in tar:
                if not info.isfile():
                    continue
                key, suffix = tariterators.base_plus_ext(info.name)
                if key is None or key.startswith("__"):
                    continue
                if info.offset_data + info.size > size:
                    raise tarfile.ReadError(f"member {info.name} runs past the end of the file")
                if not entries or entries[-1].key != key:
                    entries.append(SampleEntry(key, {}))
                entries[-1].members[suffix.lower()] = (info.offset_data, info.size)  # as webdataset does
    except (tarfile.TarError, OSError, EOFError) as exc:
        index.error = f"{type(exc).__name__}: {exc}"
        if entries:
            entries.pop()  # the sample being read when the tar broke may be missing members
    index.samples = entries
    return index


def read_sample(index: ShardIndex, i: int, file=None, mapped: mmap.mmap | None = None) -> dict:
    """Raw sample i of an indexed local shard: {__key__, __url__, suffix: bytes}.

    With `mapped` (the shard's mmap, see `map_shard`) the members are read-only memoryviews of the
    page cache instead: no copy, which is what makes large precomputed samples cheap to read.
    """
    entry = index.samples[i]
    raw: dict = {KEY: entry.key, URL: index.url}
    if mapped is not None:
        view = memoryview(mapped)
        for suffix, (offset, size) in entry.members.items():
            if offset + size > len(mapped):
                raise OSError(f"{index.url}: member {entry.key}.{suffix} is cut short")
            raw[suffix] = view[offset : offset + size]
        return raw
    own = file is None
    f = open(index.url, "rb") if own else file
    try:
        for suffix, (offset, size) in entry.members.items():
            f.seek(offset)
            raw[suffix] = f.read(size)
            if len(raw[suffix]) != size:
                raise OSError(f"{index.url}: member {entry.key}.{suffix} is cut short")
    finally:
        if own:
            f.close()
    return raw


def map_shard(url: str) -> mmap.mmap:
    """A read-only memory map of a local shard (for `read_sample(..., mapped=...)`)."""
    with open(url, "rb") as f:
        return mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)


def iter_raw_samples(url: str, start: int = 0, stop: int | None = None, errors: list | None = None):
    """(position, raw sample) for positions start..stop-1 of a shard read sequentially (URLs, pipes).

    Tar errors end the shard early; they are appended to `errors` as (url, message).
    """

    def handler(exc: Exception) -> bool:
        if errors is not None:
            errors.append((url, f"{type(exc).__name__}: {exc}"))
        return False  # stop this shard

    stream = tariterators.tar_file_expander(
        tariterators.url_opener([dict(url=url)], handler=handler), handler=handler
    )
    for position, raw in enumerate(tariterators.group_by_keys(stream, handler=handler)):
        if stop is not None and position >= stop:
            return
        if position >= start:
            raw[URL] = url
            yield position, raw
