"""EgoDex episodes (`<task>/<k>.hdf5` + `<k>.mp4`) -> samples.

A file holds world-frame SE(3) transforms of the camera and the hand joints, and intrinsics. Wrist
poses are moved into the camera frame (OpenCV axes, as in data/synthetic/world.py), the agent mask is
derived by projecting the hand joints (or all ones with --mask ones). No objects.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

import cv2
import numpy as np

from data.ingest.episode import (HANDS, EpisodeError, EpisodeResult, Options, attr_text, clip_sample, episode_id,
                                 find_files, fit_frame, grip_from_distance, grip_note, hand_motion, letterbox,
                                 new_result, open_hdf5, output_size, plan_clips, square_crop)
from data.rotation import matrix_to_rotation_6d

EGODEX_DEFAULT_HEIGHT = 480
EGODEX_DEFAULT_K = np.array([[736.6339, 0.0, 960.0], [0.0, 736.6339, 540.0], [0.0, 0.0, 1.0]])  # at 1920x1080
EGODEX_DEFAULT_K_SIZE = (1080, 1920)  # (height, width) the default intrinsics belong to
ARKIT_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])  # camera axes x right, y up, z back -> x right, y down, z forward
MIN_DEPTH_M = 0.05  # joints closer to the camera than this (or behind it) are not projected
_HAND_JOINT = r"(Hand|Thumb[A-Za-z]*|(Index|Middle|Ring|Little)Finger[A-Za-z]*)"


@dataclass
class _Recording:
    """What an EgoDex HDF5 holds that ingest reads."""

    poses: dict[str, np.ndarray]  # transforms/<name> [N, 4, 4] float64, world frame ("camera": world_T_camera)
    mask_joints: dict[str, list[str]]  # per hand, the joints whose hull is its mask
    K: np.ndarray | None  # camera/intrinsic [3, 3] at the video's size, None when the file has none
    confidences: dict[str, np.ndarray]  # per hand [N], where the file has them
    prompt: str | None
    prompt_source: str | None  # the attribute the prompt came from
    llm_type: str | None


def find_egodex(root: str, pattern: str | None = None) -> list[str]:
    return find_files(root, pattern or "**/*.hdf5")


def egodex_prompt(attrs) -> tuple[str | None, str | None]:
    """(prompt, the attribute it came from), following EgoDex's own loader.

    llm_type "reversible": which_llm_description "2" picks llm_description2, anything else
    llm_description; other llm_type values: llm_description; no llm_type: which_llm_description
    is honoured when llm_description2 exists. Files without llm_description: `description`.
    """
    first, second = attr_text(attrs.get("llm_description")), attr_text(attrs.get("llm_description2"))
    which, kind = attr_text(attrs.get("which_llm_description")), attr_text(attrs.get("llm_type"))
    if first is not None:
        if which == "2" and second is not None and kind in ("reversible", None):
            return second, "llm_description2"
        return first, "llm_description"
    if second is not None and which == "2":
        return second, "llm_description2"
    old = attr_text(attrs.get("description"))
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


def egodex_camera(path: str) -> tuple[tuple[int, int], np.ndarray, str]:
    """An episode's video size (height, width, from the mp4's header), the 3x3 K it stores for that size (else
    EgoDex's default scaled to it) and where K came from."""
    video = os.path.splitext(path)[0] + ".mp4"
    capture = cv2.VideoCapture(video, cv2.CAP_FFMPEG)
    try:
        native = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)), int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
    finally:
        capture.release()
    if not all(native):
        raise EpisodeError(f"cannot open video {os.path.basename(video)}")
    with open_hdf5(path) as f:
        K = np.asarray(f["camera/intrinsic"][()], np.float64) if "camera/intrinsic" in f else None
    if K is None:
        return native, _intrinsics(None, native, native, {}), "EgoDex's default intrinsics"
    return native, K, "camera/intrinsic"


def ingest_egodex_episode(root: str, rel: str, opts: Options) -> EpisodeResult:
    """One EgoDex HDF5 + mp4 -> samples. Raises EpisodeError for a bad episode."""
    path = os.path.join(root, rel)
    video_path = os.path.splitext(path)[0] + ".mp4"
    if not os.path.isfile(video_path):
        raise EpisodeError(f"missing paired video {os.path.basename(video_path)}")
    recording = _read_hdf5(path, opts)
    frames, num_video, native = _read_video(
        video_path, stride=opts.stride, size_for=lambda hw: output_size(*hw, opts.height or EGODEX_DEFAULT_HEIGHT))
    num = recording.poses["camera"].shape[0]
    if abs(num_video - num) > opts.length_tolerance:
        raise EpisodeError(f"length mismatch: video has {num_video} frames, transforms have {num}")
    num = min(num, num_video)
    size = frames[0].shape[:2]
    task = os.path.basename(os.path.dirname(os.path.abspath(path)))
    missing, derived = ["objects"], {}
    K = _intrinsics(recording.K, native, size, derived)
    plan = plan_clips(num, stride=opts.stride, frames=opts.frames)
    cam = _camera_poses(recording.poses, plan[0], opts, derived)
    motion = _motion(cam, opts, derived)
    hulls = _joint_hulls(cam, recording.mask_joints, K, opts, missing, derived)
    derived["objects"] = "none: the source has no object poses (empty [F, 0, 9])"
    prompt = _prompt(recording, task, missing, derived)
    result = new_result(rel, opts, num, plan, task=task, embodiment="human", missing=missing, derived=(
        ["grip", "motion_frame"] + (["mask"] if hulls is not None else [])
        + (["intrinsics"] if "default" in derived["intrinsics"] else []) + (["prompt"] if "prompt" in missing else [])))
    meta = {"prompt": prompt, "task": task, "embodiment": "human", "intrinsics": K.tolist(), "source_file": rel,
            "llm_type": recording.llm_type, "missing": missing}
    episode = episode_id("egodex", rel)
    for clip in range(plan[1]):
        window = slice(clip * opts.frames, (clip + 1) * opts.frames)
        _add_clip(result, opts, episode, clip, plan[0][window], frames[window], motion[window],
                  hulls.masks(window, size) if hulls is not None else None, recording.confidences,
                  dict(derived), meta, size)
    return result


def _read_hdf5(path: str, opts: Options) -> _Recording:
    with open_hdf5(path) as f:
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
        K = None
        if "camera/intrinsic" in f:
            K = np.asarray(f["camera/intrinsic"][()], np.float64)
            if K.shape != (3, 3):
                raise EpisodeError(f"camera/intrinsic has shape {list(K.shape)}, expected [3, 3]")
        confidences = {h: np.asarray(f[f"confidences/{h}Hand"][()], np.float64)
                       for h in HANDS if f"confidences/{h}Hand" in f and f[f"confidences/{h}Hand"].shape == (num,)}
        prompt, prompt_source = egodex_prompt(f.attrs)
        return _Recording(poses, mask_joints, K, confidences, prompt, prompt_source, attr_text(f.attrs.get("llm_type")))


def _intrinsics(K_source: np.ndarray | None, native: tuple[int, int], size: tuple[int, int],
                derived: dict) -> np.ndarray:
    """Intrinsics of the stored frames: the file's (or EgoDex's constant default), scaled."""
    if K_source is None:
        K_source = EGODEX_DEFAULT_K.copy()
        K_source[0] *= native[1] / EGODEX_DEFAULT_K_SIZE[1]
        K_source[1] *= native[0] / EGODEX_DEFAULT_K_SIZE[0]
        derived["intrinsics"] = "EgoDex's default (no camera/intrinsic), scaled to the video, then to the output"
    else:
        derived["intrinsics"] = "camera/intrinsic scaled to the output size"
    return np.diag([size[1] / native[1], size[0] / native[0], 1.0]) @ K_source


def _camera_poses(poses: dict[str, np.ndarray], indices: np.ndarray, opts: Options, derived: dict) -> dict:
    """camera_T_<joint> [M, 4, 4] at the resampled frames, OpenCV axes.

    EgoDex's camera pose is world_T_camera; the camera's own axis convention is checked against the
    data: the hands must be in front (z > 0).
    """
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
    return cam


def _motion(cam: dict, opts: Options, derived: dict) -> np.ndarray:
    """Motion [M, hands, 10]: camera-frame wrist position, the rows of its rotation, grip from the fingertips."""
    derived["rotation_6d"] = "first two rows of camera_T_hand's rotation"
    derived.update(grip_note(opts, "transforms/<hand>ThumbTip and <hand>IndexFingerTip"))
    positions, rotations, grips = {}, {}, {}
    for hand in HANDS:
        wrist = cam[f"{hand}Hand"]
        positions[hand], rotations[hand] = wrist[:, :3, 3], matrix_to_rotation_6d(wrist[:, :3, :3])
        distance = np.linalg.norm(cam[f"{hand}ThumbTip"][:, :3, 3] - cam[f"{hand}IndexFingerTip"][:, :3, 3], axis=-1)
        grips[hand] = grip_from_distance(distance, open_m=opts.grip_open_m, closed_m=opts.grip_closed_m)
    return hand_motion(positions, rotations, grips)


class _JointHulls:
    """--mask project: a hand's mask is the convex hull of its projected joints, dilated (`hand_mask`)."""

    def __init__(self, cam: dict, mask_joints: dict[str, list[str]], K: np.ndarray, opts: Options):
        self.joints = {h: np.stack([cam[n][:, :3, 3] for n in mask_joints[h]], 1) for h in HANDS}  # [M, J, 3]
        self.projected = {h: project(self.joints[h], K) for h in HANDS}
        self.fx, self.margin_m = K[0, 0], opts.mask_margin_m

    def masks(self, window: slice, size: tuple[int, int]) -> dict[str, np.ndarray]:
        """Per hand, uint8 [F, H, W] over the resampled frames in `window`."""
        return {h: np.stack([hand_mask(self.projected[h][0][j], self.projected[h][1][j], self.joints[h][j, :, 2],
                                       fx=self.fx, margin_m=self.margin_m, size=size)
                             for j in range(window.start, window.stop)]) for h in HANDS}


def _joint_hulls(cam: dict, mask_joints: dict[str, list[str]], K: np.ndarray, opts: Options, missing: list[str],
                 derived: dict) -> _JointHulls | None:
    """The hulls for --mask project; None (and the mask noted as missing) for --mask ones."""
    if opts.mask != "project":
        missing.append("mask")
        derived["mask"] = "all ones (--mask ones; VACE: no mask means all ones)"
        return None
    joint_counts = ", ".join(f"{h} {len(mask_joints[h])}" for h in HANDS)
    derived["mask"] = (f"per hand, convex hull of the projected joints ({joint_counts}), "
                       f"dilated by {opts.mask_margin_m} m at the hand's median depth")
    return _JointHulls(cam, mask_joints, K, opts)


def _prompt(recording: _Recording, task: str, missing: list[str], derived: dict) -> str:
    prompt, source = recording.prompt, recording.prompt_source
    if prompt is None:
        prompt = task.replace("_", " ")
        missing.append("prompt")
        source = "task directory name"
    derived["prompt"] = source
    return prompt


def _mask_and_image(video: list[np.ndarray], per_hand: dict | None, size: tuple[int, int],
                    image_size: int) -> tuple[np.ndarray, np.ndarray, str, str]:
    """The clip's agent mask and embodiment image (a crop around the first hand seen, else the first frame
    letterboxed), with how the image was made and its kind (the manifest's embodiment_images)."""
    if per_hand is None:
        return (np.ones((len(video), *size), bool), letterbox(video[0], image_size),
                "first frame of the clip, letterboxed (no hand located)", "first_frame")
    mask = np.logical_or(per_hand["left"], per_hand["right"])
    area = {h: per_hand[h].reshape(len(video), -1).sum(1) for h in HANDS}
    seen = np.nonzero(area["left"] + area["right"])[0]
    if not len(seen):
        return (mask, letterbox(video[0], image_size), "first frame of the clip, letterboxed (no hand located)",
                "first_frame")
    j = int(seen[0])
    hand = max(HANDS, key=lambda h: area[h][j])
    return (mask, square_crop(video[j], per_hand[hand][j] > 0, image_size),
            f"square crop around the {hand} hand's mask in clip frame {j}", "agent_crop")


def _add_clip(result: EpisodeResult, opts: Options, episode: str, clip: int, frame_indices: np.ndarray,
              video: list[np.ndarray], motion: np.ndarray, per_hand: dict | None, confidences: dict,
              clip_derived: dict, meta: dict, size: tuple[int, int]) -> None:
    mask, image, clip_derived["embodiment_image"], kind = _mask_and_image(video, per_hand, size, opts.image_size)
    for hand, conf in confidences.items():
        clip_derived[f"{hand}_hand_confidence_mean"] = round(float(np.mean(conf[frame_indices])), 4)
    clip_sample(opts=opts, episode=episode, clip_index=clip, frame_indices=frame_indices, video=video, mask=mask,
                motion=motion, embodiment_image=image, image_source=kind, meta_extra={**meta, "derived": clip_derived},
                result=result)
