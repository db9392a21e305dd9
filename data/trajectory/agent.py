"""Agent masks: the tracked hand / end-effector masks, united and dilated, for VACE to redraw.

The dilation (an elliptic kernel of radius `dilate_px`) covers the tracker's error at the
silhouette: VACE redraws everything under the mask, so a mask slightly too large costs little
while one too small leaves pieces of the old agent behind.
"""

from __future__ import annotations

import cv2
import numpy as np


def agent_mask(masks: np.ndarray, *, dilate_px: int) -> np.ndarray:
    """bool [agents, F, H, W] (or [F, H, W]) -> bool [F, H, W]: their union, dilated by dilate_px."""
    union = np.asarray(masks, bool)
    if union.ndim == 4:
        union = union.any(0)
    if dilate_px <= 0:
        return union.copy()
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
    return np.stack([cv2.dilate(frame.astype(np.uint8), kernel).astype(bool) for frame in union])


def coverage(mask: np.ndarray, truth: np.ndarray) -> float:
    """Fraction of the true agent pixels inside the mask (1.0 when there are none)."""
    truth = np.asarray(truth, bool)
    total = int(truth.sum())
    return 1.0 if total == 0 else float((np.asarray(mask, bool) & truth).sum() / total)
