"""The benchmark's judge: evaluation/judge.py's embodiment classifier, trained once per benchmark on renders of the
training world (data seed 0: each clip and its counterparts, cropped frame by frame in the clip's own agent mask, as
a transfer is cropped), never on a model's output; its accuracy measured on renders of another data seed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from data.masks import coarse_mask
from data.synthetic.world import EMBODIMENT_NAMES, render_clip
from evaluation import judge as J

HELD_OUT_SEED, HELD_OUT_CLIPS = 2, 48


def crops_of_world(num_clips: int, *, seed: int, frames: int, size: int, mask: str) -> tuple[np.ndarray, list[str]]:
    """Agent crops of clips 0..num_clips-1 of data seed `seed`, every embodiment's look of each (the clip and its
    counterparts) in the clip's `mask` kind (data/masks.py), with their embodiment names."""
    crops, labels = [], []
    for i in range(num_clips):
        clip = render_clip(index=i, seed=seed, frames=frames, height=size, width=size, fps=15.0, image_size=32,
                           counterparts=EMBODIMENT_NAMES)
        source = coarse_mask(clip.mask, mask)
        looks = {clip.meta["embodiment"]: clip.video, **{e: v for e, (v, _, _) in clip.counterparts.items()}}
        for embodiment, video in looks.items():
            c = J.frame_crops(video, source)
            crops.append(c)
            labels += [embodiment] * len(c)
    return np.concatenate(crops), labels


def train_judge(path: Path, *, clips: int, frames: int, size: int, mask: str, steps: int = 600) -> dict:
    """Train on the training world's renders, measure on HELD_OUT_CLIPS clips of data seed HELD_OUT_SEED (each
    clip's verdict: the frame-averaged class), save to `path`; returns the accuracies."""
    crops, labels = crops_of_world(clips, seed=0, frames=frames, size=size, mask=mask)
    judge = J.train(crops, labels, steps=steps)
    right, by = 0, {e: [0, 0] for e in judge.classes}
    for i in range(HELD_OUT_CLIPS):
        clip = render_clip(index=i, seed=HELD_OUT_SEED, frames=frames, height=size, width=size, fps=15.0,
                           image_size=32, counterparts=EMBODIMENT_NAMES)
        source = coarse_mask(clip.mask, mask)
        for embodiment, video in {clip.meta["embodiment"]: clip.video,
                                  **{e: v for e, (v, _, _) in clip.counterparts.items()}}.items():
            read, _ = judge.verdict(video, source)
            by[embodiment][0] += read == embodiment
            by[embodiment][1] += 1
            right += read == embodiment
    accuracy = dict(held_out_accuracy=right / sum(n for _, n in by.values()), held_out_clips=HELD_OUT_CLIPS,
                    held_out_seed=HELD_OUT_SEED, by_embodiment={e: k / n for e, (k, n) in by.items()},
                    training_crops=len(labels))
    J.save(judge, path, **accuracy)
    path.with_suffix(".json").write_text(json.dumps(accuracy, indent=1))
    return accuracy
