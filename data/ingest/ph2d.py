"""PH2D episodes (`<task-dir>/processed_episode_<n>.hdf5`) -> samples.

A file holds JPEG frames per eye and 128-d action / observation.state vectors: wrist poses as stored
(position + 6-D rotation, first two rows; in PH2D's head frame) and 6 keypoints per hand. No
intrinsics, no agent mask (written as all ones, VACE's "no mask means all ones"), no objects.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import cv2
import h5py
import numpy as np

from data.ingest.episode import (HANDS, EpisodeError, EpisodeResult, Options, attr_flag, attr_text, clip_sample,
                                 episode_id, find_files, fit_frame, grip_from_distance, grip_note, hand_motion,
                                 letterbox, new_result, open_hdf5, output_size, plan_clips)

# PH2D's 128-d action / observation.state layout (REFERENCES.md, "PH2D").
PH2D_WRIST = {"left": slice(80, 89), "right": slice(30, 39)}  # position 3 + 6-D rotation (rows)
PH2D_KEYPOINTS = {"left": slice(10, 28), "right": slice(40, 58)}  # 6 points x 3, wrist-relative
PH2D_THUMB_TIP, PH2D_INDEX_TIP = 1, 2  # keypoint rows (0 wrist, 1 thumb, 2 index, 3 middle, 4 ring, 5 little)
PH2D_VECTOR_DIM = 128


@dataclass
class _Labels:
    """What a PH2D file says about its episode, what it lacks, and how the rest is derived."""

    task: str
    prompt: str
    embodiment: str
    sim: bool | None
    missing: list[str]
    derived: dict


def find_ph2d(root: str, pattern: str | None = None) -> list[str]:
    return find_files(root, pattern or "**/processed_episode_*.hdf5")


def ph2d_embodiment(root: str, rel: str) -> str | None:
    """The episode's `embodiment` attribute ('unknown' without one), None for a file that does not open."""
    try:
        with h5py.File(os.path.join(root, rel), "r") as f:
            return attr_text(f.attrs.get("embodiment")) or "unknown"
    except OSError:
        return None  # a bad episode: skipped and counted by the run


def ph2d_clip_size(path: str, *, camera: str, height: int | None) -> tuple[int, int]:
    """(height, width) of the clips an episode gives: its first frame's size after --height (one JPEG decoded)."""
    key = f"observation.image.{camera}"
    with open_hdf5(path) as f:
        if key not in f or not len(f[key]):
            raise EpisodeError(f"missing dataset {key!r} (has {sorted(f.keys())})")
        frame = cv2.imdecode(np.asarray(f[key][0]), cv2.IMREAD_COLOR)
    if frame is None:
        raise EpisodeError(f"undecodable JPEG at frame 0 of {key}")
    return output_size(*frame.shape[:2], height)


def ingest_ph2d_episode(root: str, rel: str, opts: Options) -> EpisodeResult:
    """One PH2D HDF5 -> samples. Raises EpisodeError for a bad episode."""
    path = os.path.join(root, rel)
    with open_hdf5(path) as f:
        vector, images = _read_arrays(f, opts)
        labels = _labels(f, path, opts)
        motion, no_keypoints = _motion(vector, opts)
        num = vector.shape[0]
        plan = plan_clips(num, stride=opts.stride, frames=opts.frames)
        indices, num_clips, _ = plan
        derived = ["grip"] + (["prompt"] if "prompt" in labels.missing else [])
        result = new_result(rel, opts, num, plan, task=labels.task, embodiment=labels.embodiment,
                            missing=labels.missing, derived=derived)
        episode, decode = episode_id("ph2d", rel), _Decoder(_image_key(opts), opts.height)
        for clip in range(num_clips):
            frame_indices = indices[clip * opts.frames:(clip + 1) * opts.frames]
            rows = images[int(frame_indices[0]):int(frame_indices[-1]) + 1:opts.stride]
            video = [decode(row, int(index)) for index, row in zip(frame_indices, rows)]
            if clip == 0:
                labels.derived["video"] += decode.note
            _add_clip(result, opts, labels, episode, clip, frame_indices, video, motion, no_keypoints, decode.size)
    return result


def _image_key(opts: Options) -> str:
    return f"observation.image.{opts.camera}"


def _read_arrays(f: h5py.File, opts: Options) -> tuple[np.ndarray, h5py.Dataset]:
    """The motion vectors [N, 128] (float64) and the JPEG rows [N, max_len] (read clip by clip), checked."""
    image_key = _image_key(opts)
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
    lengths = {image_key: images.shape[0], opts.vector: vector.shape[0]}
    for other in ("action", "observation.state"):
        if other in f and other != opts.vector:
            lengths[other] = f[other].shape[0]
    if len(set(lengths.values())) > 1:
        raise EpisodeError("length mismatch: " + ", ".join(f"{k} has {v}" for k, v in lengths.items()))
    return vector, images


def _labels(f: h5py.File, path: str, opts: Options) -> _Labels:
    task = os.path.basename(os.path.dirname(os.path.abspath(path)))
    prompt = attr_text(f.attrs.get("description"))
    embodiment = attr_text(f.attrs.get("embodiment"))
    missing = ["objects", "mask", "intrinsics"]
    derived = {
        "motion_frame": f"as stored in {opts.vector} (PH2D's head frame): left wrist [80:89], "
                        "right wrist [30:39], position + 6-D rotation (first two rows)",
        **grip_note(opts, "PH2D keypoint rows 1 and 2, wrist-relative; keypoints all zero -> 0"),
        "mask": "all ones: the source has no agent mask (VACE: no mask means all ones)",
        "objects": "none: the source has no object poses (empty [F, 0, 9])",
        "embodiment_image": "first frame of the clip, letterboxed (the agent is not located: no intrinsics)",
        "video": f"{_image_key(opts)} (JPEG, RGB after decode)",
    }
    if prompt is None:
        prompt = task.replace("_", " ")
        missing.append("prompt")
        derived["prompt"] = "the task directory name (no description attribute)"
    if embodiment is None:
        embodiment = "unknown"
        missing.append("embodiment")
    return _Labels(task, prompt, embodiment, attr_flag(f.attrs.get("sim")), missing, derived)


def _motion(vector: np.ndarray, opts: Options) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Motion [N, hands, 10] from the vectors, and per hand the frames without fingertip keypoints (grip 0 there)."""
    num = vector.shape[0]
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
    return hand_motion(positions, rotations, grips), no_keypoints


class _Decoder:
    """JPEG row -> RGB frame at the output size, which the episode's first frame fixes (all must share its size)."""

    def __init__(self, image_key: str, height: int | None):
        self.image_key, self.height = image_key, height
        self.native: tuple[int, int] | None = None
        self.size: tuple[int, int] | None = None

    def __call__(self, row: np.ndarray, index: int) -> np.ndarray:
        # human-policy encodes RGB arrays with cv2.imencode, so cv2.imdecode gives RGB back.
        frame = cv2.imdecode(np.asarray(row), cv2.IMREAD_COLOR)
        if frame is None:
            raise EpisodeError(f"undecodable JPEG at frame {index} of {self.image_key}")
        if self.native is None:
            self.native = frame.shape[:2]
            self.size = output_size(*self.native, self.height)
        elif frame.shape[:2] != self.native:
            raise EpisodeError(f"frame {index} of {self.image_key} is {frame.shape[1]}x{frame.shape[0]}, "
                               f"earlier frames {self.native[1]}x{self.native[0]}")
        return fit_frame(frame, self.size)

    @property
    def note(self) -> str:
        """What the frames went through, for derived['video']."""
        return f", {self.native[1]}x{self.native[0]} -> {self.size[1]}x{self.size[0]}"


def _add_clip(result: EpisodeResult, opts: Options, labels: _Labels, episode: str, clip: int,
              frame_indices: np.ndarray, video: list[np.ndarray], motion: np.ndarray,
              no_keypoints: dict[str, np.ndarray], size: tuple[int, int]) -> None:
    clip_derived = dict(labels.derived)
    for hand in HANDS:
        if no_keypoints[hand][frame_indices].any():
            clip_derived[f"{hand}_frames_without_keypoints"] = int(no_keypoints[hand][frame_indices].sum())
    clip_sample(
        opts=opts, episode=episode, clip_index=clip, frame_indices=frame_indices, video=video,
        mask=np.ones((len(video), *size), bool), motion=motion[frame_indices],
        embodiment_image=letterbox(video[0], opts.image_size), image_source="first_frame",
        meta_extra={"prompt": labels.prompt, "task": labels.task, "embodiment": labels.embodiment, "intrinsics": None,
                    "source_file": result.file, "sim": labels.sim, "missing": labels.missing,
                    "derived": clip_derived},
        result=result)
