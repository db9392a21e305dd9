"""Depth: a Depth Anything model (transformers) per frame, made consistent over time and metric.

What is assumed of the model's output: a `relative` model (depth_estimation_type "relative", the
default of the Depth Anything checkpoints) predicts disparity d, proportional to inverse depth up
to an unknown scale and shift per frame: 1/z = a_t d + b_t. A `metric` model predicts depth in
metres up to a per-frame scale error. Video Depth Anything is not in transformers; its temporal
consistency is approximated here in two steps:

1. Alignment: each frame's prediction is fitted to the previous (aligned, smoothed) frame by least
   squares on the static pixels of both (outside the tracked agent and object masks; scale and shift
   for disparity, scale only for metric depth), with one trimming pass against moving background.
   This removes the per-frame scale/shift flicker; all frames then share frame 0's (a, b).
2. Smoothing: an exponential moving average over the static pixels (weight `ema` on the past);
   pixels of the agent or the object, which move, are not smoothed.

Metric scale (`metric_scale`): the hands' 3-D wrist positions in motion.npy (camera frame) are
projected with the intrinsics; the median aligned prediction in a small window around each
projection, against the wrist's depth minus `anchor_offset_m` (the wrist joint sits behind the
visible skin), gives (d, 1/z) pairs over the whole clip, fitted robustly as 1/z = a d + b (or with
b = 0). A metric model gets one scale factor from the same anchors. Clips without anchors (no hand
in view, no intrinsics) fail with a reason instead of guessing. EgoDex's and the synthetic set's
motion is in the camera frame; PH2D's is in its head frame, which this takes as the camera's (the
ZED sits on the head; an offset of a few centimetres biases the scale by that much over the depth).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

MIN_DEPTH_M = 0.05


class DepthEstimator:
    """Depth Anything (`DepthAnythingForDepthEstimation` and its image processor) from a directory or hub id."""

    def __init__(self, path: str, *, device: torch.device, dtype: torch.dtype, batch_size: int = 8):
        from transformers import AutoImageProcessor, DepthAnythingForDepthEstimation

        self.processor = AutoImageProcessor.from_pretrained(path)
        self.model = DepthAnythingForDepthEstimation.from_pretrained(path, dtype=dtype).to(device).eval()
        self.kind = getattr(self.model.config, "depth_estimation_type", "relative")
        self.device, self.dtype, self.batch_size = device, dtype, batch_size

    @torch.no_grad()
    def __call__(self, video: np.ndarray) -> np.ndarray:
        """uint8 [F, H, W, 3] -> float32 [F, H, W]: disparity (relative) or metres (metric), at frame size."""
        out = []
        size = video.shape[1:3]
        for start in range(0, len(video), self.batch_size):
            frames = list(video[start:start + self.batch_size])
            inputs = self.processor(images=frames, return_tensors="pt").to(self.device)
            outputs = self.model(pixel_values=inputs["pixel_values"].to(self.dtype))
            outputs.predicted_depth = outputs.predicted_depth.float()
            for result in self.processor.post_process_depth_estimation(outputs, target_sizes=[size] * len(frames)):
                out.append(result["predicted_depth"].cpu().numpy())
        return np.stack(out).astype(np.float32)


def fit_affine(x: np.ndarray, y: np.ndarray, *, shift: bool = True) -> tuple[float, float]:
    """(s, o) minimising sum (s x + o - y)^2, refitted once without the residuals beyond 3 MADs."""
    keep = np.ones(len(x), bool)
    s, o = 1.0, 0.0
    for _ in range(2):
        xk, yk = x[keep], y[keep]
        if shift:
            s, o = np.polyfit(xk, yk, 1) if len(xk) > 1 and np.ptp(xk) > 0 else (1.0, float(np.mean(yk - xk)))
        else:
            s, o = float(xk @ yk / max(xk @ xk, 1e-12)), 0.0
        residual = np.abs(s * x + o - y)
        mad = np.median(residual[keep]) * 1.4826
        if mad == 0:
            break
        keep = residual <= 3 * mad
        if keep.sum() < 2:
            break
    return float(s), float(o)


def temporally_align(pred: np.ndarray, static: np.ndarray, *, shift: bool = True, ema: float = 0.5,
                     min_static_fraction: float = 0.05, align: bool = True) -> np.ndarray:
    """Per-frame predictions [F, H, W] and static-pixel masks [F, H, W] -> aligned, smoothed [F, H, W]."""
    out = np.empty_like(pred, dtype=np.float64)
    out[0] = pred[0]
    for t in range(1, len(pred)):
        both = static[t] & static[t - 1] & np.isfinite(pred[t]) & np.isfinite(out[t - 1])
        current = pred[t].astype(np.float64)
        if align and both.mean() >= min_static_fraction:
            s, o = fit_affine(current[both], out[t - 1][both], shift=shift)
            current = s * current + o
        out[t] = np.where(both, ema * out[t - 1] + (1 - ema) * current, current) if ema > 0 else current
    return out


@dataclass
class Anchors:
    """Metric depth samples from the hands: frame index, pixel (u, v) and depth z of each."""

    frame: np.ndarray  # int [N]
    u: np.ndarray  # float [N]
    v: np.ndarray  # float [N]
    z: np.ndarray  # float [N] metres

    def __len__(self) -> int:
        return len(self.z)


def hand_anchors(motion: np.ndarray, K: np.ndarray, size: tuple[int, int], *, offset_m: float = 0.0) -> Anchors:
    """Wrist positions (motion[..., :3], camera frame) in front of the camera and inside the image."""
    positions = np.asarray(motion[..., :3], np.float64)  # [F, hands, 3]
    frames = np.broadcast_to(np.arange(positions.shape[0])[:, None], positions.shape[:2])
    z = positions[..., 2]
    valid = np.isfinite(positions).all(-1) & (np.abs(positions).sum(-1) > 0) & (z - offset_m > MIN_DEPTH_M)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * positions[..., 0] / z + K[0, 2]
        v = K[1, 1] * positions[..., 1] / z + K[1, 2]
    valid &= (u >= 0) & (u <= size[1] - 1) & (v >= 0) & (v <= size[0] - 1)
    return Anchors(frame=frames[valid], u=u[valid], v=v[valid], z=z[valid] - offset_m)


def sample(maps: np.ndarray, anchors: Anchors, window_px: int) -> np.ndarray:
    """Median of maps[frame] in a (2 w + 1)^2 window at each anchor (nan where nothing is finite)."""
    height, width = maps.shape[1:]
    out = np.full(len(anchors), np.nan)
    for i, (t, u, v) in enumerate(zip(anchors.frame, np.round(anchors.u).astype(int), np.round(anchors.v).astype(int))):
        patch = maps[t, max(0, v - window_px):min(height, v + window_px + 1),
                     max(0, u - window_px):min(width, u + window_px + 1)]
        patch = patch[np.isfinite(patch)]
        if patch.size:
            out[i] = np.median(patch)
    return out


class DepthError(Exception):
    """The clip's depth cannot be made metric; the message says why."""


def metric_scale(aligned: np.ndarray, anchors: Anchors, *, kind: str, min_anchors: int = 3, fit_shift: bool = True,
                 window_px: int = 2) -> np.ndarray:
    """Aligned predictions [F, H, W] -> metric depth [F, H, W] in metres (nan where invalid)."""
    if len(anchors) < min_anchors:
        raise DepthError(f"{len(anchors)} hand anchors in view, need {min_anchors} for the metric scale")
    d = sample(aligned, anchors, window_px)
    ok = np.isfinite(d) & (d > 0)
    if ok.sum() < min_anchors:
        raise DepthError(f"{int(ok.sum())} hand anchors with a valid prediction, need {min_anchors}")
    d, z = d[ok], anchors.z[ok]
    if kind == "metric":
        scale = float(np.median(z / d))
        depth = scale * aligned
    else:
        shift = fit_shift and np.ptp(1 / z) > 0.05 * np.mean(1 / z)  # anchors at one depth cannot fix a shift
        a, b = fit_affine(d, 1 / z, shift=shift)
        if not a > 0:
            raise DepthError(f"metric fit of the disparity gave a non-positive scale ({a:.3g})")
        with np.errstate(divide="ignore"):
            depth = 1.0 / (a * aligned + b)
    return np.where(np.isfinite(depth) & (depth > MIN_DEPTH_M), depth, np.nan).astype(np.float32)
