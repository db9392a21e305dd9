"""The trajectory pipeline's configuration: defaults <- YAML (`--config FILE`) <- `dotted.key=value`.

Loaded by core/config_io.py like the training config, so unknown keys, wrong types and
impossible values are refused with one line naming the key (exit status 2); a number's domain is declared
with its field (`doc(..., domain=...)`, core.config_io.Domain), as in core/config.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from core.config_io import AT_LEAST_1, NON_NEGATIVE, UNIT, Domain, doc


@dataclass(kw_only=True)
class DetectionConfig:
    model: str | None = doc(None, "Grounding DINO directory or hub id "
                                  "(GroundingDinoForObjectDetection + its processor)")
    object_text: str | None = doc(
        None, "fixed object phrase for every clip; none = the object named in the clip's prompt (detect.object_phrase)")
    agent_text: str = doc("hand. robot gripper.", "Grounding DINO phrases of the agent (the end effector to redraw)")
    box_threshold: float = doc(0.3, "least box score kept (Grounding DINO's threshold)")
    text_threshold: float = doc(0.25, "least token score for a box's phrase")
    max_agents: int = doc(2, "agent boxes tracked at most (two hands)", domain=AT_LEAST_1)
    search_frames: int = doc(4, "frames tried, evenly spaced from the first, until the object is detected",
                             domain=AT_LEAST_1)


@dataclass(kw_only=True)
class TrackingConfig:
    model: str | None = doc(None, "SAM2 directory or hub id (Sam2VideoModel)")
    mask_threshold: float = doc(0.0, "mask logit above which a pixel belongs to a tracked object")


@dataclass(kw_only=True)
class DepthConfig:
    model: str | None = doc(None, "Depth Anything directory or hub id (DepthAnythingForDepthEstimation + processor)")
    batch_size: int = doc(8, "frames per depth-model call", domain=AT_LEAST_1)
    align: bool = doc(True, "fit each frame's scale/shift to the previous frame on the static pixels (anti-flicker)")
    ema: float = doc(0.5, "weight of the past in the EMA over static pixels after alignment; 0 = no smoothing",
                     domain=Domain(lo=0, hi=1, hi_open=True))
    min_static_fraction: float = doc(0.05, "least fraction of static pixels for a frame alignment (else kept as is)")


# A plausible camera: the principal point within this share of the frame's side from its centre, and a horizontal
# field of view in this range (degrees): a K written for another frame size (the source's, before --height) is not.
CENTRE_SHARE = 0.25
FOV_DEGREES = (15.0, 160.0)


def intrinsics_problem(K, height: int, width: int, *, name: str = "camera.intrinsics",
                       frames: str = "clips (the stored size, after --height)") -> str | None:
    """None for a 3x3 K plausible for `frames` of height x width; else one line naming what is not, and, for a K
    that looks written for another frame size, the scale that makes it this one's."""
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        return f"{name}: expected a finite 3x3 matrix, got shape {list(K.shape)}"
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0 or fx <= 0 or fy <= 0:
        return f"{name}: {K.tolist()} is not a camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"
    size = f"the {width}x{height} {frames}"
    if abs(cx - width / 2) > CENTRE_SHARE * width or abs(cy - height / 2) > CENTRE_SHARE * height:
        scale = (width / 2) / cx if cx > 0 else None
        hint = (f"; it looks written for {2 * cx:.0f}x{2 * cy:.0f} frames: scale its first two rows by "
                f"{scale:.4g}" if scale and cy > 0 and abs((height / 2) / cy - scale) < 0.1 * scale else "")
        return (f"{name}: principal point ({cx:g}, {cy:g}) is not near the centre of {size}: K must be for that size, "
                f"where the wrists are projected{hint}")
    fov = float(np.degrees(2 * np.arctan(width / (2 * fx))))
    if not FOV_DEGREES[0] <= fov <= FOV_DEGREES[1]:
        return (f"{name}: fx {fx:g} gives {size} a horizontal field of view of {fov:.0f} degrees (a head camera's is "
                f"{FOV_DEGREES[0]:g} to {FOV_DEGREES[1]:g}): K must be for that size")
    return None


@dataclass(kw_only=True)
class CameraConfig:
    intrinsics: list[list[float]] | None = doc(
        None, "3x3 K of the clips as stored (the size after data.ingest's --height) for clips whose meta.intrinsics "
              "is null (PH2D, whose head-frame wrist poses are then taken as camera-frame); none = such clips fail")
    anchor_offset_m: float = doc(
        0.01, "depth of the wrist joint behind the hand's visible surface (subtracted from the anchor depth)")
    anchor_window_px: int = doc(2, "half side of the window whose median depth is read at a projected wrist")
    min_anchors: int = doc(3, "least (frame, hand) anchors for the metric scale of relative depth", domain=AT_LEAST_1)
    fit_shift: bool = doc(True, "fit 1/z = a d + b to the anchors (else a d, b = 0); needs anchor depths that vary")

    def __post_init__(self):
        if self.intrinsics is not None and (len(self.intrinsics) != 3 or any(len(r) != 3 for r in self.intrinsics)):
            raise ValueError("camera.intrinsics: expected a 3x3 matrix")


@dataclass(kw_only=True)
class LiftConfig:
    erode_px: int = doc(2, "erosion of the object mask before lifting (silhouette pixels mix depths)")
    max_points: int = doc(3000, "points per frame at most (seeded subsample)")
    max_mad: float = doc(4.0, "drop points further than this many MADs from the mask's median depth")


@dataclass(kw_only=True)
class IcpConfig:
    trim_fraction: float = doc(0.5, "least fraction of correspondences kept per iteration "
                                    "(1 and no lambda = plain ICP)",
                               domain=Domain(lo=0, hi=1, lo_open=True))
    overlap_lambda: float | None = doc(2.0, "keep the closest fraction f minimising rms(f)/f^lambda; "
                                            "none = exactly trim_fraction")
    max_iterations: int = doc(100, "ICP iterations at most")
    tolerance_m: float = doc(1e-5, "convergence: an update moves a unit sphere's points less than this")
    inlier_distance_m: float = doc(0.005, "a point within this distance of its match after alignment is an inlier")
    point_to_plane: bool = doc(False, "point-to-plane update instead of point-to-point (slides under heavy occlusion)")
    voxel_m: float = doc(0.002, "voxel of the object model the frames are refined against")
    model_overlap: float = doc(0.7, "least inlier fraction of a frame on the model for the refinement to be used")


@dataclass(kw_only=True)
class QualityConfig:
    min_points: int = doc(50, "a frame needs this many object points to be registered")
    max_rms_m: float = doc(0.008, "a registered frame's fit RMS at most")
    min_inlier_fraction: float = doc(0.5, "a registered frame's inlier fraction at least")
    min_good_fraction: float = doc(0.8, "a clip is kept when at least this fraction of its frames is good", domain=UNIT)


@dataclass(kw_only=True)
class AgentConfig:
    dilate_px: int = doc(8, "dilation radius of the tracked agent mask in pixels (covers tracking error at the edge)",
                         domain=NON_NEGATIVE)


@dataclass(kw_only=True)
class RunConfig:
    device: str = doc("auto", "torch device; auto = cuda:LOCAL_RANK when CUDA is available, else cpu")
    dtype: Literal["float32", "bfloat16", "float16"] = doc("float32", "dtype of the three models")
    seed: int = doc(0, "seed of the point subsampling")
    merge_timeout_s: float = doc(86400.0, "rank 0 waits this long for the other ranks before merging")
    give_up_after: int = doc(8, "stop a rank whose first this many clips all fail (none kept before), naming the "
                                "likely cause (e.g. wrists off the frame: the intrinsics); 0 = process every clip",
                             domain=NON_NEGATIVE)


@dataclass(kw_only=True)
class TrajectoryConfig:
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    lift: LiftConfig = field(default_factory=LiftConfig)
    icp: IcpConfig = field(default_factory=IcpConfig)
    quality: QualityConfig = field(default_factory=QualityConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def __post_init__(self):
        for name in ("detection", "tracking", "depth"):
            if not getattr(self, name).model:
                raise ValueError(f"{name}.model: required (a model directory or hub id)")


def model_dirs(cfg: TrajectoryConfig) -> dict[str, str]:
    """The three model entries (directories or hub ids, ID@REV for a revision) resolved to local directories
    through the hub cache, as the training models are (model/hub.py); ConfigError naming the entry if one is not.
    Here, beside the settings, so that a command checks them without loading the models' libraries."""
    from model import hub

    return {name: str(hub.resolve(getattr(cfg, name).model, what=f"{name}.model", ignore_patterns=hub.OTHER_FRAMEWORKS))
            for name in ("detection", "tracking", "depth")}
