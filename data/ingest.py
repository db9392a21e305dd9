"""Real episodes (PH2D, EgoDex) -> shards in the sample schema (DESIGN.md section 4).

    python -m data.ingest ph2d   --input DIR --out DIR [options]
    python -m data.ingest egodex --input DIR --out DIR [options]

Both sources are 30 Hz. Episodes are resampled to 15 fps (every `--stride`-th source frame; the
source indices go into meta.frame_indices), cut into non-overlapping clips of `--frames` frames,
and the tail shorter than a clip is dropped and counted. Each clip is one sample, written through
`data.schema.encode_sample` into `shard-%06d.tar` files of about `--shard-size-mb` MiB, with a
manifest.json next to them.

What the sources give and what they lack (recorded per sample in meta["missing"] and
meta["derived"], and summed up in the manifest):

- PH2D (`<task-dir>/processed_episode_<n>.hdf5`): JPEG frames, wrist poses as stored (position +
  6-D rotation, first two rows; in PH2D's head frame), 6 keypoints per hand. No intrinsics, no
  agent mask (written as all ones, VACE's "no mask means all ones"), no objects.
- EgoDex (`<task>/<k>.hdf5` + `<k>.mp4`): world-frame SE(3) transforms of the camera and the hand
  joints, intrinsics. Wrist poses are moved into the camera frame (OpenCV axes, as in
  data/synthetic.py), the agent mask is derived by projecting the hand joints. No objects.
- Grip, for both: derived from the thumb-index fingertip distance (`grip_from_distance`).
- Objects, for both: an empty [F, 0, 9] array until the trajectory pipeline exists.

A bad episode (unreadable HDF5, missing dataset, images and states of different lengths,
undecodable frame) is skipped with a one-line warning and counted; the run goes on.
Exit status: 0 when clips were written, 1 when none were, 2 for bad usage (missing input
directory, nothing to ingest, an output directory holding shards without --overwrite).
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import multiprocessing
import os
import re
import sys
from dataclasses import dataclass, field

import cv2
import h5py
import numpy as np

from data.rotation import matrix_to_rotation_6d
from data.schema import encode_sample
from data.shards import ShardSetWriter, write_manifest

SOURCE_FPS = 30.0  # both PH2D and EgoDex are captured at 30 Hz
HANDS = ("left", "right")  # the fixed hand order of motion[:, h]
MIB = 1024 * 1024

# Grip from the thumb-index fingertip distance d (metres), 1 = closed as in data/synthetic.py:
#   grip = clip((GRIP_OPEN_M - d) / (GRIP_OPEN_M - GRIP_CLOSED_M), 0, 1)
# GRIP_CLOSED_M: the tip joints of a pinch sit about 1-2 cm apart (the joints are inside the
# finger pads, so touching skin does not mean d = 0). GRIP_OPEN_M: a relaxed open hand spreads
# thumb and index tips about 10 cm. Linear in between. A wide grasp (a cup held with the whole
# hand) reads as half open: the thumb-index distance cannot see it.
GRIP_OPEN_M = 0.10
GRIP_CLOSED_M = 0.02

# PH2D's 128-d action / observation.state layout (REFERENCES.md, "PH2D").
PH2D_WRIST = {"left": slice(80, 89), "right": slice(30, 39)}  # position 3 + 6-D rotation (rows)
PH2D_KEYPOINTS = {"left": slice(10, 28), "right": slice(40, 58)}  # 6 points x 3, wrist-relative
PH2D_THUMB_TIP, PH2D_INDEX_TIP = 1, 2  # keypoint rows (0 wrist, 1 thumb, 2 index, 3 middle, 4 ring, 5 little)
PH2D_VECTOR_DIM = 128

# EgoDex.
EGODEX_DEFAULT_HEIGHT = 480
EGODEX_DEFAULT_K = np.array([[736.6339, 0.0, 960.0], [0.0, 736.6339, 540.0], [0.0, 0.0, 1.0]])  # at 1920x1080
EGODEX_DEFAULT_K_SIZE = (1080, 1920)  # (height, width) the default intrinsics belong to
ARKIT_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])  # camera axes x right, y up, z back -> x right, y down, z forward
MASK_MARGIN_M = 0.02  # joint hull dilation at the hand's depth: finger/palm thickness + tracking error
MIN_DEPTH_M = 0.05  # joints closer to the camera than this (or behind it) are not projected
_HAND_JOINT = r"(Hand|Thumb[A-Za-z]*|(Index|Middle|Ring|Little)Finger[A-Za-z]*)"


class EpisodeError(Exception):
    """An episode that cannot be used; the message says what is wrong with it."""


@dataclass(frozen=True)
class Options:
    """Everything a worker needs to turn one episode into samples."""

    source: str  # "ph2d" or "egodex"
    frames: int = 81
    stride: int = 2
    height: int | None = None  # None: the source default (PH2D native, EgoDex 480); never upscales
    image_size: int = 224  # side of the square embodiment image
    grip_open_m: float = GRIP_OPEN_M
    grip_closed_m: float = GRIP_CLOSED_M
    camera: str = "left"  # PH2D: which eye
    vector: str = "action"  # PH2D: which 128-d vector holds the motion
    mask: str = "project"  # EgoDex: "project" (joint hull) or "ones"
    mask_margin_m: float = MASK_MARGIN_M
    mask_forearm: bool = False  # EgoDex: include the forearm joint in the hull
    camera_convention: str = "auto"  # EgoDex: "auto", "opencv" or "arkit"
    length_tolerance: int = 0  # EgoDex: allowed |video frames - transform frames|

    @property
    def fps(self) -> float:
        return SOURCE_FPS / self.stride


@dataclass
class EpisodeResult:
    """One episode's samples (already encoded) and its counts; `problem` set means it was skipped."""

    file: str
    samples: list[dict] = field(default_factory=list)
    task: str | None = None
    embodiment: str | None = None
    num_source_frames: int = 0
    dropped_frames: int = 0  # resampled frames in the tail shorter than a clip
    dropped_source_frames: int = 0  # source frames after the last clip
    skipped_clips: list[str] = field(default_factory=list)  # clip-level problems (non-finite motion)
    missing: list[str] = field(default_factory=list)
    derived: list[str] = field(default_factory=list)  # fields computed here rather than read from the source
    embodiment_images: dict = field(default_factory=lambda: {"agent_crop": 0, "first_frame": 0})
    problem: str | None = None


# --- shared pieces ---------------------------------------------------------------------------


def grip_from_distance(distance_m: np.ndarray, *, open_m: float = GRIP_OPEN_M,
                       closed_m: float = GRIP_CLOSED_M) -> np.ndarray:
    """Thumb-index fingertip distance (metres) -> grip in [0, 1], 1 = closed (see GRIP_OPEN_M)."""
    if not open_m > closed_m:
        raise ValueError(f"the open distance ({open_m} m) must exceed the closed one ({closed_m} m)")
    return np.clip((open_m - np.asarray(distance_m, np.float64)) / (open_m - closed_m), 0.0, 1.0)


def plan_clips(num_source_frames: int, *, stride: int, frames: int) -> tuple[np.ndarray, int, int]:
    """Resampled source indices [M], the number of whole clips, and the resampled frames dropped."""
    indices = np.arange(0, num_source_frames, stride)
    num_clips = len(indices) // frames
    return indices, num_clips, len(indices) - num_clips * frames


def output_size(height: int, width: int, target_height: int | None) -> tuple[int, int]:
    """(height, width) of the stored frames: downscaled to target_height, width by aspect, both even."""
    if target_height is None or target_height >= height:
        return height - height % 2, width - width % 2  # native (an odd row/column is cut off)
    out_w = max(2, 2 * round(width * target_height / height / 2))
    return target_height, out_w


def fit_frame(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize (area filter) or, at native size, crop an odd last row/column."""
    height, width = size
    if frame.shape[:2] == (height, width):
        return frame
    if frame.shape[0] - frame.shape[0] % 2 == height and frame.shape[1] - frame.shape[1] % 2 == width:
        return np.ascontiguousarray(frame[:height, :width])
    return cv2.resize(frame, (width, height), interpolation=cv2.INTER_AREA)


def letterbox(image: np.ndarray, size: int) -> np.ndarray:
    """The whole image, scaled to fit a size x size square, padded with black."""
    h, w = image.shape[:2]
    scale = size / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    out = np.zeros((size, size, 3), np.uint8)
    top, left = (size - nh) // 2, (size - nw) // 2
    out[top:top + nh, left:left + nw] = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return out


def square_crop(image: np.ndarray, region: np.ndarray, size: int, *, pad: float = 1.15) -> np.ndarray:
    """A square around the True pixels of `region` (side = pad x the longer bbox side), size x size."""
    ys, xs = np.nonzero(region)
    cy, cx = (ys.min() + ys.max() + 1) / 2, (xs.min() + xs.max() + 1) / 2
    half = max(4.0, pad * max(ys.max() - ys.min() + 1, xs.max() - xs.min() + 1) / 2)
    top, left = int(np.floor(cy - half)), int(np.floor(cx - half))
    side = int(np.ceil(2 * half))
    h, w = image.shape[:2]
    border = max(0, -top, -left, top + side - h, left + side - w)
    padded = cv2.copyMakeBorder(image, border, border, border, border, cv2.BORDER_REPLICATE) if border else image
    crop = padded[top + border:top + border + side, left + border:left + border + side]
    return cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA)


def _text(value) -> str | None:
    """An HDF5 attribute (str, bytes, numpy scalar or 1-element array) -> stripped str, or None."""
    if value is None:
        return None
    if isinstance(value, np.ndarray):
        if value.size != 1:
            return None
        value = value.reshape(-1)[0]
    if isinstance(value, (bytes, np.bytes_)):
        value = value.decode("utf-8", errors="replace")
    text = str(value).strip()
    return text or None


def _flag(value) -> bool | None:
    """An HDF5 boolean attribute (numpy bool, int or the strings 'True'/'False') -> bool, or None."""
    text = _text(value)
    if text is None:
        return None
    if text.lower() in ("true", "1", "yes"):
        return True
    if text.lower() in ("false", "0", "no"):
        return False
    return None


def _natural_key(path: str):
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path)]


def _episode_id(source: str, rel: str) -> str:
    return f"{source}/{os.path.splitext(rel)[0].replace(os.sep, '/')}"


def _motion(positions: dict, rotations_6d: dict, grips: dict) -> np.ndarray:
    """Per-hand [N, 3], [N, 6], [N] -> [N, hands, 10] in HANDS order."""
    return np.stack([np.concatenate([positions[h], rotations_6d[h], grips[h][:, None]], -1) for h in HANDS], 1)


def _clip_sample(*, opts: Options, episode: str, clip_index: int, frame_indices: np.ndarray, video, mask,
                 motion, embodiment_image, meta_extra: dict, result: EpisodeResult) -> bool:
    """Encode one clip into result.samples (True), or note why it was skipped (False)."""
    start = int(frame_indices[0])
    key = f"{episode}/{start:06d}"
    if not np.isfinite(motion).all():
        bad = sorted({HANDS[h] for h in np.nonzero(~np.isfinite(motion).all(axis=(0, 2)))[0]})
        result.skipped_clips.append(f"{key}: non-finite motion ({', '.join(bad)} hand)")
        return False
    meta = {
        "fps": opts.fps,
        "source": opts.source,
        "episode": episode,
        "frame_indices": [int(i) for i in frame_indices],
        "clip_index": clip_index,
        "clip_start": start,
        "source_fps": SOURCE_FPS,
        "hands": list(HANDS),
        **meta_extra,
    }
    result.samples.append(encode_sample(
        key=key, video=np.stack(video), mask=np.asarray(mask, bool), motion=motion.astype(np.float32),
        objects=np.zeros((len(frame_indices), 0, 9), np.float32), embodiment_image=embodiment_image, meta=meta))
    return True


def _grip_note(opts: Options, where: str) -> dict:
    return {
        "grip": f"thumb-index fingertip distance d in metres ({where}): "
                f"grip = clip(({opts.grip_open_m} - d) / ({opts.grip_open_m} - {opts.grip_closed_m}), 0, 1); "
                "1 = closed, 0 = open",
        "grip_open_m": opts.grip_open_m,
        "grip_closed_m": opts.grip_closed_m,
    }


# --- PH2D ------------------------------------------------------------------------------------


def find_ph2d(root: str, pattern: str | None = None) -> list[str]:
    return _find(root, pattern or "**/processed_episode_*.hdf5")


def ingest_ph2d_episode(root: str, rel: str, opts: Options) -> EpisodeResult:
    """One PH2D HDF5 -> samples. Raises EpisodeError for a bad episode."""
    path = os.path.join(root, rel)
    result = EpisodeResult(file=rel)
    image_key = f"observation.image.{opts.camera}"
    try:
        handle = h5py.File(path, "r")
    except OSError as exc:
        raise EpisodeError(f"unreadable HDF5 ({exc})") from None
    with handle as f:
        for name in (opts.vector, image_key):
            if name not in f:
                raise EpisodeError(f"missing dataset {name!r} (has {sorted(f.keys())})")
        vector = np.asarray(f[opts.vector][()], np.float64)
        if vector.ndim != 2 or vector.shape[1] < PH2D_VECTOR_DIM:
            raise EpisodeError(f"{opts.vector} has shape {list(vector.shape)}, expected [N, {PH2D_VECTOR_DIM}]")
        images = f[image_key]
        if images.ndim != 2 or images.dtype != np.uint8:
            raise EpisodeError(f"{image_key} has shape {list(images.shape)} dtype {images.dtype}, "
                               "expected JPEG bytes padded to [N, max_len] uint8")
        num = vector.shape[0]
        lengths = {image_key: images.shape[0], opts.vector: num}
        for other in ("action", "observation.state"):
            if other in f and other != opts.vector:
                lengths[other] = f[other].shape[0]
        if len(set(lengths.values())) > 1:
            raise EpisodeError("length mismatch: " + ", ".join(f"{k} has {v}" for k, v in lengths.items()))
        task = os.path.basename(os.path.dirname(os.path.abspath(path)))
        prompt = _text(f.attrs.get("description"))
        embodiment = _text(f.attrs.get("embodiment"))
        sim = f.attrs.get("sim")
        missing = ["objects", "mask", "intrinsics"]
        derived = {
            "motion_frame": f"as stored in {opts.vector} (PH2D's head frame): left wrist [80:89], "
                            "right wrist [30:39], position + 6-D rotation (first two rows)",
            **_grip_note(opts, "PH2D keypoint rows 1 and 2, wrist-relative; keypoints all zero -> 0"),
            "mask": "all ones: the source has no agent mask (VACE: no mask means all ones)",
            "objects": "none: the source has no object poses (empty [F, 0, 9])",
            "embodiment_image": "first frame of the clip, letterboxed (the agent is not located: no intrinsics)",
            "video": f"{image_key} (JPEG, RGB after decode)",
        }
        if prompt is None:
            prompt = task.replace("_", " ")
            missing.append("prompt")
            derived["prompt"] = "the task directory name (no description attribute)"
        if embodiment is None:
            embodiment = "unknown"
            missing.append("embodiment")

        positions, rotations, grips, no_keypoints = {}, {}, {}, {}
        for hand in HANDS:
            wrist = vector[:, PH2D_WRIST[hand]]
            positions[hand], rotations[hand] = wrist[:, :3], wrist[:, 3:9]
            keypoints = vector[:, PH2D_KEYPOINTS[hand]].reshape(num, 6, 3)
            tips = keypoints[:, [PH2D_THUMB_TIP, PH2D_INDEX_TIP]]
            absent = ~tips.any(axis=(1, 2))
            grips[hand] = np.where(absent, 0.0, grip_from_distance(
                np.linalg.norm(tips[:, 0] - tips[:, 1], axis=-1), open_m=opts.grip_open_m, closed_m=opts.grip_closed_m))
            no_keypoints[hand] = absent
        motion = _motion(positions, rotations, grips)

        indices, num_clips, dropped = plan_clips(num, stride=opts.stride, frames=opts.frames)
        result.task, result.embodiment, result.num_source_frames = task, embodiment, num
        result.dropped_frames = dropped
        result.dropped_source_frames = num - (int(indices[num_clips * opts.frames - 1]) + 1 if num_clips else 0)
        result.missing = missing
        result.derived = ["grip"] + (["prompt"] if "prompt" in missing else [])
        size = None
        episode = _episode_id("ph2d", rel)
        for clip in range(num_clips):
            frame_indices = indices[clip * opts.frames:(clip + 1) * opts.frames]
            rows = images[int(frame_indices[0]):int(frame_indices[-1]) + 1:opts.stride]
            video = []
            for index, row in zip(frame_indices, rows):
                # human-policy encodes RGB arrays with cv2.imencode, so cv2.imdecode gives RGB back.
                frame = cv2.imdecode(np.asarray(row), cv2.IMREAD_COLOR)
                if frame is None:
                    raise EpisodeError(f"undecodable JPEG at frame {int(index)} of {image_key}")
                if size is None:
                    native = frame.shape[:2]
                    size = output_size(*native, opts.height)
                    derived["video"] += f", {native[1]}x{native[0]} -> {size[1]}x{size[0]}"
                elif frame.shape[:2] != native:
                    raise EpisodeError(f"frame {int(index)} of {image_key} is {frame.shape[1]}x{frame.shape[0]}, "
                                       f"earlier frames {native[1]}x{native[0]}")
                video.append(fit_frame(frame, size))
            clip_motion = motion[frame_indices]
            clip_derived = dict(derived)
            for hand in HANDS:
                if no_keypoints[hand][frame_indices].any():
                    clip_derived[f"{hand}_frames_without_keypoints"] = int(no_keypoints[hand][frame_indices].sum())
            _clip_sample(
                opts=opts, episode=episode, clip_index=clip, frame_indices=frame_indices, video=video,
                mask=np.ones((len(video), *size), bool), motion=clip_motion,
                embodiment_image=letterbox(video[0], opts.image_size),
                meta_extra={"prompt": prompt, "task": task, "embodiment": embodiment, "intrinsics": None,
                            "source_file": rel, "sim": _flag(sim),
                            "missing": missing, "derived": clip_derived},
                result=result)
    result.embodiment_images["first_frame"] = len(result.samples)
    return result


# --- EgoDex ----------------------------------------------------------------------------------


def find_egodex(root: str, pattern: str | None = None) -> list[str]:
    return _find(root, pattern or "**/*.hdf5")


def egodex_prompt(attrs) -> tuple[str | None, str | None]:
    """(prompt, the attribute it came from), following EgoDex's own loader.

    llm_type "reversible": which_llm_description "2" picks llm_description2, anything else
    llm_description; other llm_type values: llm_description; no llm_type: which_llm_description
    is honoured when llm_description2 exists. Files without llm_description: `description`.
    """
    first, second = _text(attrs.get("llm_description")), _text(attrs.get("llm_description2"))
    which, kind = _text(attrs.get("which_llm_description")), _text(attrs.get("llm_type"))
    if first is not None:
        if which == "2" and second is not None and kind in ("reversible", None):
            return second, "llm_description2"
        return first, "llm_description"
    if second is not None and which == "2":
        return second, "llm_description2"
    old = _text(attrs.get("description"))
    if old is not None:
        return old, "description"
    return None, None


def camera_from_world(world_T_camera: np.ndarray, world_T_x: np.ndarray) -> np.ndarray:
    """camera_T_x = inv(world_T_camera) @ world_T_x, for [..., 4, 4] stacks."""
    return np.linalg.inv(world_T_camera) @ world_T_x


def project(points_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV camera-frame points [..., 3] -> pixel coordinates [..., 2] and in-front flags [...]."""
    z = points_cam[..., 2]
    valid = z > MIN_DEPTH_M
    uvw = points_cam @ K.T
    uv = uvw[..., :2] / np.where(valid, z, 1.0)[..., None]
    return np.clip(uv, -1e5, 1e5), valid


def hand_mask(uv: np.ndarray, valid: np.ndarray, depth: np.ndarray, *, fx: float, margin_m: float,
              size: tuple[int, int]) -> np.ndarray:
    """Convex hull of one hand's projected joints, dilated by margin_m at the hand's depth (uint8 0/1)."""
    mask = np.zeros(size, np.uint8)
    if not valid.any():
        return mask
    points = np.round(uv[valid] * 16).astype(np.int32)  # 4 fractional bits
    hull = cv2.convexHull(points.reshape(-1, 1, 2))
    cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    cv2.polylines(mask, [hull], True, 1, 1, lineType=cv2.LINE_8, shift=4)  # degenerate hulls (1-2 points)
    radius = max(1, int(round(fx * margin_m / float(np.median(depth[valid])))))
    radius = min(radius, max(size))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.dilate(mask, kernel)


def _read_video(path: str, *, stride: int, size_for) -> tuple[list[np.ndarray], int, tuple[int, int]]:
    """Every stride-th frame (RGB, fitted to size_for(native)) and the total number of frames."""
    capture = cv2.VideoCapture(path, cv2.CAP_FFMPEG)
    if not capture.isOpened():
        raise EpisodeError(f"cannot open video {os.path.basename(path)}")
    frames, count, native, size = [], 0, None, None
    try:
        while capture.grab():
            if count % stride == 0:
                ok, frame = capture.retrieve()
                if not ok:
                    raise EpisodeError(f"undecodable video frame {count} in {os.path.basename(path)}")
                if native is None:
                    native = frame.shape[:2]
                    size = size_for(native)
                elif frame.shape[:2] != native:
                    raise EpisodeError(f"video frame {count} is {frame.shape[1]}x{frame.shape[0]}, "
                                       f"earlier frames {native[1]}x{native[0]}")
                frames.append(fit_frame(np.ascontiguousarray(frame[..., ::-1]), size))
            count += 1
    finally:
        capture.release()
    if not count:
        raise EpisodeError(f"no decodable frame in {os.path.basename(path)}")
    return frames, count, native


def ingest_egodex_episode(root: str, rel: str, opts: Options) -> EpisodeResult:
    """One EgoDex HDF5 + mp4 -> samples. Raises EpisodeError for a bad episode."""
    path = os.path.join(root, rel)
    video_path = os.path.splitext(path)[0] + ".mp4"
    result = EpisodeResult(file=rel)
    if not os.path.isfile(video_path):
        raise EpisodeError(f"missing paired video {os.path.basename(video_path)}")
    try:
        handle = h5py.File(path, "r")
    except OSError as exc:
        raise EpisodeError(f"unreadable HDF5 ({exc})") from None
    with handle as f:
        if "transforms" not in f:
            raise EpisodeError(f"missing group 'transforms' (has {sorted(f.keys())})")
        transforms = f["transforms"]
        required = ["camera"] + [f"{h}{j}" for h in HANDS for j in ("Hand", "ThumbTip", "IndexFingerTip")]
        for name in required:
            if name not in transforms:
                raise EpisodeError(f"missing dataset transforms/{name}")
        num = transforms["camera"].shape[0]
        mask_joints = {}
        for hand in HANDS:
            pattern = re.compile(rf"^{hand}({_HAND_JOINT}{'|Forearm' if opts.mask_forearm else ''})$")
            mask_joints[hand] = sorted(n for n in transforms if pattern.match(n))
        poses = {}
        for name in sorted(set(required) | {n for names in mask_joints.values() for n in names}):
            data = transforms[name]
            if data.shape != (num, 4, 4):
                raise EpisodeError(f"transforms/{name} has shape {list(data.shape)}, expected [{num}, 4, 4]")
            poses[name] = np.asarray(data[()], np.float64)
        K_source = None
        if "camera/intrinsic" in f:
            K_source = np.asarray(f["camera/intrinsic"][()], np.float64)
            if K_source.shape != (3, 3):
                raise EpisodeError(f"camera/intrinsic has shape {list(K_source.shape)}, expected [3, 3]")
        confidences = {h: np.asarray(f[f"confidences/{h}Hand"][()], np.float64)
                       for h in HANDS if f"confidences/{h}Hand" in f and f[f"confidences/{h}Hand"].shape == (num,)}
        prompt, prompt_source = egodex_prompt(f.attrs)
        llm_type = _text(f.attrs.get("llm_type"))

    frames, num_video, native = _read_video(
        video_path, stride=opts.stride, size_for=lambda hw: output_size(*hw, opts.height or EGODEX_DEFAULT_HEIGHT))
    if abs(num_video - num) > opts.length_tolerance:
        raise EpisodeError(f"length mismatch: video has {num_video} frames, transforms have {num}")
    num = min(num, num_video)
    size = frames[0].shape[:2]
    task = os.path.basename(os.path.dirname(os.path.abspath(path)))
    missing = ["objects"]
    derived = {}

    # Intrinsics of the stored frames: the file's (or EgoDex's constant default), scaled.
    if K_source is None:
        K_source = EGODEX_DEFAULT_K.copy()
        K_source[0] *= native[1] / EGODEX_DEFAULT_K_SIZE[1]
        K_source[1] *= native[0] / EGODEX_DEFAULT_K_SIZE[0]
        derived["intrinsics"] = "EgoDex's default (no camera/intrinsic), scaled to the video, then to the output"
    else:
        derived["intrinsics"] = "camera/intrinsic scaled to the output size"
    K = np.diag([size[1] / native[1], size[0] / native[0], 1.0]) @ K_source

    # Camera-frame poses, OpenCV axes. EgoDex's camera pose is world_T_camera; the camera's own
    # axis convention is checked against the data: the hands must be in front (z > 0).
    indices, num_clips, dropped = plan_clips(num, stride=opts.stride, frames=opts.frames)
    world_T_camera = poses["camera"][indices]
    cam = {name: camera_from_world(world_T_camera, pose[indices]) for name, pose in poses.items() if name != "camera"}
    convention = opts.camera_convention
    if convention == "auto":
        depth = np.concatenate([cam[f"{h}Hand"][:, 2, 3] for h in HANDS])
        convention = "arkit" if np.nanmedian(depth) < 0 else "opencv"
    if convention == "arkit":
        cam = {name: ARKIT_TO_OPENCV @ pose for name, pose in cam.items()}
    derived["motion_frame"] = (
        "camera frame, OpenCV axes (x right, y down, z forward): camera_T_hand = inv(world_T_camera) @ "
        f"world_T_hand{', then y and z flipped (ARKit camera axes)' if convention == 'arkit' else ''}; "
        f"camera convention {convention}{' (detected: hands in front)' if opts.camera_convention == 'auto' else ''}")
    derived["rotation_6d"] = "first two rows of camera_T_hand's rotation"
    derived.update(_grip_note(opts, "transforms/<hand>ThumbTip and <hand>IndexFingerTip"))

    positions, rotations, grips = {}, {}, {}
    for hand in HANDS:
        wrist = cam[f"{hand}Hand"]
        positions[hand], rotations[hand] = wrist[:, :3, 3], matrix_to_rotation_6d(wrist[:, :3, :3])
        distance = np.linalg.norm(cam[f"{hand}ThumbTip"][:, :3, 3] - cam[f"{hand}IndexFingerTip"][:, :3, 3], axis=-1)
        grips[hand] = grip_from_distance(distance, open_m=opts.grip_open_m, closed_m=opts.grip_closed_m)
    motion = _motion(positions, rotations, grips)

    if opts.mask == "project":
        joints = {h: np.stack([cam[n][:, :3, 3] for n in mask_joints[h]], 1) for h in HANDS}  # [M, J, 3]
        projected = {h: project(joints[h], K) for h in HANDS}
        joint_counts = ", ".join(f"{h} {len(mask_joints[h])}" for h in HANDS)
        derived["mask"] = (f"per hand, convex hull of the projected joints ({joint_counts}), "
                           f"dilated by {opts.mask_margin_m} m at the hand's median depth")
    else:
        missing.append("mask")
        derived["mask"] = "all ones (--mask ones; VACE: no mask means all ones)"
    derived["objects"] = "none: the source has no object poses (empty [F, 0, 9])"
    if prompt is None:
        prompt = task.replace("_", " ")
        missing.append("prompt")
        prompt_source = "task directory name"
    derived["prompt"] = prompt_source

    result.task, result.embodiment, result.num_source_frames = task, "human", num
    result.dropped_frames = dropped
    result.dropped_source_frames = num - (int(indices[num_clips * opts.frames - 1]) + 1 if num_clips else 0)
    result.missing = missing
    result.derived = ["grip", "motion_frame"] + (["mask"] if opts.mask == "project" else []) + (
        ["intrinsics"] if "default" in derived["intrinsics"] else []) + (["prompt"] if "prompt" in missing else [])
    episode = _episode_id("egodex", rel)
    for clip in range(num_clips):
        window = slice(clip * opts.frames, (clip + 1) * opts.frames)
        frame_indices = indices[window]
        video = frames[window]
        clip_derived = dict(derived)
        if opts.mask == "project":
            per_hand = {h: np.stack([hand_mask(projected[h][0][j], projected[h][1][j], joints[h][j, :, 2], fx=K[0, 0],
                                               margin_m=opts.mask_margin_m, size=size)
                                     for j in range(window.start, window.stop)]) for h in HANDS}
            mask = np.logical_or(per_hand["left"], per_hand["right"])
            area = {h: per_hand[h].reshape(len(video), -1).sum(1) for h in HANDS}
            seen = np.nonzero(area["left"] + area["right"])[0]
        else:
            mask = np.ones((len(video), *size), bool)
            seen = []
        if len(seen):
            j = int(seen[0])
            hand = max(HANDS, key=lambda h: area[h][j])
            image = square_crop(video[j], per_hand[hand][j] > 0, opts.image_size)
            clip_derived["embodiment_image"] = f"square crop around the {hand} hand's mask in clip frame {j}"
            kind = "agent_crop"
        else:
            image = letterbox(video[0], opts.image_size)
            clip_derived["embodiment_image"] = "first frame of the clip, letterboxed (no hand located)"
            kind = "first_frame"
        for hand, conf in confidences.items():
            clip_derived[f"{hand}_hand_confidence_mean"] = round(float(np.mean(conf[frame_indices])), 4)
        meta_extra = {"prompt": prompt, "task": task, "embodiment": "human", "intrinsics": K.tolist(),
                      "source_file": rel, "llm_type": llm_type, "missing": missing, "derived": clip_derived}
        if _clip_sample(opts=opts, episode=episode, clip_index=clip, frame_indices=frame_indices, video=video,
                        mask=mask, motion=motion[window], embodiment_image=image, meta_extra=meta_extra, result=result):
            result.embodiment_images[kind] += 1
    return result


# --- the run ---------------------------------------------------------------------------------

INGEST = {"ph2d": (find_ph2d, ingest_ph2d_episode), "egodex": (find_egodex, ingest_egodex_episode)}


def _find(root: str, pattern: str) -> list[str]:
    paths = glob.glob(os.path.join(glob.escape(root), pattern), recursive=True)
    return sorted((os.path.relpath(p, root) for p in paths if os.path.isfile(p)), key=_natural_key)


def _work(job: tuple[str, str, Options]) -> EpisodeResult:
    """Worker entry: never raises, a bad episode comes back with `problem` set."""
    root, rel, opts = job
    try:
        return INGEST[opts.source][1](root, rel, opts)
    except EpisodeError as exc:
        return EpisodeResult(file=rel, problem=str(exc))
    except Exception as exc:  # noqa: BLE001 - a broken file may raise anything from h5py/cv2; keep going
        return EpisodeResult(file=rel, problem=f"{type(exc).__name__}: {exc}")


def ingest(*, opts: Options, input_dir: str, out: str, shard_size_mb: float = 1024.0, pattern: str | None = None,
           limit: int | None = None, workers: int = 1, log=None) -> dict:
    """Ingest every episode under input_dir into shards in out; returns (and writes) the manifest."""
    log = log if log is not None else sys.stderr
    find = INGEST[opts.source][0]
    files = find(input_dir, pattern)
    if limit is not None:
        files = files[:limit]
    os.makedirs(out, exist_ok=True)
    shards = ShardSetWriter(out, max_bytes=shard_size_mb * MIB)
    counts = {"per_task": {}, "per_embodiment": {}, "per_pair": {}}
    totals = dict(clips=0, episodes=len(files), episodes_ok=0, episodes_bad=0, episodes_without_clips=0,
                  source_frames=0, dropped_frames=0, dropped_source_frames=0)
    bad, skipped, missing, derived = [], [], {}, {}
    embodiment_images = {"agent_crop": 0, "first_frame": 0}
    jobs = [(input_dir, rel, opts) for rel in files]
    if workers > 1:
        # spawn, not fork: a forked child of a process with running threads (torch, OpenCV, a test runner)
        # can inherit a held lock and hang (seen once in CI).
        pool = multiprocessing.get_context("spawn").Pool(workers, initializer=cv2.setNumThreads, initargs=(1,))
        results = pool.imap(_work, jobs)  # in order: the shards do not depend on the worker count
    else:
        pool, results = None, map(_work, jobs)
    with shards:
        try:
            for result in results:
                if result.problem is not None:
                    print(f"warning: skipping {os.path.join(input_dir, result.file)}: {result.problem}", file=log)
                    bad.append({"file": result.file, "problem": result.problem})
                    totals["episodes_bad"] += 1
                    continue
                totals["episodes_ok"] += 1
                totals["source_frames"] += result.num_source_frames
                totals["dropped_frames"] += result.dropped_frames
                totals["dropped_source_frames"] += result.dropped_source_frames
                for problem in result.skipped_clips:
                    print(f"warning: skipping clip {problem}", file=log)
                    skipped.append(problem)
                if not result.samples:
                    totals["episodes_without_clips"] += 1
                for sample in result.samples:
                    shards.write(sample)
                num = len(result.samples)
                totals["clips"] += num
                for group, name in (("per_task", result.task), ("per_embodiment", result.embodiment),
                                    ("per_pair", f"{result.task}/{result.embodiment}")):
                    if num:
                        counts[group][name] = counts[group].get(name, 0) + num
                for name in result.missing:
                    missing[name] = missing.get(name, 0) + num
                for name in result.derived:
                    derived[name] = derived.get(name, 0) + num
                for kind, num_kind in result.embodiment_images.items():
                    embodiment_images[kind] += num_kind
        finally:
            if pool is not None:
                pool.terminate()
    manifest = {
        "source": opts.source,
        "counts": {**totals, "shards": len(shards.names), "skipped_clips": len(skipped), **counts},
        "shards": shards.names,
        "fps": opts.fps,
        "frames_per_clip": opts.frames,
        "hands": list(HANDS),
        "missing": missing,
        "derived": derived,
        "embodiment_images": embodiment_images,
        "bad_episodes": bad,
        "skipped_clips": skipped,
        "args": {**dataclasses.asdict(opts), "input": input_dir, "shard_size_mb": shard_size_mb,
                 "pattern": pattern, "limit": limit},
    }
    write_manifest(out, manifest)
    return manifest


def summary(manifest: dict, out: str) -> str:
    c = manifest["counts"]
    lines = [f"ingest {manifest['source']}: wrote {c['clips']} clips from {c['episodes_ok']} of {c['episodes']} "
             f"episodes in {c['shards']} shards to {out} ({c['episodes_bad']} bad episodes skipped, "
             f"{c['skipped_clips']} clips skipped, {c['episodes_without_clips']} episodes too short for a clip)",
             f"  dropped {c['dropped_frames']} resampled frames ({c['dropped_source_frames']} source frames) "
             f"in tails shorter than a {manifest['frames_per_clip']}-frame clip at {manifest['fps']:g} fps"]
    what = {"objects": "empty [F, 0, 9]", "mask": "all ones", "intrinsics": "null", "prompt": "task name used",
            "embodiment": "'unknown'"}
    if manifest["missing"]:
        lines.append("  missing from the source: " + ", ".join(
            f"{name} ({what.get(name, 'absent')}, {num} clips)" for name, num in sorted(manifest["missing"].items())))
    if manifest["derived"]:
        lines.append("  derived: " + ", ".join(f"{name} ({num} clips)" for name, num in sorted(
            manifest["derived"].items())) + "; see meta.json 'derived' for how")
    images = manifest["embodiment_images"]
    if images["first_frame"]:
        lines.append(f"  embodiment image: the clip's first frame, the agent not located, in {images['first_frame']} "
                     f"clips (an agent crop in {images['agent_crop']})")
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m data.ingest", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="source", required=True)
    for source, text in (("ph2d", "PH2D: <task-dir>/processed_episode_<n>.hdf5"),
                         ("egodex", "EgoDex: <task>/<k>.hdf5 next to <k>.mp4")):
        p = sub.add_parser(source, help=text, description=text)
        p.add_argument("--input", required=True, help="directory to search for episodes")
        p.add_argument("--out", required=True, help="output directory for shard-%%06d.tar and manifest.json")
        p.add_argument("--frames", type=int, default=81, help="frames per clip (default 81)")
        p.add_argument("--stride", type=int, default=2, help="keep every stride-th 30 Hz frame (default 2: 15 fps)")
        p.add_argument("--height", type=int, default=None,
                       help="downscale frames to this height, width by aspect, both even (default: "
                            + ("native" if source == "ph2d" else f"{EGODEX_DEFAULT_HEIGHT}") + "; never upscales)")
        p.add_argument("--image-size", type=int, default=224, help="side of the square embodiment image (default 224)")
        p.add_argument("--shard-size-mb", type=float, default=1024.0, help="target shard size in MiB (default 1024)")
        p.add_argument("--grip-open-m", type=float, default=GRIP_OPEN_M,
                       help=f"thumb-index distance read as fully open, grip 0 (default {GRIP_OPEN_M})")
        p.add_argument("--grip-closed-m", type=float, default=GRIP_CLOSED_M,
                       help=f"thumb-index distance read as closed, grip 1 (default {GRIP_CLOSED_M})")
        p.add_argument("--pattern", default=None, help="glob under --input (default "
                       + ("'**/processed_episode_*.hdf5'" if source == "ph2d" else "'**/*.hdf5'") + ")")
        p.add_argument("--limit", type=int, default=None, help="ingest only the first N episodes (sorted)")
        p.add_argument("--workers", type=int, default=1,
                       help="episode-parallel processes (the output does not depend on it)")
        p.add_argument("--overwrite", action="store_true", help="replace shards and manifest already in --out")
        if source == "ph2d":
            p.add_argument("--camera", choices=("left", "right"), default="left", help="which eye (default left)")
            p.add_argument("--vector", choices=("action", "observation.state"), default="action",
                           help="128-d vector for the motion (default action: for human episodes the state is the "
                                "action shifted by one frame, for robots it holds joint positions, not wrist poses)")
        else:
            p.add_argument("--mask", choices=("project", "ones"), default="project",
                           help="agent mask: projected joint hull (default) or all ones")
            p.add_argument("--mask-margin-m", type=float, default=MASK_MARGIN_M,
                           help=f"dilation of the joint hull in metres at the hand's depth (default {MASK_MARGIN_M})")
            p.add_argument("--mask-forearm", action="store_true", help="include the forearm joint in the hull")
            p.add_argument("--camera-convention", choices=("auto", "opencv", "arkit"), default="auto",
                           help="axes of transforms/camera: auto (hands must be in front), opencv (z forward, "
                                "y down) or arkit (z back, y up)")
            p.add_argument("--length-tolerance", type=int, default=0,
                           help="allowed difference between video and transform frame counts (default 0)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)

    def usage(message: str) -> int:
        print(f"{parser.prog} {args.source}: error: {message}", file=sys.stderr)
        return 2

    if not os.path.isdir(args.input):
        return usage(f"input directory {args.input!r} does not exist")
    if args.frames < 1 or args.stride < 1 or args.image_size < 1 or args.shard_size_mb <= 0:
        return usage("--frames, --stride, --image-size and --shard-size-mb must be positive")
    if args.height is not None and (args.height < 2 or args.height % 2):
        return usage(f"--height must be even and at least 2, got {args.height}")
    if not args.grip_open_m > args.grip_closed_m >= 0:
        return usage("need --grip-open-m > --grip-closed-m >= 0")
    if args.workers < 1:
        return usage("--workers must be at least 1")
    find = INGEST[args.source][0]
    if not find(args.input, args.pattern):
        return usage(f"no episodes under {args.input!r} match {args.pattern or 'the default pattern'}")
    old = sorted(glob.glob(os.path.join(glob.escape(args.out), "shard-*.tar")))
    old_manifest = os.path.join(args.out, "manifest.json")
    if old or os.path.exists(old_manifest):
        if not args.overwrite:
            return usage(f"{args.out!r} already holds shards or a manifest (pass --overwrite to replace them)")
        for path in old + ([old_manifest] if os.path.exists(old_manifest) else []):
            os.remove(path)
    extra = ({"camera": args.camera, "vector": args.vector} if args.source == "ph2d" else
             {"mask": args.mask, "mask_margin_m": args.mask_margin_m, "mask_forearm": args.mask_forearm,
              "camera_convention": args.camera_convention, "length_tolerance": args.length_tolerance})
    opts = Options(source=args.source, frames=args.frames, stride=args.stride, height=args.height,
                   image_size=args.image_size, grip_open_m=args.grip_open_m, grip_closed_m=args.grip_closed_m, **extra)
    manifest = ingest(opts=opts, input_dir=args.input, out=args.out, shard_size_mb=args.shard_size_mb,
                      pattern=args.pattern, limit=args.limit, workers=args.workers)
    print(summary(manifest, args.out), file=sys.stderr)
    return 0 if manifest["counts"]["clips"] else 1


if __name__ == "__main__":
    sys.exit(main())
