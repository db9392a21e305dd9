"""Lifting: a masked metric depth map and the camera intrinsics -> the object's point cloud.

Pixel (u, v) (column, row index) at depth z lifts to z K^-1 [u, v, 1] in the camera frame (OpenCV
axes, metres). Before lifting, the mask is eroded by `erode_px` (pixels on the silhouette mix
object and background depth), pixels without a valid depth are dropped, and so are depth outliers:
points further than `max_mad` median absolute deviations (at least 5 mm) from the mask's median depth (flying
pixels at depth edges). At most `max_points` points are kept, drawn without replacement from a
generator seeded by `seed`, so a rerun lifts the same cloud.
"""

from __future__ import annotations

import cv2
import numpy as np

MAD_FLOOR_M = 0.005  # a flat, fronto-parallel object has a MAD near 0: never call its own noise an outlier


def backproject(depth: np.ndarray, mask: np.ndarray, K: np.ndarray, *, erode_px: int = 0, max_points: int = 3000,
                max_mad: float = 4.0, seed: int = 0) -> np.ndarray:
    """depth float [H, W] metres (nan/inf/<= 0 invalid), mask bool [H, W] -> float64 points [N, 3]."""
    mask = np.asarray(mask, bool)
    if erode_px > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * erode_px + 1, 2 * erode_px + 1))
        mask = cv2.erode(mask.astype(np.uint8), kernel).astype(bool)
    z = np.asarray(depth, np.float64)
    keep = mask & np.isfinite(z) & (z > 0)
    v, u = np.nonzero(keep)
    z = z[v, u]
    if len(z) and max_mad > 0:
        median = np.median(z)
        mad = max(1.4826 * np.median(np.abs(z - median)), MAD_FLOOR_M)
        inside = np.abs(z - median) <= max_mad * mad
        u, v, z = u[inside], v[inside], z[inside]
    if len(z) > max_points:
        pick = np.sort(np.random.default_rng(seed).choice(len(z), max_points, replace=False))
        u, v, z = u[pick], v[pick], z[pick]
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
