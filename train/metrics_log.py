"""Metrics to the console, <run>/metrics.jsonl and wandb (rank 0 only); a resumed run continues the same wandb run.

metrics.jsonl holds everything wandb gets: one line per logged step with its scalars, and one line per
media step with the run-relative paths of its images and videos (the files stay under <run>/media/), so a
run without wandb loses nothing.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

from core.config import Config
from core.config_io import to_dict


class MetricsLog:
    def __init__(self, run_dir: Path, cfg: Config, *, enabled: bool, resume_id: str | None = None,
                 echo: Callable[[str], None] = print):
        self.run_dir = run_dir
        self.path = run_dir / "metrics.jsonl"
        self.enabled = enabled
        self.echo = echo
        self.wandb = None
        w = cfg.logging.wandb
        if enabled and w.mode != "disabled":
            import wandb

            # The API key comes from the environment only (WANDB_API_KEY), never from the config or argv; code,
            # argv and environment capture are off: they would end up on the run page (REFERENCES.md, pitfalls).
            self.wandb = wandb.init(
                project=w.project,
                entity=w.entity,
                tags=list(w.tags) or None,
                name=cfg.train.name,
                mode=w.mode,
                dir=str(run_dir),
                config=to_dict(cfg),
                id=resume_id,
                resume="allow" if resume_id else None,
                settings=wandb.Settings(disable_code=True, x_disable_meta=True, save_code=False),
            )

    @property
    def run_id(self) -> str | None:
        return self.wandb.id if self.wandb is not None else None

    def _record(self, record: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")

    def log(self, step: int, metrics: dict) -> None:
        if not self.enabled:
            return
        self._record({"step": step, **metrics})
        shown = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in metrics.items())
        self.echo(f"step {step:>6} {shown}")
        if self.wandb is not None:
            self.wandb.log(metrics, step=step)

    def log_media(self, step: int, images: dict[str, Path], videos: dict[str, Path]) -> None:
        """Images (PNG) and videos (mp4) already written under the run directory, by name."""
        if not self.enabled or not (images or videos):
            return
        rel = {name: os.path.relpath(path, self.run_dir) for name, path in {**images, **videos}.items()}
        self._record({"step": step, "media": rel})
        self.echo(f"step {step:>6} media: {', '.join(sorted(rel))} under {self.run_dir}")
        if self.wandb is not None:
            import wandb

            logged = {name: wandb.Image(str(path)) for name, path in images.items()}
            logged.update({name: wandb.Video(str(path), format="mp4") for name, path in videos.items()})
            self.wandb.log(logged, step=step)

    def close(self) -> None:
        if self.wandb is not None:
            self.wandb.finish()
