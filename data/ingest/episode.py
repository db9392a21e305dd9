"""What the sources share: options, an episode's result, clip planning, frames, grip, one clip -> one sample.

Each source module (ph2d.py, egodex.py) reads an episode, plans its clips with `plan_clips`, and
turns each clip into an encoded sample with `clip_sample`; `Options` and `EpisodeResult` are what
travels to and from the worker processes (data/ingest/run.py).
"""

from __future__ import annotations

import glob
import os
import re
from dataclasses import dataclass, field

import cv2
import h5py
import numpy as np

from data.embodiment_image import SOURCES, Catalogue, catalogue_note, load_catalogue
from data.embodiment_image import letterbox, square_crop  # noqa: F401 - the sources import them from here
from data.provenance import stamp
from data.schema import encode_image, encode_sample

SOURCE_FPS = 30.0  # both PH2D and EgoDex are captured at 30 Hz
HANDS = ("left", "right")  # the fixed hand order of motion[:, h]

# Grip from the thumb-index fingertip distance d (metres), 1 = closed as in data/synthetic/world.py:
#   grip = clip((GRIP_OPEN_M - d) / (GRIP_OPEN_M - GRIP_CLOSED_M), 0, 1)
# GRIP_CLOSED_M: the tip joints of a pinch sit about 1-2 cm apart (the joints are inside the
# finger pads, so touching skin does not mean d = 0). GRIP_OPEN_M: a relaxed open hand spreads
# thumb and index tips about 10 cm. Linear in between. A wide grasp (a cup held with the whole
# hand) reads as half open: the thumb-index distance cannot see it.
GRIP_OPEN_M = 0.10
GRIP_CLOSED_M = 0.02

MASK_MARGIN_M = 0.02  # EgoDex: joint hull dilation at the hand's depth: finger/palm thickness + tracking error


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
    catalogue: str | None = None  # embodiment image catalogue (data/embodiment_image.py); None: none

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
    embodiment_images: dict = field(default_factory=lambda: dict.fromkeys(SOURCES, 0))  # clips per image source
    problem: str | None = None


# --- reading episodes -----------------------------------------------------------------------------


def find_files(root: str, pattern: str) -> list[str]:
    """Files under root matching the glob pattern, relative to root, in natural order (episode_2 before episode_10)."""
    paths = glob.glob(os.path.join(glob.escape(root), pattern), recursive=True)
    return sorted((os.path.relpath(p, root) for p in paths if os.path.isfile(p)), key=_natural_key)


def _natural_key(path: str):
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path)]


def open_hdf5(path: str) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise EpisodeError(f"unreadable HDF5 ({exc})") from None


def attr_text(value) -> str | None:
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


def attr_flag(value) -> bool | None:
    """An HDF5 boolean attribute (numpy bool, int or the strings 'True'/'False') -> bool, or None."""
    text = attr_text(value)
    if text is None:
        return None
    if text.lower() in ("true", "1", "yes"):
        return True
    if text.lower() in ("false", "0", "no"):
        return False
    return None


# --- clips ----------------------------------------------------------------------------------------


def plan_clips(num_source_frames: int, *, stride: int, frames: int) -> tuple[np.ndarray, int, int]:
    """Resampled source indices [M], the number of whole clips, and the resampled frames dropped."""
    indices = np.arange(0, num_source_frames, stride)
    num_clips = len(indices) // frames
    return indices, num_clips, len(indices) - num_clips * frames


def new_result(rel: str, opts: Options, num_source_frames: int, plan: tuple[np.ndarray, int, int], *, task: str,
               embodiment: str, missing: list[str], derived: list[str]) -> EpisodeResult:
    """An episode's result before its clips: what it is and what the clip plan (`plan_clips`) drops."""
    indices, num_clips, dropped = plan
    last = int(indices[num_clips * opts.frames - 1]) + 1 if num_clips else 0
    return EpisodeResult(file=rel, task=task, embodiment=embodiment, num_source_frames=num_source_frames,
                         dropped_frames=dropped, dropped_source_frames=num_source_frames - last, missing=missing,
                         derived=derived)


def grip_from_distance(distance_m: np.ndarray, *, open_m: float = GRIP_OPEN_M,
                       closed_m: float = GRIP_CLOSED_M) -> np.ndarray:
    """Thumb-index fingertip distance (metres) -> grip in [0, 1], 1 = closed (see GRIP_OPEN_M)."""
    if not open_m > closed_m:
        raise ValueError(f"the open distance ({open_m} m) must exceed the closed one ({closed_m} m)")
    return np.clip((open_m - np.asarray(distance_m, np.float64)) / (open_m - closed_m), 0.0, 1.0)


def grip_note(opts: Options, where: str) -> dict:
    return {
        "grip": f"thumb-index fingertip distance d in metres ({where}): "
                f"grip = clip(({opts.grip_open_m} - d) / ({opts.grip_open_m} - {opts.grip_closed_m}), 0, 1); "
                "1 = closed, 0 = open",
        "grip_open_m": opts.grip_open_m,
        "grip_closed_m": opts.grip_closed_m,
    }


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


def episode_id(source: str, rel: str) -> str:
    """'<source>/<path of the episode file under the input directory, without extension>'."""
    return f"{source}/{os.path.splitext(rel)[0].replace(os.sep, '/')}"


def hand_motion(positions: dict, rotations_6d: dict, grips: dict) -> np.ndarray:
    """Per-hand [N, 3], [N, 6], [N] -> [N, hands, 10] in HANDS order."""
    return np.stack([np.concatenate([positions[h], rotations_6d[h], grips[h][:, None]], -1) for h in HANDS], 1)


_CATALOGUES: dict[str, Catalogue] = {}  # per process: a worker reads the catalogue once


def catalogue_of(opts: Options) -> Catalogue | None:
    if opts.catalogue is None:
        return None
    if opts.catalogue not in _CATALOGUES:
        _CATALOGUES[opts.catalogue] = load_catalogue(opts.catalogue)
    return _CATALOGUES[opts.catalogue]


def clip_sample(*, opts: Options, episode: str, clip_index: int, frame_indices: np.ndarray, video, mask,
                motion, embodiment_image, image_source: str, meta_extra: dict, result: EpisodeResult) -> bool:
    """Encode one clip into result.samples (True), or note why it was skipped (False).

    `embodiment_image` is the source's own (an agent crop or the first frame, `image_source` says which);
    a catalogued embodiment gets the catalogue's image instead (data/embodiment_image.py)."""
    start = int(frame_indices[0])
    key = f"{episode}/{start:06d}"
    if not np.isfinite(motion).all():
        bad = sorted({HANDS[h] for h in np.nonzero(~np.isfinite(motion).all(axis=(0, 2)))[0]})
        result.skipped_clips.append(f"{key}: non-finite motion ({', '.join(bad)} hand)")
        return False
    catalogue = catalogue_of(opts)
    entry = catalogue.choose(meta_extra["embodiment"], key) if catalogue is not None else None
    if entry is not None:
        embodiment_image, image_source = catalogue.image(entry, opts.image_size), "catalogue"
        meta_extra = {**meta_extra, "derived": {**meta_extra.get("derived", {}),
                                                "embodiment_image": catalogue_note(catalogue, entry)}}
    meta = {
        "fps": opts.fps,
        "source": opts.source,
        "episode": episode,
        "frame_indices": [int(i) for i in frame_indices],
        "clip_index": clip_index,
        "clip_start": start,
        "source_fps": SOURCE_FPS,
        "hands": list(HANDS),
        "embodiment_image_source": image_source,
        **meta_extra,
    }
    mask = np.asarray(mask, bool)
    meta = stamp(meta, "data.ingest", source=opts.source, mask_source="all_ones" if mask.all() else "joint_hull",
                 mask=mask, objects_source="none", image_png=encode_image(embodiment_image))
    result.samples.append(encode_sample(
        key=key, video=np.stack(video), mask=mask, motion=motion.astype(np.float32),
        objects=np.zeros((len(frame_indices), 0, 9), np.float32), embodiment_image=embodiment_image, meta=meta))
    result.embodiment_images[image_source] += 1
    return True
