"""One clip through every stage: detect -> track -> depth -> lift -> register, and the agent mask.

`process_clip` takes a decoded sample (data/schema.py) and returns a `ClipResult`: the object
trajectory (objects.npy, float32 [F, 1, 9]), the agent mask (bool [F, H, W]) and the statistics,
or the reasons the clip failed. A failure is a result, never an exception: no detection above
threshold, no intrinsics, no metric anchor, too few good frames.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np
import torch

from data.embodiment_image import agent_box
from data.trajectory.agent import agent_mask
from data.trajectory.config import TrajectoryConfig, model_dirs
from data.trajectory.depth import DepthError, DepthEstimator, hand_anchors, metric_scale, temporally_align
from data.trajectory.detect import Detection, Detector, iou, object_phrase
from data.trajectory.icp import IcpOptions, Trajectory, register_sequence
from data.trajectory.lift import backproject
from data.trajectory.track import Tracker


@dataclass
class Models:
    detector: Detector
    tracker: Tracker
    depth: DepthEstimator


def load_models(cfg: TrajectoryConfig, device: torch.device) -> Models:
    dtype = getattr(torch, cfg.run.dtype)
    dirs = model_dirs(cfg)
    return Models(
        detector=Detector(dirs["detection"], device=device, dtype=dtype, box_threshold=cfg.detection.box_threshold,
                          text_threshold=cfg.detection.text_threshold),
        tracker=Tracker(dirs["tracking"], device=device, dtype=dtype, mask_threshold=cfg.tracking.mask_threshold),
        depth=DepthEstimator(dirs["depth"], device=device, dtype=dtype, batch_size=cfg.depth.batch_size),
    )


@dataclass
class ClipResult:
    key: str
    ok: bool
    reasons: list[str] = field(default_factory=list)  # why it failed, or the bad frames of a kept clip
    stats: dict = field(default_factory=dict)
    objects: np.ndarray | None = None  # float32 [F, 1, 9]
    mask: np.ndarray | None = None  # bool [F, H, W]


def _fail(key: str, stats: dict, reason: str) -> ClipResult:
    return ClipResult(key=key, ok=False, reasons=[reason], stats=stats)


def intrinsics_of(meta: dict, cfg: TrajectoryConfig) -> np.ndarray | None:
    K = meta.get("intrinsics")
    if K is None:
        K = cfg.camera.intrinsics
    return None if K is None else np.asarray(K, np.float64)


def icp_options(cfg: TrajectoryConfig) -> IcpOptions:
    c = cfg.icp
    return IcpOptions(trim_fraction=c.trim_fraction, overlap_lambda=c.overlap_lambda, max_iterations=c.max_iterations,
                      tolerance=c.tolerance_m, inlier_distance_m=c.inlier_distance_m, point_to_plane=c.point_to_plane)


def _detect(video: np.ndarray, prompt: str, models: Models, cfg: TrajectoryConfig,
            stats: dict) -> tuple[int, Detection, list[Detection]] | str:
    """The object on the first of `search_frames` evenly spaced frames that shows it, and the agents in that
    frame: (frame index, object, agents), or why detection failed."""
    num_frames = video.shape[0]
    phrase = cfg.detection.object_text or object_phrase(prompt)
    stats["object_phrase"] = phrase
    tried = sorted({int(round(x))
                    for x in np.linspace(0, num_frames - 1, min(cfg.detection.search_frames, num_frames))})
    found = None
    for frame_idx in tried:
        objects = models.detector(video[frame_idx], phrase)
        if objects:
            found = frame_idx, objects[0]
            break
    if found is None:
        return f"detection: no box for {phrase!r} above box_threshold {cfg.detection.box_threshold} in frames {tried}"
    frame_idx, target = found
    agents = [a for a in models.detector(video[frame_idx], cfg.detection.agent_text, max_boxes=cfg.detection.max_agents)
              if iou(a.box, target.box) < 0.7]  # the object itself answering to the agent's phrase
    stats.update(detection_frame=frame_idx, object_box=[round(float(x), 1) for x in target.box],
                 object_score=round(target.score, 4), agent_scores=[round(a.score, 4) for a in agents])
    if not agents:
        return (f"detection: no agent box for {cfg.detection.agent_text!r} above box_threshold "
                f"{cfg.detection.box_threshold} in frame {frame_idx}")
    return frame_idx, target, agents


def _registration_stats(traj: Trajectory) -> dict:
    """Per-frame points, fit and convergence of a registered trajectory, rounded for the report."""
    registered = np.isfinite(traj.rms_m)
    return dict(
        points=[int(n) for n in traj.num_points], good_frames=int(traj.good.sum()),
        good_fraction=round(float(traj.good.mean()), 4),
        rms_mm=[None if not np.isfinite(r) else round(float(r) * 1000, 3) for r in traj.rms_m],
        rms_mm_median=round(float(np.median(traj.rms_m[registered])) * 1000, 3) if registered.any() else None,
        inlier_fraction=[round(float(x), 4) for x in traj.inlier_fraction],
        converged=[bool(c) for c in traj.converged])


def process_clip(sample: dict, models: Models, cfg: TrajectoryConfig) -> ClipResult:
    key, video, motion, meta = sample["key"], sample["video"], sample["motion"], sample["meta"]
    num_frames, height, width = video.shape[:3]
    stats: dict = {"frames": num_frames}
    K = intrinsics_of(meta, cfg)
    if K is None:
        return _fail(key, stats, "camera: meta.intrinsics is null and camera.intrinsics is not set")

    # Detection: the object from the prompt, then the agents in the same frame.
    detected = _detect(video, str(meta.get("prompt", "")), models, cfg, stats)
    if isinstance(detected, str):
        return _fail(key, stats, detected)
    frame_idx, target, agents = detected

    # Tracking: object id first, then the agents.
    masks = models.tracker(video, [target.box] + [a.box for a in agents], frame_idx)
    object_masks, agent_masks = masks[0], masks[1:]
    stats["object_area_px"] = [int(a) for a in object_masks.reshape(num_frames, -1).sum(1)]

    # Depth: align and smooth over the static pixels, then metric scale from the hands.
    moving = agent_mask(masks, dilate_px=max(2, cfg.agent.dilate_px))
    pred = models.depth(video)
    kind = models.depth.kind
    aligned = temporally_align(pred, ~moving, shift=kind == "relative", ema=cfg.depth.ema,
                               min_static_fraction=cfg.depth.min_static_fraction, align=cfg.depth.align)
    anchors = hand_anchors(motion, K, (height, width), offset_m=cfg.camera.anchor_offset_m)
    stats.update(depth_kind=kind, anchors=len(anchors))
    try:
        depth = metric_scale(aligned, anchors, kind=kind, min_anchors=cfg.camera.min_anchors,
                             fit_shift=cfg.camera.fit_shift, window_px=cfg.camera.anchor_window_px)
    except DepthError as exc:
        return _fail(key, stats, f"depth: {exc}")

    # Lifting and registration.
    seed = cfg.run.seed + zlib.crc32(key.encode("utf-8"))
    clouds = [backproject(depth[t], object_masks[t], K, erode_px=cfg.lift.erode_px, max_points=cfg.lift.max_points,
                          max_mad=cfg.lift.max_mad, seed=seed + t) for t in range(num_frames)]
    q = cfg.quality
    traj = register_sequence(clouds, options=icp_options(cfg), min_points=q.min_points, max_rms_m=q.max_rms_m,
                             min_inlier_fraction=q.min_inlier_fraction, model_overlap=cfg.icp.model_overlap,
                             voxel_m=cfg.icp.voxel_m)
    good_fraction = float(traj.good.mean())
    stats.update(_registration_stats(traj))
    if good_fraction < q.min_good_fraction:
        return ClipResult(key=key, ok=False, stats=stats, reasons=[
            f"registration: {int(traj.good.sum())} of {num_frames} frames good ({good_fraction:.2f} < "
            f"quality.min_good_fraction {q.min_good_fraction})", *traj.reasons[:8]])
    # The embodiment image's crop: the tracked agents' bbox (undilated) in the frame where they are largest.
    stats["agent_box"] = agent_box(agent_mask(agent_masks, dilate_px=0))
    return ClipResult(key=key, ok=True, reasons=traj.reasons, stats=stats, objects=traj.objects(),
                      mask=agent_mask(agent_masks, dilate_px=cfg.agent.dilate_px))
