"""Agent masks of other shapes than the tracked one: what the backbone is asked to redraw.

A tracked (or rendered) agent mask follows the agent's silhouette, dilated; its shape alone tells a hand from a
gripper, a path to the embodiment that no loss controls. A coarse mask hides that shape:

- `tracked`: the mask as it is;
- `box`: every frame masks the bounding box of the mask's union over the clip (the region the agent sweeps);
- `frame_box`: each frame masks the bounding box of that frame's mask;
- `fixed_box`: each frame masks a box of one size for every clip and embodiment (FIXED_BOX_SIDE of the frame's
  height and width), centred on that frame's mask's bounding box and shifted inside the frame: its shape carries
  nothing of the agent's, only where the agent is (the motion the edit must keep). Every agent of the synthetic
  world fits in it (per-frame boxes at most 30x26 pixels of 64x64, half the frame being 32x32); an agent larger than
  the box would show outside it.

`random_box_mask` draws the random rectangles the synthetic backbone's inpainting pretraining also learns from.
"""

from __future__ import annotations

import numpy as np

MASK_KINDS = ("tracked", "box", "frame_box", "fixed_box")
FIXED_BOX_SIDE = 0.5


def _box(mask_hw: np.ndarray) -> np.ndarray:
    out = np.zeros_like(mask_hw, dtype=bool)
    rows, cols = np.flatnonzero(mask_hw.any(1)), np.flatnonzero(mask_hw.any(0))
    if len(rows):
        out[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1] = True
    return out


def _fixed_box(mask_hw: np.ndarray) -> np.ndarray:
    out = np.zeros_like(mask_hw, dtype=bool)
    rows, cols = np.flatnonzero(mask_hw.any(1)), np.flatnonzero(mask_hw.any(0))
    if not len(rows):
        return out
    h, w = mask_hw.shape
    bh, bw = int(round(FIXED_BOX_SIDE * h)), int(round(FIXED_BOX_SIDE * w))
    top = min(max((rows[0] + rows[-1] + 1) // 2 - bh // 2, 0), h - bh)
    left = min(max((cols[0] + cols[-1] + 1) // 2 - bw // 2, 0), w - bw)
    out[top:top + bh, left:left + bw] = True
    return out


def coarse_mask(mask_fhw: np.ndarray, kind: str) -> np.ndarray:
    """bool [F, H, W] of `kind` (MASK_KINDS) from an agent mask [F, H, W]; an empty mask stays empty."""
    mask = np.asarray(mask_fhw) > 0
    if kind == "tracked":
        return mask
    if kind == "box":
        return np.broadcast_to(_box(mask.any(0)), mask.shape).copy()
    if kind in ("frame_box", "fixed_box"):
        return np.stack([(_box if kind == "frame_box" else _fixed_box)(m) for m in mask])
    raise ValueError(f"mask kind {kind!r} is not one of {', '.join(MASK_KINDS)}")


def random_box_mask(shape_fhw: tuple[int, int, int], rng: np.random.Generator, *, min_side: float = 0.15,
                    max_side: float = 0.6) -> np.ndarray:
    """bool [F, H, W]: one rectangle, the same in every frame, each side a uniform share of the frame's."""
    f, h, w = shape_fhw
    bh, bw = (int(round(rng.uniform(min_side, max_side) * s)) for s in (h, w))
    top, left = int(rng.integers(0, h - bh + 1)), int(rng.integers(0, w - bw + 1))
    mask = np.zeros((f, h, w), dtype=bool)
    mask[:, top:top + bh, left:left + bw] = True
    return mask
