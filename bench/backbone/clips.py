"""The synthetic world's clips as the backbone's pretraining reads them: rendered in memory, seeded per step."""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
import torch

from data.synthetic.world import EMBODIMENTS, render_clip


@dataclass
class Data:
    """Clips: uint8 video [N, F, H, W, 3], bool mask [N, F, H, W] (the agent's dilated mask), bool agent
    [N, F, H, W] (the agent's own pixels), prompts, embodiments."""

    video: np.ndarray
    mask: np.ndarray
    agent: np.ndarray
    prompts: list[str]
    embodiments: list[str]

    def subset(self, keep: list[int]) -> "Data":
        return Data(self.video[keep], self.mask[keep], self.agent[keep], [self.prompts[i] for i in keep],
                    [self.embodiments[i] for i in keep])


def render(num_clips: int, *, seed: int, frames: int, size: int) -> Data:
    """Clips 0..num_clips-1 of data seed `seed` at frames x size x size (data.synthetic's named prompts)."""
    clips = [render_clip(index=i, seed=seed, frames=frames, height=size, width=size, fps=15.0, image_size=32)
             for i in range(num_clips)]
    return Data(np.stack([c.video for c in clips]), np.stack([c.mask for c in clips]),
                np.stack([c.agent_pixels for c in clips]), [c.meta["prompt"] for c in clips],
                [c.meta["embodiment"] for c in clips])


EMBODIMENT_NAMES = tuple(e.name for e in EMBODIMENTS)


def pixels(video_nfhwc: np.ndarray) -> torch.Tensor:
    """uint8 [N, F, H, W, 3] -> float [N, 3, F, H, W] in [-1, 1]."""
    return torch.from_numpy(video_nfhwc).permute(0, 4, 1, 2, 3).float() / 127.5 - 1.0


def generator(seed: int, stage: str, step: int) -> torch.Generator:
    """The batch and noise of a stage's step: from (seed, stage, step) alone, so a resumed stage draws the same."""
    words = np.random.SeedSequence([seed, zlib.crc32(stage.encode()), step]).generate_state(2)
    return torch.Generator().manual_seed(int(words[0]) << 32 | int(words[1]))
