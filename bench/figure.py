"""The picture of an edit: a held-out human clip, its transfers to each robot and their counterparts, frame by frame.

    python -m bench.figure --export DIR --shards HELD_OUT --out FIGURE.png [--frames 9 --size 64] [--mask tracked]

Rows: the human clip; then, per target embodiment, the transfer (the clip sampled by inference.Pipeline with the
export's sampler settings towards z_emb of that embodiment's image, taken from a held-out clip of it) and its
counterpart (the same clip drawn with the target's look: the ground truth, data.synthetic --counterparts).
Columns: every other frame. bench.ablations --figure draws it for the full objective of its first seed.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from core.cli import Parser, UserError, refusing
from core.config_io import AT_LEAST_1, SEED
from data.counterparts import counterparts_of, cut_like
from data.masks import MASK_KINDS
from evaluation.heldout import held_out_batches, labels
from inference.pipeline import load
from inference.sampler import clip_seed

SOURCE = "human_hand"


def _label(image: np.ndarray, text: str) -> np.ndarray:
    bar = np.full((14, image.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (2, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, image], 0)


@torch.no_grad()
def transfer_figure(export: str | Path, shards: str | Path, out: str | Path, *, frames: int, size: int, seed: int = 0,
                    mask_kind: str = "tracked", scale: int = 2) -> Path:
    """Write the picture (PNG) and return its path; UserError when the shards hold no human clip with counterparts
    or no clip of another embodiment."""
    pipe = load(export, device="cpu")
    batches = list(held_out_batches(str(shards), num_frames=frames, height=size, width=size, mask_kind=mask_kind))
    by_embodiment: dict[str, dict] = {}
    for batch in batches:
        by_embodiment.setdefault(labels(batch)[1][0], batch)
    found, why = counterparts_of(str(shards), [b["key"][0] for b in batches if labels(b)[1][0] == SOURCE])
    human = next((b for b in batches if b["key"][0] in found and labels(b)[1][0] == SOURCE), None)
    targets = sorted(e for e in by_embodiment if e != SOURCE)
    if human is None or not targets:
        raise UserError(f"{shards}: needs a {SOURCE} clip with counterparts and clips of other embodiments "
                         f"({why or 'none found'})")
    key = human["key"][0]
    prepared = pipe.prepare(human)
    rows = [("human clip (source)", human["video"][0].numpy())]
    for target in targets:
        image = by_embodiment[target]["embodiment_image"][0].numpy()
        fake = pipe.sample(prepared, seeds=[clip_seed(seed, key)], embodiment_image=image)["frames"][0].numpy()
        truth = cut_like(found[key][target], human["meta"][0], num_frames=frames, height=size, width=size)["video"]
        rows += [(f"transfer -> {target}", fake), (f"counterpart {target}", truth)]
    shown = list(range(0, frames, 2))
    picture = np.concatenate([_label(np.concatenate([video[i] for i in shown], 1), name) for name, video in rows], 0)
    picture = cv2.resize(picture, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), picture[..., ::-1])
    return out


@refusing()
def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m bench.figure", description=__doc__.split("\n\n")[0])
    count = AT_LEAST_1.arg(int)
    parser.add_argument("--export", required=True)
    parser.add_argument("--shards", required=True, help="held-out raw shards with counterparts")
    parser.add_argument("--out", required=True, help="the PNG to write")
    parser.add_argument("--frames", type=count, default=9)
    parser.add_argument("--size", type=count, default=64)
    parser.add_argument("--seed", type=SEED.arg(int), default=0)
    parser.add_argument("--mask", choices=MASK_KINDS, default="tracked")
    args = parser.parse_args(argv)
    print(transfer_figure(args.export, args.shards, args.out, frames=args.frames, size=args.size, seed=args.seed,
                          mask_kind=args.mask))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
