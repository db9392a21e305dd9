"""The training stream: sharded, shuffled, split across ranks and loader workers, resumable mid-epoch.

The plan of an epoch is a pure function of (shard list, sample counts, seed, epoch):

1. Shard order: a permutation drawn from (seed, epoch) (the listed order without `shuffle`).
   The epoch's sequence G is every sample of every shard in that order.
2. Ranks: the part of G still to be read (all of it at the start of an epoch) is cut into `world_size`
   contiguous pieces of equal length, a multiple of `batch_size`. Every rank therefore yields the same
   number of batches, whatever the shard sizes. **Remainder:** the last
   `len(G) mod (world_size * batch_size)` samples of the epoch are not read in it (fewer than
   world_size * batch_size); they are read in other epochs, where the shard order differs.
3. Chunks: a rank's piece is read in chunks of `chunk_size` consecutive samples; each chunk is
   shuffled by a permutation seeded from (seed, epoch, its first position in G), the in-shard
   shuffle. Chunk k of a rank goes to loader worker k mod num_workers, and torch's DataLoader hands
   back worker outputs round-robin, so batches come out in the same order for any number of workers.
4. Clips: each decoded sample is cut to `num_frames` at `fps` and resized/cropped to height x width
   (data/clips.py), with a start frame drawn from (seed, epoch, the sample's position in G).

The position of a rank is (chunk, offset within the shuffled chunk, batches yielded). `state_dict()`
returns the positions of every rank (gathered across processes when torch.distributed is up) with the
plan they refer to. Loaded on the same number of ranks (same batch and chunk size) every rank goes on
exactly where it was: the next batches are the ones the uninterrupted stream would have yielded.
Loaded on a different number of ranks, the unread part of the epoch is re-split across the new
ranks: nothing is repeated, and besides the new split's remainder (as in 2) the unread rest of each
old rank's current chunk (fewer than chunk_size samples per old rank) is dropped from this epoch.

Bad data (data/schema.py's checks, clips too short, unreadable tars) is skipped without a pause,
counted in `stats`, and logged with shard and key. A rank that loses samples to bad data reads on
into its piece again from the start (in a fresh shuffle), so step counts stay equal across ranks; a
run whose bad fraction exceeds `max_bad_fraction` (after `min_samples_for_bad_check` samples) stops
with a DataError naming the last bad samples.
"""

from __future__ import annotations

import bisect
import hashlib
import json
import logging
import signal
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from core.cli import UserError
from data.clips import cut_clip
from data.collate import collate
from data.schema import FEATURES, SampleError, decode_precomputed, decode_sample, is_precomputed
from data.shards import list_shards
from data.tarindex import ShardIndex, index_shard, is_local, iter_raw_samples, map_shard, read_sample

log = logging.getLogger(__name__)
STATE_VERSION = 1


class DataError(UserError):
    """The data cannot feed the run (too much of it is bad, or a stream state that does not fit)."""


@dataclass
class StreamStats:
    samples: int = 0  # good samples decoded into batches or buffered
    bad: int = 0
    batches: int = 0
    bad_shards: int = 0  # shards that failed to open or are damaged (their complete samples are still read)
    last_bad: list[tuple[str, str, str]] = field(default_factory=list)  # (shard, key, why), the last 20

    def record_bad(self, url: str, key: str, why: str) -> None:
        self.bad += 1
        self.last_bad = (self.last_bad + [(url, key, why)])[-20:]

    @property
    def bad_fraction(self) -> float:
        seen = self.samples + self.bad
        return self.bad / seen if seen else 0.0


def _rng(*parts) -> np.random.Generator:
    return np.random.default_rng([int(p) for p in parts])


def shard_order(num_shards: int, *, seed: int, epoch: int, shuffle: bool) -> list[int]:
    if not shuffle:
        return list(range(num_shards))
    return _rng(seed, epoch, 0).permutation(num_shards).tolist()


def _merge(ranges: list[tuple[int, int]]) -> list[tuple[int, int]]:
    out: list[list[int]] = []
    for a, b in sorted(r for r in ranges if r[1] > r[0]):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def _take(ranges: list[tuple[int, int]], start: int, stop: int) -> list[tuple[int, int]]:
    """Positions start..stop-1 of the sequence that concatenates `ranges`, as ranges of G."""
    out, offset = [], 0
    for a, b in ranges:
        n = b - a
        lo, hi = max(start - offset, 0), min(stop - offset, n)
        if lo < hi:
            out.append((a + lo, a + hi))
        offset += n
        if offset >= stop:
            break
    return out


@dataclass(frozen=True)
class Session:
    """How the unread part of an epoch is split: which G ranges, over how many ranks, in what units."""

    ranges: tuple[tuple[int, int], ...]
    world_size: int
    batch_size: int
    chunk_size: int

    @property
    def piece_len(self) -> int:
        total = sum(b - a for a, b in self.ranges)
        return total // (self.world_size * self.batch_size) * self.batch_size

    @property
    def num_batches(self) -> int:
        return self.piece_len // self.batch_size

    @property
    def num_chunks(self) -> int:
        return -(-self.piece_len // self.chunk_size)

    def piece(self, rank: int) -> list[tuple[int, int]]:
        n = self.piece_len
        return _take(list(self.ranges), rank * n, (rank + 1) * n)

    def chunk(self, rank: int, c: int) -> list[tuple[int, int]]:
        """G ranges of chunk c of a rank's piece (c past the last chunk wraps around)."""
        c = c % self.num_chunks
        return _take(self.piece(rank), c * self.chunk_size, min((c + 1) * self.chunk_size, self.piece_len))

    def to_dict(self) -> dict:
        return dict(ranges=[list(r) for r in self.ranges], world_size=self.world_size,
                    batch_size=self.batch_size, chunk_size=self.chunk_size)

    @staticmethod
    def from_dict(d: dict) -> "Session":
        return Session(tuple(tuple(r) for r in d["ranges"]), d["world_size"], d["batch_size"], d["chunk_size"])


@dataclass
class Position:
    chunk: int = 0  # next chunk to read (may pass num_chunks: the piece is being re-read)
    offset: int = 0  # samples of that (shuffled) chunk already consumed
    batches: int = 0  # batches yielded in this session


class _ChunkReader(IterableDataset):
    """Worker side: reads, decodes and cuts the chunks of one rank, from a starting chunk and offset."""

    def __init__(self, stream: "ShardStream", epoch: int, session: Session, start: Position):
        self.stream, self.epoch, self.session, self.start = stream, epoch, session, start

    def __iter__(self):
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        c = self.start.chunk + worker
        while True:
            yield self.stream._read_chunk(self.epoch, self.session, c,
                                          self.start.offset if c == self.start.chunk else 0)
            c += workers


class ShardStream:
    """Iterate collated batches (data/collate.py's format) forever, epoch after epoch; see the module doc."""

    def __init__(
        self,
        shards: str | Sequence[str],
        *,
        batch_size: int,
        seed: int,
        num_frames: int,
        height: int,
        width: int,
        fps: float = 15.0,
        rank: int = 0,
        world_size: int = 1,
        num_workers: int = 0,
        shuffle: bool = True,
        chunk_size: int = 64,
        max_bad_fraction: float = 0.05,
        min_samples_for_bad_check: int = 50,
        counts: dict[str, int] | None = None,
        mask_kind: str = "tracked",
    ):
        if batch_size < 1 or chunk_size < 1 or world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"bad stream layout: batch_size={batch_size} chunk_size={chunk_size} "
                             f"rank={rank} world_size={world_size}")
        self.urls = list_shards(shards) if isinstance(shards, str) else list(shards)
        self.batch_size, self.seed, self.rank, self.world_size = batch_size, seed, rank, world_size
        self.num_frames, self.height, self.width, self.fps = num_frames, height, width, fps
        self.mask_kind = mask_kind
        self.num_workers, self.shuffle, self.chunk_size = num_workers, shuffle, chunk_size
        self.max_bad_fraction, self.min_samples_for_bad_check = max_bad_fraction, min_samples_for_bad_check
        self.indexes: dict[str, ShardIndex] = {}
        self.counts = []
        for url in self.urls:
            if counts is not None and url in counts:
                self.counts.append(int(counts[url]))
            elif is_local(url):
                index = self.indexes[url] = index_shard(url)
                if index.error:
                    log.warning("shard %s: %s; using its %d complete samples", url, index.error, len(index))
                self.counts.append(len(index))
            else:
                self.counts.append(sum(1 for _ in iter_raw_samples(url)))
        self.index_errors = {u: i.error for u, i in self.indexes.items() if i.error}
        self.stats = StreamStats(bad_shards=len(self.index_errors))
        self.epoch = 0
        self.session: Session | None = None
        self.position = Position()
        self._order_cache: tuple = (None, None, None)

    @property
    def kind(self) -> str:
        """'precomputed' or 'raw' from the first sample of the first non-empty indexed shard ('raw' if none)."""
        for index in self.indexes.values():
            if len(index):
                return "precomputed" if FEATURES in index.samples[0].members else "raw"
        return "raw"

    # ------------------------------------------------------------------ plan
    @property
    def digest(self) -> str:
        text = json.dumps([self.urls, self.counts])
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def _order(self, epoch: int) -> tuple[list[int], list[int]]:
        """(shard order, start of each shard in G) of an epoch."""
        if self._order_cache[0] != epoch:
            order = shard_order(len(self.urls), seed=self.seed, epoch=epoch, shuffle=self.shuffle)
            starts = np.concatenate([[0], np.cumsum([self.counts[s] for s in order])]).astype(int).tolist()
            self._order_cache = (epoch, order, starts)
        return self._order_cache[1], self._order_cache[2]

    def _new_session(self, ranges: list[tuple[int, int]] | None = None) -> Session:
        if ranges is None:
            ranges = [(0, sum(self.counts))]
        return Session(tuple(ranges), self.world_size, self.batch_size, self.chunk_size)

    def _locate(self, epoch: int, g: int) -> tuple[str, int]:
        order, starts = self._order(epoch)
        j = bisect.bisect_right(starts, g) - 1
        return self.urls[order[j]], g - starts[j]

    # ------------------------------------------------------------------ worker side
    def _read_chunk(self, epoch: int, session: Session, c: int, skip: int) -> dict:
        positions = [g for a, b in session.chunk(self.rank, c) for g in range(a, b)]
        if self.shuffle:
            lap = c // session.num_chunks
            positions = [positions[i] for i in _rng(self.seed, epoch, 1, positions[0], lap).permutation(len(positions))]
        out, bad = [], []
        by_shard: dict[str, list[tuple[int, int]]] = {}
        for k, g in enumerate(positions):
            if k >= skip:
                url, i = self._locate(epoch, g)
                by_shard.setdefault(url, []).append((i, k))
        raw_by_k: dict[int, dict | Exception] = {}
        for url, wanted in by_shard.items():
            raw_by_k.update(self._read_raw(url, wanted))
        for k in range(skip, len(positions)):
            raw = raw_by_k.get(k)
            sample = None
            if isinstance(raw, dict):
                try:
                    if is_precomputed(raw):
                        sample = self._check_precomputed(decode_precomputed(raw))
                    else:
                        sample = cut_clip(decode_sample(raw), num_frames=self.num_frames, fps=self.fps,
                                          height=self.height, width=self.width,
                                          rng=_rng(self.seed, epoch, 2, positions[k]),
                                          mask_kind=self.mask_kind)
                except SampleError as exc:
                    bad.append((exc.url or "?", exc.key or "?", str(exc)))
            else:
                url, i = self._locate(epoch, positions[k])
                bad.append((url, f"#{i}", str(raw) if raw is not None else "sample not found in shard"))
            out.append((k, sample))
        return dict(chunk=c, size=len(positions), samples=out, bad=bad)

    def _check_precomputed(self, sample: dict) -> dict:
        clip = sample["meta"]["clip"]
        want = dict(num_frames=self.num_frames, height=self.height, width=self.width, fps=self.fps,
                    mask=self.mask_kind)
        if {k: clip.get(k, "tracked" if k == "mask" else None) for k in want} != want:
            raise SampleError(url=sample["url"], key=sample["key"], member="meta.json",
                              problem=f"precomputed for {clip}, the stream is set to {want}")
        return sample

    def _read_raw(self, url: str, wanted: list[tuple[int, int]]) -> dict[int, dict | Exception]:
        """{chunk slot k: raw sample or the error} for (index in shard i, slot k) pairs of one shard."""
        got: dict[int, dict | Exception] = {}
        index = self.indexes.get(url)
        if index is not None:
            try:
                mapped = map_shard(url)
            except (OSError, ValueError) as exc:  # ValueError: an empty file cannot be mapped
                return {k: exc for _, k in wanted}
            for i, k in wanted:
                if i < len(index):
                    try:
                        got[k] = read_sample(index, i, mapped=mapped)
                    except OSError as exc:
                        got[k] = exc
                else:
                    got[k] = SampleError(url=url, key=None, member=None, problem=f"shard has no sample #{i}")
            return got
        slots = dict(wanted)
        errors: list = []
        for i, raw in iter_raw_samples(url, min(slots), max(slots) + 1, errors=errors):
            if i in slots:
                got[slots[i]] = raw
        for i, k in wanted:
            if k not in got:
                got[k] = RuntimeError(f"unreadable ({errors[-1][1] if errors else 'shard ended early'})")
        return got

    # ------------------------------------------------------------------ main side
    def _chunks(self, epoch: int, session: Session, start: Position) -> Iterator[dict]:
        reader = _ChunkReader(self, epoch, session, start)
        if self.num_workers == 0:
            yield from reader
            return
        yield from DataLoader(reader, batch_size=None, num_workers=self.num_workers, prefetch_factor=2,
                              worker_init_fn=_ignore_interrupts)

    def _check_bad(self) -> None:
        s = self.stats
        if s.samples + s.bad >= self.min_samples_for_bad_check and s.bad_fraction > self.max_bad_fraction:
            raise DataError(
                f"{s.bad} of {s.samples + s.bad} samples were bad ({s.bad_fraction:.1%} > "
                f"max_bad_fraction {self.max_bad_fraction:.1%}); last: {s.last_bad[-3:]}"
            )

    def __iter__(self) -> Iterator[dict]:
        while True:
            if self.session is None:
                self.session, self.position = self._new_session(), Position()
            session = self.session
            if session.num_batches == 0:
                raise DataError(f"{sum(self.counts)} samples in {len(self.urls)} shards cannot make one batch of "
                                f"{self.batch_size} on each of {self.world_size} ranks")
            if self.position.batches < session.num_batches:
                yield from self._epoch_batches(session)
            self.epoch, self.session, self.position = self.epoch + 1, None, Position()

    def _epoch_batches(self, session: Session) -> Iterator[dict]:
        buffer: list[dict] = []
        start = Position(self.position.chunk, self.position.offset, self.position.batches)
        batches = start.batches
        good_in_lap, chunks_in_lap = 0, 0
        for item in self._chunks(self.epoch, session, start):
            for url, key, why in item["bad"]:
                log.warning("skipping bad sample: %s", why if url in why else f"{url} {key}: {why}")
                self.stats.record_bad(url, key, why)
            for k, sample in item["samples"]:
                if sample is None:
                    continue
                buffer.append(sample)
                good_in_lap += 1
                if len(buffer) == self.batch_size:
                    batches += 1
                    done_chunk = k + 1 >= item["size"]
                    self.position = Position(item["chunk"] + done_chunk, 0 if done_chunk else k + 1, batches)
                    self.stats.samples += len(buffer)
                    self.stats.batches += 1
                    batch = collate(buffer)
                    batch["epoch"] = self.epoch
                    buffer = []
                    yield batch
                    if batches >= session.num_batches:
                        return
            self._check_bad()
            chunks_in_lap += 1
            if chunks_in_lap >= session.num_chunks:
                if good_in_lap == 0:
                    raise DataError(f"rank {self.rank}: a whole pass over its {session.piece_len} samples of epoch "
                                    f"{self.epoch} gave no usable sample; last bad: {self.stats.last_bad[-3:]}")
                good_in_lap, chunks_in_lap = 0, 0

    # ------------------------------------------------------------------ state
    def local_state(self) -> dict:
        p = self.position
        return dict(chunk=p.chunk, offset=p.offset, batches=p.batches,
                    samples=self.stats.samples, bad=self.stats.bad)

    def state_dict(self, gather: bool = True) -> dict:
        """The stream position of every rank and the plan it refers to (a collective when distributed)."""
        mine = self.local_state()
        if gather and self.world_size > 1 and torch.distributed.is_available() and torch.distributed.is_initialized():
            positions: list = [None] * self.world_size
            torch.distributed.all_gather_object(positions, mine)
        else:
            positions = [mine if r == self.rank else None for r in range(self.world_size)]
        session = self.session or self._new_session()
        return dict(version=STATE_VERSION, digest=self.digest, seed=self.seed, shuffle=self.shuffle,
                    epoch=self.epoch, session=session.to_dict(), positions=positions)

    def load_state_dict(self, state: dict) -> None:
        if state.get("version") != STATE_VERSION:
            raise DataError(f"stream state version {state.get('version')} is not {STATE_VERSION}")
        if state["digest"] != self.digest:
            raise DataError("stream state is for another shard set (shard list or sample counts differ); "
                            "resume with the same data.shards or start the stream afresh")
        if state["seed"] != self.seed or state["shuffle"] != self.shuffle:
            raise DataError(f"stream state has seed {state['seed']} / shuffle {state['shuffle']}, "
                            f"this stream {self.seed} / {self.shuffle}")
        self.epoch = state["epoch"]
        old = Session.from_dict(state["session"])
        positions = state["positions"]
        layout_same = ((old.world_size, old.batch_size, old.chunk_size)
                       == (self.world_size, self.batch_size, self.chunk_size))
        if layout_same and positions[self.rank] is not None:
            p = positions[self.rank]
            self.session = old
            self.position = Position(p["chunk"], p["offset"], p["batches"])
            self.stats.samples, self.stats.bad = p["samples"], p["bad"]
            return
        if any(p is None for p in positions):
            raise DataError("stream state lacks some ranks' positions; take it with state_dict() on every rank")
        remaining: list[tuple[int, int]] = []
        for r, p in enumerate(positions):
            if p["batches"] >= old.num_batches or p["chunk"] >= old.num_chunks:
                continue  # done with its piece (or re-reading it after bad samples)
            first = p["chunk"] + (1 if p["offset"] > 0 else 0)
            piece = old.piece(r)
            remaining += _take(piece, first * old.chunk_size, old.piece_len)
        self.session = self._new_session(_merge(remaining))
        self.position = Position()
        self.stats.samples = sum(p["samples"] for p in positions) // self.world_size
        self.stats.bad = sum(p["bad"] for p in positions) // self.world_size
        if self.session.num_batches == 0:  # too little left of this epoch for one batch per rank
            self.epoch, self.session = self.epoch + 1, None


def _ignore_interrupts(worker_id: int) -> None:
    """Loader workers ignore Ctrl-C (the terminal sends it to them too): the training process decides what it
    means (train/preemption.py: save at the step boundary), and needs its workers until then."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
