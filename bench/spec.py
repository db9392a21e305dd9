"""The benchmark's settings, typed: one `Spec`, built once from the command line and never changed after."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from bench.keys import ROOT
from bench.variants import Catalogue, Variant

COMMITTED_BACKBONE = ROOT / "bench" / "synthetic-backbone"


@dataclass(frozen=True)
class Backbone:
    """The frozen backbone: `tiny` (random, built in code) or a bench.backbone folder; the config overrides it needs,
    the embodiment it never drew and the digest of its weights (what a cell's key holds)."""

    name: str
    overrides: tuple[str, ...]
    novel: str | None
    digest: str
    size: int


def resolve_backbone(name: str | None, *, mask: str, sample_steps: int) -> Backbone:
    """`name` (None: the committed backbone when present, else tiny); OSError, ValueError or KeyError when the
    folder is not a backbone."""
    if name is None:
        name = str(COMMITTED_BACKBONE) if (COMMITTED_BACKBONE / "report.json").is_file() else "tiny"
    if name == "tiny":
        return Backbone("tiny", (f"data.mask={mask}",), None, "tiny", 32)
    from bench.backbone.__main__ import weights_digest

    folder = Path(name).resolve()
    report = json.loads((folder / "report.json").read_text())
    overrides = (
        "model.preset=synthetic", f"model.pretrained={folder}", f"model.image_encoder={folder / 'image_encoder'}",
        # the export's sampler: the backbone's scheduler and shift, no guidance (evaluation samples with it)
        "sampler.scheduler=unipc", f"sampler.shift={report['settings']['shift']}", "sampler.guidance_scale=1",
        f"sampler.steps={sample_steps}", f"data.mask={mask}")
    return Backbone(str(folder), overrides, report["figures"]["held_out_embodiment"], weights_digest(folder),
                    int(report["settings"]["size"]))


@dataclass(frozen=True)
class Spec:
    """What one benchmark run computes and reports: its seeds, variants, step counts, data and evaluation."""

    out: Path
    cache: Path
    steps: tuple[int, ...]
    tuning: tuple[int, ...]
    held_out_seeds: tuple[int, ...]
    variants: tuple[Variant, ...]
    catalogue: Catalogue
    backbone: Backbone
    clips: int
    held_out: int
    frames: int
    size: int
    batch_size: int
    prompts: str
    mask: str
    overrides: tuple[str, ...]
    sample_steps: int
    swap_clips: int
    agent_words: str
    lpips_weights: str | None
    jobs: int
    check: str | None
    figure: bool

    @property
    def seeds(self) -> tuple[int, ...]:
        return self.tuning + self.held_out_seeds

    @property
    def groups(self) -> dict[str, tuple[int, ...]]:
        return {"tuning": self.tuning, "held-out": self.held_out_seeds}

    @property
    def slugs(self) -> tuple[str, ...]:
        return tuple(v.slug for v in self.variants)

    def note(self) -> str:
        """The settings in one line, for the reports."""
        seeds = "; ".join(f"{g} seeds {', '.join(map(str, s))}" for g, s in self.groups.items() if s)
        return (f"{self.clips} training clips, steps of {self.batch_size}, {seeds}"
                f"{' (mean (min..max) over the seeds)' if len(self.seeds) > 1 else ''}, "
                f"{self.frames}x{self.size}x{self.size}, {self.prompts} prompts; probes 4-fold cross-validated over "
                f"{self.held_out} held-out clips; {self.sample_steps} sampling steps; embodiment swap and transfers "
                f"against counterparts over {self.swap_clips} clips, agent words {self.agent_words}; backbone "
                f"{self.backbone.name}{f' (never drew {self.backbone.novel})' if self.backbone.novel else ''}; "
                f"mask {self.mask}; overrides: {' '.join(self.overrides) or 'none'}")

    def record(self) -> dict:
        """The spec as results.json holds it (what --merge reads back)."""
        return dict(steps=list(self.steps), tuning=list(self.tuning), held_out_seeds=list(self.held_out_seeds),
                    variants=list(self.slugs), backbone=self.backbone.name, backbone_digest=self.backbone.digest,
                    clips=self.clips, held_out=self.held_out, frames=self.frames, size=self.size,
                    batch_size=self.batch_size, prompts=self.prompts, mask=self.mask, overrides=list(self.overrides),
                    sample_steps=self.sample_steps, swap_clips=self.swap_clips, agent_words=self.agent_words,
                    lpips_weights=self.lpips_weights)
