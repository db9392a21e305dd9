"""What a clip went through: the provenance fields of its meta.json, and the survey of a shard set that reads them.

Every command that writes clips stamps their meta.json (`stamp`):

    provenance            the stages in order, e.g. [{"stage": "data.ingest", "source": "ph2d"},
                          {"stage": "data.trajectories"}, {"stage": "data.precompute"}]
    mask_source           all_ones (PH2D's ingest: the source has no agent mask), joint_hull (EgoDex's projected
                          hand joints), tracked (data.trajectories: SAM2), synthetic (data.synthetic's render)
    mask_coverage         the share of the clip's pixels the agent mask covers, over all its frames
    objects_source        none (no object trajectories: objects.npy is [F, 0, 9]), tracked (data.trajectories),
                          synthetic
    embodiment_image_id   the first 16 hex digits of the SHA-1 of embodiment.png's bytes: how many different
                          images an embodiment has, also once precompute has replaced the image by its features

Shards written before these fields are read from what they recorded then (`missing: [mask, objects]` is an
all-ones mask and no objects) or as `unknown`.

`survey` reads the meta.json of a shard set's samples (every one up to `max_samples`, else that many spread
evenly over the set); data/fitness.py judges what it finds (all-ones or empty masks, no objects, one image per
embodiment) for every command that reads clips, and data.inspect and data.prepare print it (`Survey.lines_of`).
"""

from __future__ import annotations

import hashlib
import json
import statistics
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from data.schema import META
from data.tarindex import ShardIndex, index_shard, is_local, iter_raw_samples

FIELDS = ("provenance", "mask_source", "mask_coverage", "objects_source", "embodiment_image_id")  # what stamp sets
MASK_SOURCES = ("all_ones", "joint_hull", "tracked", "synthetic")
OBJECT_SOURCES = ("none", "tracked", "synthetic")
UNKNOWN = "unknown"
# A mask covering less than this share of a clip's pixels (over all its frames) shows no agent: empty.
EMPTY_MASK_COVERAGE = 0.001
DEFAULT_MAX_SAMPLES = 4096  # the trainer's survey: every sample up to this many, else an even spread


def image_id(png: bytes) -> str:
    return hashlib.sha1(bytes(png)).hexdigest()[:16]


def mask_coverage(mask: np.ndarray) -> float:
    return round(float(np.asarray(mask, bool).mean()), 4) if np.asarray(mask).size else 0.0


def stamp(meta: dict, stage: str, *, mask_source: str | None = None, mask: np.ndarray | None = None,
          objects_source: str | None = None, image_png: bytes | None = None, **facts) -> dict:
    """meta with `stage` appended to its provenance (with `facts`) and the fields this stage settles (a new dict)."""
    if mask_source is not None and mask_source not in MASK_SOURCES:
        raise ValueError(f"mask_source {mask_source!r}: expected one of {MASK_SOURCES}")
    if objects_source is not None and objects_source not in OBJECT_SOURCES:
        raise ValueError(f"objects_source {objects_source!r}: expected one of {OBJECT_SOURCES}")
    out = dict(meta)
    out["provenance"] = [*meta.get("provenance", []), {"stage": stage, **facts}]
    if mask_source is not None:
        out["mask_source"] = mask_source
    if mask is not None:
        out["mask_coverage"] = mask_coverage(mask)
    if objects_source is not None:
        out["objects_source"] = objects_source
    if image_png is not None:
        out["embodiment_image_id"] = image_id(image_png)
    return out


@dataclass(frozen=True)
class ClipFacts:
    """What one clip's meta.json (and, where read, its members) says about it."""

    embodiment: str
    task: str
    stages: tuple[str, ...]
    mask_source: str
    coverage: float | None
    objects_source: str
    image_source: str
    image: str | None  # embodiment_image_id

    @property
    def empty_mask(self) -> bool:
        return self.coverage is not None and self.coverage < EMPTY_MASK_COVERAGE

    @property
    def translated(self) -> bool:
        """Written by inference.translate: its video is an edit of the source's (whose mask it keeps)."""
        return "inference.translate" in self.stages


def facts_of(meta: dict, *, image_png: bytes | None = None, mask: np.ndarray | None = None,
             objects: int | None = None) -> ClipFacts:
    """The clip's facts from its meta; the members given (decoded by data.inspect) override what meta recorded."""
    missing = meta.get("missing") if isinstance(meta.get("missing"), list) else []
    mask_source = meta.get("mask_source") or ("all_ones" if "mask" in missing else UNKNOWN)
    objects_source = meta.get("objects_source") or ("none" if "objects" in missing else UNKNOWN)
    if objects is not None and objects == 0:
        objects_source = "none"
    coverage = meta.get("mask_coverage")
    if mask is not None:
        coverage = mask_coverage(mask)
    if coverage is not None and coverage >= 1.0:  # a tracked mask over every pixel keeps no scene either
        mask_source = "all_ones"
    stages = tuple(str(s.get("stage")) for s in meta.get("provenance", []) if isinstance(s, dict))
    return ClipFacts(embodiment=str(meta.get("embodiment", UNKNOWN)), task=str(meta.get("task", UNKNOWN)),
                     stages=stages, mask_source=mask_source,
                     coverage=None if coverage is None else float(coverage), objects_source=objects_source,
                     image_source=str(meta.get("embodiment_image_source", "unrecorded")),
                     image=image_id(image_png) if image_png is not None else meta.get("embodiment_image_id"))


@dataclass
class Survey:
    """The facts of the clips surveyed, gathered per embodiment."""

    of: int = 0  # samples in the set (clips < of: an even spread was read)
    per_embodiment: dict[str, list[ClipFacts]] = field(default_factory=dict)
    unreadable: int = 0  # samples whose meta.json did not parse

    @property
    def clips(self) -> int:
        return sum(len(group) for group in self.per_embodiment.values())

    def add(self, facts: ClipFacts) -> None:
        self.per_embodiment.setdefault(facts.embodiment, []).append(facts)

    def all(self) -> list[ClipFacts]:
        return [f for group in self.per_embodiment.values() for f in group]

    def to_dict(self) -> dict:
        """Per embodiment: clips, stages, mask sources, coverage (min, mean, max), empty masks, objects, image sources,
        images."""
        out = {}
        for name, group in sorted(self.per_embodiment.items()):
            cover = [f.coverage for f in group if f.coverage is not None]
            out[name] = {
                "clips": len(group),
                "stages": _counts(" -> ".join(f.stages) or "unrecorded" for f in group),
                "mask_sources": _counts(f.mask_source for f in group),
                "mask_coverage": None if not cover else {"min": min(cover), "mean": round(statistics.fmean(cover), 4),
                                                         "max": max(cover)},
                "empty_masks": sum(f.empty_mask for f in group),
                "objects": _counts(f.objects_source for f in group),
                "image_sources": _counts(f.image_source for f in group),
                "images": len({f.image for f in group if f.image is not None}),
            }
        return {"clips": self.clips, "of": self.of, "unreadable": self.unreadable, "per_embodiment": out}

    @staticmethod
    def lines_of(d: dict, indent: str = "  ") -> list[str]:
        """The text of a survey's `to_dict()` (data.inspect's report keeps the dict; data/fitness.py adds what the
        commands make of it)."""
        spread = "" if d["clips"] >= d["of"] else f" (an even spread of the {d['of']} in the set)"
        lines = [f"provenance of {d['clips']} clips{spread}, per embodiment:"]
        for name, e in d["per_embodiment"].items():
            cover = e["mask_coverage"]
            cover = "unrecorded" if cover is None else f"{cover['min']:.3f} / {cover['mean']:.3f} / {cover['max']:.3f}"
            lines += [f"{indent}{name}: {e['clips']} clips",
                      f"{indent}  stages          " + ", ".join(f"{k} ({v})" for k, v in e["stages"].items()),
                      f"{indent}  mask            " + ", ".join(f"{k} {v}" for k, v in e["mask_sources"].items())
                      + f"; coverage min / mean / max {cover}; {e['empty_masks']} empty",
                      f"{indent}  objects         " + ", ".join(f"{k} {v}" for k, v in e["objects"].items()),
                      f"{indent}  image sources   " + ", ".join(f"{k} {v}" for k, v in e["image_sources"].items())
                      + f"; {e['images']} different images"]
        return lines


def _counts(values) -> dict:
    return dict(sorted(Counter(values).items()))


def _spread(total: int, wanted: int) -> set[int]:
    return set(range(total)) if total <= wanted else {(i * total) // wanted for i in range(wanted)}


def survey(urls: list[str], *, indexes: dict[str, ShardIndex] | None = None,
           max_samples: int = DEFAULT_MAX_SAMPLES) -> Survey:
    """The meta.json facts of the set's samples: every one when there are at most max_samples, else that many
    spread evenly (local shards are read by their tar index, one member a sample; URLs sequentially)."""
    indexes = dict(indexes or {})
    for url in urls:
        if url not in indexes and is_local(url):
            indexes[url] = index_shard(url)
    counted = [len(indexes[u]) if u in indexes else None for u in urls]
    total = sum(c for c in counted if c is not None)
    wanted = _spread(total, max_samples)
    result, offset = Survey(of=total), 0
    for url, count in zip(urls, counted):
        if count is None:  # a URL or pipe: read on until max_samples are surveyed
            for _, raw in iter_raw_samples(url):
                if result.clips >= max_samples:
                    break
                _add(result, raw.get(META))
            continue
        positions = [i for i in range(count) if offset + i in wanted]
        offset += count
        if not positions:
            continue
        index = indexes[url]
        with open(url, "rb") as f:
            for i in positions:
                member = index.samples[i].members.get(META)
                if member is None:
                    result.unreadable += 1
                    continue
                f.seek(member[0])
                _add(result, f.read(member[1]))
    return result


def _add(result: Survey, raw_meta) -> None:
    try:
        meta = json.loads(bytes(raw_meta).decode("utf-8"))
        if not isinstance(meta, dict):
            raise ValueError("not an object")
    except (TypeError, ValueError, UnicodeDecodeError):
        result.unreadable += 1
        return
    result.add(facts_of(meta))

