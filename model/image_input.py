"""The image encoder's input: an end-effector image of any shape made square without losing any of it.

`letterbox` is the one function every path uses on an embodiment image: ingest and data.trajectories store images
letterboxed to the shards' image size (data/embodiment_image.py), and FrozenModels.encode_image letterboxes every
image to the CLIP processor's crop size before the processor (whose own resize and centre crop then change
nothing), so a raw photo passed to inference or evaluation is seen as training saw its catalogue image.
"""

from __future__ import annotations

import cv2
import numpy as np


def letterbox(image: np.ndarray, size: int) -> np.ndarray:
    """uint8 [h, w, 3] -> [size, size, 3]: the whole image, scaled to fit the square (OpenCV's area resampling),
    centred and padded with black. A size x size image comes back unchanged."""
    h, w = image.shape[:2]
    scale = size / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    out = np.zeros((size, size, 3), np.uint8)
    top, left = (size - nh) // 2, (size - nw) // 2
    out[top:top + nh, left:left + nw] = image if (nh, nw) == (h, w) else cv2.resize(
        image, (nw, nh), interpolation=cv2.INTER_AREA)
    return out
