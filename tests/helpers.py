"""Sample builders shared by the data tests: encoded synthetic clips, tars, and one planted fault of each kind; the
demo run's arguments shared by the training tests."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import webdataset as wds

from data.synthetic import shards as synthetic_shards, world as synthetic
from data.schema import encode_sample


def encoded_clip(index: int, *, frames: int = 5, size: int = 32, fps: float = 15.0) -> dict:
    """Synthetic clip `index` (seed 0) as the member bytes of one shard sample."""
    clip = synthetic.render_clip(index=index, seed=0, frames=frames, height=size, width=size, fps=fps, image_size=32)
    return encode_sample(key=clip.key, video=clip.video, mask=clip.mask, motion=clip.motion, objects=clip.objects,
                         embodiment_image=clip.embodiment_image, meta=clip.meta)


def write_tar(path: Path, samples: list[dict]) -> str:
    with wds.TarWriter(str(path)) as w:
        for s in samples:
            w.write(s)
    return str(path)


def planted_samples() -> dict[str, dict]:
    """One sample per fault (and one harmless extra member), keyed by what is wrong with it."""
    wrong_shape = encoded_clip(103)
    buf = io.BytesIO()
    np.save(buf, np.zeros((3, 1, 10), np.float32))
    wrong_shape["motion.npy"] = buf.getvalue()
    return {
        "bad_video": dict(encoded_clip(100), **{"video.mp4": b"not an mp4"}),
        "missing_member": {k: v for k, v in encoded_clip(101).items() if k != "motion.npy"},
        "extra_member": dict(encoded_clip(102), **{"extra.txt": b"ignored"}),  # not an error
        "wrong_shape": wrong_shape,
        "bad_npy": dict(encoded_clip(104), **{"objects.npy": b"\x93NUMPY garbage"}),
        "too_short": encoded_clip(105, frames=3),  # decodes, but too short for a 5-frame clip
    }


def translation_inputs(root: Path, *, clip: dict | None = None, sampler: dict | None = None) -> dict:
    """A trained-like tiny export (every trainable weight moved off its initial value; trained at `clip`, with the
    `sampler` defaults, when given), a robot image and human shards of 8 clips (3 + 3 + 2) under `root`: what
    inference.translate takes."""
    import cv2
    import torch

    from checkpoints.export import write_export
    from core.config import ClubConfig, ModelConfig, SamplerConfig
    from model import build

    m = ModelConfig(preset="tiny")
    net, _ = build.build(m, torch.device("cpu"))
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for _, p in net.trainable_named_parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.01)
    export = write_export(root / "export", model=net, club=build.club_estimator(m, ClubConfig()), model_config=m,
                          club_config=ClubConfig(), training={}, clip=clip,
                          sampler=SamplerConfig(**sampler) if sampler else None)
    robot = synthetic.render_clip(index=1, seed=0, frames=5, height=32, width=32, fps=15.0, image_size=32)
    cv2.imwrite(str(root / "robot.png"), robot.embodiment_image[..., ::-1])
    shards = root / "human"
    synthetic_shards.write_dataset(out=str(shards), num_clips=8, seed=0, frames=5, height=32, width=32, image_size=32,
                            clips_per_shard=3)  # shards of 3, 3 and 2 clips
    return dict(root=root, export=export, image=root / "robot.png", shards=shards)


ROOT = Path(__file__).resolve().parents[1]
STEPS = 8  # 3 steps per epoch at 2 ranks x 2 clips over 12 clips: the runs cross two epoch boundaries


def demo_args(shards, out, *extra) -> list[str]:
    """train/main.py's arguments for the demo config on the tiny shards, `STEPS` steps into `out`."""
    return [
        "--config", str(ROOT / "configs" / "demo.yaml"), f"data.shards={shards}", "data.num_frames=5",
        "data.height=32", "data.width=32", "data.batch_size=2", f"train.max_steps={STEPS}", "logging.every=1",
        "club.main_every=2", "train.record_keys=true", "optim.lr=1e-3", "optim.warmup_steps=2",
        "optim.schedule=cosine", f"train.output_dir={out}", *extra,
    ]


def demo_config(shards, out, *extra):
    """The demo run's Config in this process, on the CPU."""
    from core.config import Config
    from core.config_io import load_config

    return load_config(Config, demo_args(shards, out, "train.device=cpu", "train.record_keys=false", *extra))
