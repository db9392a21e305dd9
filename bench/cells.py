"""The benchmark's cells, each stored under the key of what it consumed.

A cell is one variant trained from one seed and evaluated at one step count. Its key has two halves:

- training: the variant's resolved config (`config_part`: where the run sits and reads left out, the step count
  too, since the schedule it was trained through is its own part, and the settings the objective calls inert for
  this config pruned), the schedule (the step counts it was trained through: 40 -> 200 is a resumed run, kept apart
  from 200 straight), the digest of the training data, the backbone's weights digest, the library versions and the
  normalised source of the code that trains and exports (bench/fit.py and what it imports);
- evaluation: the evaluation's settings (those that decide the figures), the digest of the held-out data and the
  code that evaluates (bench/measure.py and what it imports).

A cell whose key is stored is reused as it is; any change to what it consumed makes another key, and so a cell
computed anew; a comment or a docstring changes no key (bench/keys.py). `Store` keeps one JSON file a key.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from bench import keys
from core import atomic
from core.config import LOCATION, RESUMABLE_CHANGES, Config
from core.config_io import to_dict
from train.objective import inert_settings

FIT_CODE, MEASURE_CODE = ("bench.fit",), ("bench.measure",)
# What decides a run's weights besides the resumable changes: the sampler an export records (the evaluation samples
# with it). Every other resumable change (where a run reads its weights and data, how it logs, checkpoints and is
# validated, how far it trains: the schedule holds that) leaves the trained weights alone.
MEASURED_RESUMABLE = ("sampler",)
# An untrained variant (the VACE baseline) consumes only the backbone, the clip shape and the sampler.
UNTRAINED_KEEP = ("model", "sampler", "data.num_frames", "data.height", "data.width", "data.mask")


@dataclass(frozen=True, order=True)
class Cell:
    seed: int
    variant: str
    steps: int

    def __str__(self) -> str:
        return f"{self.variant}@{self.steps} (seed {self.seed})"


def _drop(tree: dict, dotted: str) -> None:
    *parents, leaf = dotted.split(".")
    node = tree
    for p in parents:
        node = node.get(p) if isinstance(node, dict) else None
    if isinstance(node, dict):
        node.pop(leaf, None)


def _keep(tree: dict, kept: tuple[str, ...]) -> dict:
    out: dict = {}
    for dotted in kept:
        *parents, leaf = dotted.split(".")
        src, dst = tree, out
        for p in parents:
            src, dst = src[p], dst.setdefault(p, {})
        dst[leaf] = src[leaf]
    return out


def config_part(cfg: Config, *, trains: bool) -> dict:
    """The part of a resolved config a cell's weights depend on (see the module docstring)."""
    tree = to_dict(cfg)
    if not trains:
        return _keep(tree, UNTRAINED_KEEP)
    for dotted in (*LOCATION, *(k for k in RESUMABLE_CHANGES if k not in MEASURED_RESUMABLE), *inert_settings(cfg)):
        _drop(tree, dotted)
    return tree


def training_key(*, config: dict, schedule: tuple[int, ...], data: str, backbone: str, versions: dict) -> dict:
    """The parts of a cell's training half (the schedule: the step counts up to the cell's own)."""
    return dict(config=config, schedule=list(schedule), train_data=data, backbone=backbone, versions=versions,
                code=keys.code_digests(FIT_CODE))


def evaluation_key(*, settings: dict, held_out: str) -> dict:
    return dict(settings=settings, held_out=held_out, code=keys.code_digests(MEASURE_CODE))


def cell_key(training: dict, evaluation: dict) -> str:
    return keys.digest(dict(training=training, evaluation=evaluation))


def differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """The dotted names of the entries two key parts disagree on (for saying why a cell is computed anew)."""
    out = []
    for name in sorted(set(a) | set(b)):
        x, y = a.get(name), b.get(name)
        if isinstance(x, dict) and isinstance(y, dict):
            out += differences(x, y, f"{prefix}{name}.")
        elif x != y:
            out.append(f"{prefix}{name}")
    return out


class Store:
    """One JSON file a key under `folder`: {key, cell, parts, values, seconds, commit, machine, date}."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)

    def _path(self, key: str) -> Path:
        return self.folder / f"{key}.json"

    def get(self, key: str) -> dict | None:
        path = self._path(key)
        return json.loads(path.read_text()) if path.is_file() else None

    def put(self, key: str, cell: Cell, parts: dict, values: dict, *, seconds: float, provenance: dict) -> dict:
        record = dict(key=key, cell=dict(seed=cell.seed, variant=cell.variant, steps=cell.steps), parts=parts,
                      values=values, seconds=round(seconds, 1), date=time.strftime("%Y-%m-%d"), **provenance)
        self.folder.mkdir(parents=True, exist_ok=True)
        atomic.write_text(self._path(key), json.dumps(record, indent=1, default=str))
        return record

    def records(self) -> list[dict]:
        return [json.loads(p.read_text()) for p in sorted(self.folder.glob("*.json"))] if self.folder.is_dir() else []

    def why_new(self, cell: Cell, parts: dict) -> str:
        """Why `cell` has no stored value under these parts: what differs from the newest stored record of the same
        cell (another variant's, seed's or step count's record says nothing), or that none is stored."""
        same = [r for r in self.records() if r["cell"] == dict(seed=cell.seed, variant=cell.variant, steps=cell.steps)]
        if not same:
            return "not computed before"
        newest = max(same, key=lambda r: (r.get("date", ""), r.get("seconds", 0)))
        changed = differences(newest["parts"], parts)
        return "changed: " + ", ".join(changed[:6]) + (f" and {len(changed) - 6} more" if len(changed) > 6 else "")
