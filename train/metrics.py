"""Metrics to stdout, <run>/metrics.jsonl and wandb (rank 0 only); a resumed run continues the same wandb run."""

from __future__ import annotations

import json
from pathlib import Path

from train.config import Config
from train.config_io import to_dict


class MetricsLog:
    def __init__(self, run_dir: Path, cfg: Config, *, enabled: bool, resume_id: str | None = None):
        self.path = run_dir / "metrics.jsonl"
        self.enabled = enabled
        self.wandb = None
        if enabled and cfg.wandb.mode != "disabled":
            import wandb

            # The API key comes from the environment only (WANDB_API_KEY), never from the config or argv,
            # and argv/code capture is off: both would end up on the run page (REFERENCES.md, pitfalls).
            self.wandb = wandb.init(
                project=cfg.wandb.project,
                entity=cfg.wandb.entity,
                name=cfg.train.name,
                mode=cfg.wandb.mode,
                dir=str(run_dir),
                config=to_dict(cfg),
                id=resume_id,
                resume="allow" if resume_id else None,
                settings=wandb.Settings(disable_code=True, x_disable_meta=True),
            )

    @property
    def run_id(self) -> str | None:
        return self.wandb.id if self.wandb is not None else None

    def log(self, step: int, metrics: dict) -> None:
        if not self.enabled:
            return
        with self.path.open("a") as f:
            f.write(json.dumps({"step": step, **metrics}) + "\n")
        shown = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in metrics.items())
        print(f"step {step:>6} {shown}", flush=True)
        if self.wandb is not None:
            self.wandb.log(metrics, step=step)

    def close(self) -> None:
        if self.wandb is not None:
            self.wandb.finish()
