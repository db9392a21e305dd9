"""An independent judge of transfers: one embodiment classifier on pixels, the same for every model it judges.

The transfer probe (evaluation/transfers.py) reads a transfer with the embedding of the model under test, so two
models are judged by two judges. This one is a small CNN trained on agent crops of *rendered* clips (never a model's
output), each crop taken in the box of the *source* clip's agent mask, frame by frame, as a transfer is cropped:
a transfer keeps its source's mask, and the counterpart drawn with another embodiment's look has its agent in that
box too. `train` fits it on such crops (the benchmark does, once per benchmark: bench/judge.py), `save` / `load`
keep it as one file, and `judge_transfers` gives, for an evaluation, the share of transfers it reads as their
target embodiment (per target too), the share it reads as their source, and its accuracy on the held-out clips' own
renders and counterparts (what it reads when nothing was generated).

A clip's verdict is the class of the largest mean probability over the frames where the source mask has pixels.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import torch
from torch import nn

from core.cli import UserError
from data.embodiment_image import box_crop

CROP = 32  # crop side in pixels


def frame_crops(video: np.ndarray, mask: np.ndarray, size: int = CROP) -> np.ndarray:
    """uint8 [F', size, size, 3]: each frame of `video` (uint8 [F, H, W, 3]) in the bbox of that frame's `mask` (bool
    [F, H, W]), letterboxed, for the F' frames whose mask has a pixel."""
    out = []
    for frame, m in zip(video, mask):
        ys, xs = np.nonzero(m)
        if len(ys):
            out.append(box_crop(np.ascontiguousarray(frame), [int(xs.min()), int(ys.min()), int(xs.max()) + 1,
                                                              int(ys.max()) + 1], size))
    return np.stack(out) if out else np.zeros((0, size, size, 3), np.uint8)


class Judge(nn.Module):
    """Three conv blocks and a linear read-out over `classes` (embodiment names)."""

    def __init__(self, classes: list[str], width: int = 16):
        super().__init__()
        self.classes = list(classes)
        blocks, c = [], 3
        for w in (width, 2 * width, 4 * width):
            blocks += [nn.Conv2d(c, w, 3, padding=1), nn.GroupNorm(4, w), nn.ReLU(), nn.MaxPool2d(2)]
            c = w
        self.features = nn.Sequential(*blocks, nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.head = nn.Linear(c, len(classes))

    def forward(self, crops_nhwc: torch.Tensor) -> torch.Tensor:
        x = crops_nhwc.permute(0, 3, 1, 2).float() / 127.5 - 1.0
        return self.head(self.features(x))

    @torch.no_grad()
    def verdict(self, video: np.ndarray, mask: np.ndarray) -> tuple[str | None, dict[str, float]]:
        """The clip's class (None when the mask has no pixel) and the mean probabilities over its frames."""
        crops = frame_crops(video, mask)
        if not len(crops):
            return None, {}
        probs = self.eval()(torch.from_numpy(crops)).softmax(-1).mean(0)
        return self.classes[int(probs.argmax())], {c: round(float(p), 4) for c, p in zip(self.classes, probs)}


def train(crops: np.ndarray, labels: list[str], *, steps: int = 600, batch: int = 32, lr: float = 3e-3,
          seed: int = 0) -> Judge:
    """A judge fit on crops (uint8 [N, S, S, 3]) and their embodiment names: AdamW on cross-entropy, random
    horizontal flips (an embodiment's look does not depend on the side it is seen from)."""
    classes = sorted(set(labels))
    y = torch.tensor([classes.index(label) for label in labels])
    x = torch.from_numpy(np.ascontiguousarray(crops))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        judge = Judge(classes)
        g = torch.Generator().manual_seed(seed)
        opt = torch.optim.AdamW(judge.parameters(), lr=lr, weight_decay=1e-4)
        judge.train()
        for _ in range(steps):
            idx = torch.randint(len(x), (batch,), generator=g)
            xb = x[idx]
            flip = torch.rand(batch, generator=g) < 0.5
            xb = torch.where(flip[:, None, None, None], xb.flip(2), xb)
            loss = nn.functional.cross_entropy(judge(xb), y[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    return judge.eval()


def save(judge: Judge, path: str | Path, **meta) -> None:
    torch.save(dict(classes=judge.classes, state=judge.state_dict(), meta=meta), path)


def load(path: str | Path) -> Judge:
    """A judge saved by `save`; UserError naming the file when it is not one."""
    try:
        saved = torch.load(path, weights_only=True)
        judge = Judge(saved["classes"])
        judge.load_state_dict(saved["state"])
    except (OSError, RuntimeError, KeyError, TypeError, EOFError, pickle.UnpicklingError) as exc:
        raise UserError(f"--judge {path}: not a judge written by evaluation.judge ({type(exc).__name__})") from None
    return judge.eval()


def judge_transfers(judge: Judge, records: list[dict], transfers: list[dict], counterparts: dict) -> dict:
    """What the judge reads in `transfers` ({"index", "source", "target", "video"}: the evaluation's swaps) and, for
    reference, in the held-out clips' own renders and their counterparts, each in its source clip's mask."""
    rows = []
    for t in transfers:
        mask = records[t["index"]]["batch"]["mask"][0].numpy()
        read, _ = judge.verdict(t["video"].numpy(), mask)
        if read is not None:
            rows.append(dict(read=read, target=t["target"], source=t["source"]))
    renders = []
    for r in records:
        mask = r["batch"]["mask"][0].numpy()
        looks = [(r["embodiment"], r["batch"]["video"][0].numpy())]
        looks += [(e, c["video"]) for e, c in counterparts.get(r["key"], {}).items()]
        for embodiment, video in looks:
            read, _ = judge.verdict(np.asarray(video), mask)
            if read is not None and embodiment in judge.classes:
                renders.append(read == embodiment)
    if not rows:
        return dict(transfers=0)
    targets = sorted({row["target"] for row in rows})
    return dict(
        about="an embodiment classifier on agent crops of rendered clips (evaluation/judge.py), the same for every "
              "model: the share of transfers it reads as their target",
        classes=judge.classes, transfers=len(rows),
        target_share=sum(row["read"] == row["target"] for row in rows) / len(rows),
        source_share=sum(row["read"] == row["source"] for row in rows) / len(rows),
        target_share_by_target={t: sum(row["read"] == t for row in group) / len(group)
                                for t in targets for group in [[row for row in rows if row["target"] == t]]},
        held_out_renders=len(renders), held_out_accuracy=sum(renders) / len(renders) if renders else None)
