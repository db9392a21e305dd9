"""The benchmark's variants and the paper's departures, read from bench/variants.yaml (the one source of both)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import yaml

from bench.keys import ROOT

VARIANTS_FILE = ROOT / "bench" / "variants.yaml"


@dataclass(frozen=True)
class Variant:
    """One objective of the benchmark: its settings on top of configs/demo.yaml; `trains` False: nothing trained."""

    slug: str
    label: str
    overrides: tuple[str, ...]
    trains: bool = True


@dataclass(frozen=True)
class Departure:
    """A default of the objective that departs from the paper, and the overrides that give the paper's form."""

    name: str
    paper: str
    default: str
    overrides: tuple[str, ...]


def _flatten(tree: dict, prefix: str = "") -> list[str]:
    out = []
    for key, value in tree.items():
        if isinstance(value, dict):
            out += _flatten(value, f"{prefix}{key}.")
        else:
            out.append(f"{prefix}{key}="
                       f"{'null' if value is None else str(value).lower() if isinstance(value, bool) else value}")
    return out


def config_overrides(path: Path) -> tuple[str, ...]:
    """A config file's settings as dot-list overrides, less its `base` chain and its run name."""
    tree = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    tree.pop("base", None)
    tree.get("train", {}).pop("name", None)
    if tree.get("train") == {}:
        tree.pop("train")
    return tuple(_flatten(tree))


@dataclass(frozen=True)
class Catalogue:
    variants: dict[str, Variant]
    ablations: tuple[str, ...]
    departures: tuple[Departure, ...]


def load(path: Path = VARIANTS_FILE) -> Catalogue:
    """Every variant (the file's, then `paper_<name>` per departure and `paper_form`), the default variants and the
    departures; ValueError naming the file and the entry when one is malformed."""
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
        variants = {}
        for i, entry in enumerate(raw["variants"]):
            where = f"{path}: variant {i + 1}"
            if set(entry) - {"slug", "label", "set", "config", "trains"} or ("set" in entry) == ("config" in entry):
                raise ValueError(f"{where}: needs slug, label, and one of set or config (trains optional)")
            overrides = (config_overrides(ROOT / entry["config"]) if "config" in entry else tuple(entry["set"]))
            variants[entry["slug"]] = Variant(entry["slug"], entry["label"], overrides, bool(entry.get("trains", True)))
        departures = tuple(Departure(d["name"], d["paper"], d["default"], tuple(d["set"])) for d in raw["departures"])
        ablations = tuple(raw["ablations"])
    except (OSError, yaml.YAMLError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a readable variants file ({type(e).__name__}: {e})") from None
    for d in departures:
        variants[f"paper_{d.name}"] = Variant(f"paper_{d.name}", f"paper's {d.name.replace('_', ' ')}", d.overrides)
    variants["paper_form"] = Variant("paper_form", "the paper's form throughout",
                                     tuple(o for d in departures for o in d.overrides))
    unknown = [a for a in ablations if a not in variants]
    if unknown:
        raise ValueError(f"{path}: ablations names {', '.join(unknown)}, not a variant")
    return Catalogue(variants, ablations, departures)
