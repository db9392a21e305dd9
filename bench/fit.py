"""A cell's training half: a variant's config resolved, trained to a step count (on from its run's checkpoint),
or, for a variant that trains nothing, its freshly built model exported (closed injection: VACE itself)."""

from __future__ import annotations

import contextlib
import io
import shutil
from pathlib import Path

import torch

from checkpoints.export import trained_clip, write_export
from core.config import Config
from core.config_io import load_config
from model import build
from train.trainer import train

DEMO = Path(__file__).resolve().parents[1] / "configs" / "demo.yaml"


def resolve(overrides: list[str] | tuple[str, ...], *, train_data: Path, run: Path, steps: int, seed: int,
            frames: int, size: int, batch_size: int, resume: bool) -> Config:
    """configs/demo.yaml with a benchmark's settings, then `overrides` (the backbone's, the variant's, --set's)."""
    return load_config(Config, [
        "--config", str(DEMO), f"data.shards={train_data}", f"data.num_frames={frames}", f"data.height={size}",
        f"data.width={size}", f"data.batch_size={batch_size}", f"train.max_steps={steps}", f"train.seed={seed}",
        f"train.output_dir={run}", f"train.resume={'auto' if resume else 'never'}", *overrides])


def fit(cfg: Config, *, trains: bool, quiet: bool = False) -> Path:
    """Train `cfg` in its run directory (afresh unless train.resume=auto: on from its newest checkpoint), or export
    its untrained model when `trains` is False; returns the export directory."""
    run = Path(cfg.train.output_dir)
    if cfg.train.resume == "never":
        shutil.rmtree(run, ignore_errors=True)
    with contextlib.redirect_stdout(io.StringIO()) if quiet else contextlib.nullcontext():
        if trains:
            return train(cfg).export_dir
        model, _ = build.build(cfg.model, torch.device("cpu"))
        club = build.club_estimator(cfg.model, cfg.club)
        return write_export(run / "export", model=model, club=club, model_config=cfg.model, club_config=cfg.club,
                            training=dict(num_steps=0, untrained="the backbone with a freshly built adapter"),
                            sampler=cfg.sampler, clip=trained_clip(cfg.data))
