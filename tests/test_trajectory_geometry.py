"""The trajectory pipeline's geometry: lifting, trimmed ICP, the chained trajectory, metric depth, agent masks.

Registration is checked on synthetic RGB-D sequences with known rigid motion (data/trajectory/synthetic.py:
a textured box turning 3 degrees and moving 7.5 mm per frame, 1 mm depth noise, a bar sweeping across it).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from data.synthetic import world as synthetic
from data.rotation import rotation_6d_to_matrix
from data.trajectory.agent import agent_mask, coverage
from data.trajectory.depth import hand_anchors, metric_scale, temporally_align
from data.trajectory.detect import grounding_text, object_phrase
from data.trajectory.icp import IcpOptions, apply, icp, kabsch, register_sequence, rotation_angle
from data.trajectory.lift import backproject
from data.trajectory.synthetic import render, trajectory_errors

# Stated bounds (measured on this sequence: rotation 1.2 deg max, 0.9 final; position 0.7 mm max).
MAX_ROTATION_DEG = 2.0
MAX_POSITION_M = 0.003
OUTLIER_FRACTION = 0.3


def clouds_of(seq, **kw):
    return [backproject(seq.depth[t], seq.object_mask[t], seq.K, erode_px=1, seed=t, **kw)
            for t in range(len(seq.depth))]


def motion_between(seq, a: int, b: int) -> np.ndarray:
    """The true rigid motion taking the box's surface points at frame a to frame b."""
    R = seq.rotations[b] @ seq.rotations[a].T
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, seq.positions[b] - R @ seq.positions[a]
    return out


def test_backproject_inverts_the_projection():
    K = np.array([[100.0, 0, 20], [0, 110.0, 15], [0, 0, 1]])
    depth = np.full((30, 40), 0.5)
    depth[10, 12] = 0.8  # a flying pixel: dropped as a depth outlier
    mask = np.zeros((30, 40), bool)
    mask[5:20, 5:25] = True
    points = backproject(depth, mask, K, max_mad=4.0)
    assert len(points) == mask.sum() - 1 and np.allclose(points[:, 2], 0.5)
    uvw = points @ K.T
    u = uvw[:, 0] / uvw[:, 2]
    assert np.allclose(u, np.round(u)) and u.min() == pytest.approx(5)
    eroded = backproject(depth, mask, K, erode_px=2)
    assert len(eroded) < len(points)
    assert len(backproject(depth, mask, K, max_points=50, seed=3)) == 50
    assert np.array_equal(backproject(depth, mask, K, max_points=50, seed=3),
                          backproject(depth, mask, K, max_points=50, seed=3))


def test_kabsch_recovers_a_rigid_motion():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(100, 3))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix(), [0.1, -0.4, 2.0]
    assert np.allclose(kabsch(points, apply(T, points)), T)


@pytest.mark.slow
def test_textured_box_trajectory_within_bounds():
    seq = render(num_frames=24, noise_m=0.001, occluder=True, seed=0)
    assert seq.occluder_mask.any(axis=(1, 2)).sum() >= 6  # the bar really covers the box for a while
    traj = register_sequence(clouds_of(seq))
    err = trajectory_errors(seq, traj.rotations, traj.positions)
    assert traj.good.all(), traj.reasons
    assert err["rotation_deg"].max() < MAX_ROTATION_DEG and err["rotation_deg"][-1] < MAX_ROTATION_DEG
    assert err["position_m"].max() < MAX_POSITION_M
    objects = traj.objects()
    assert objects.shape == (24, 1, 9) and objects.dtype == np.float32
    assert np.allclose(rotation_6d_to_matrix(objects[:, 0, 3:].astype(np.float64)), traj.rotations, atol=1e-6)
    assert np.allclose(objects[0, 0, 3:], [1, 0, 0, 0, 1, 0])  # identity at the first frame (the convention)


def test_trimmed_icp_converges_under_outliers_where_plain_icp_does_not():
    """OUTLIER_FRACTION of each cloud replaced by a segmentation leak: background points around the box, which
    stay put while the box moves (the same pixels in both frames, with their own depth noise)."""
    seq = render(num_frames=3, noise_m=0.001, occluder=False, step_deg=6.0, step_m=(0.015, -0.005, 0.01))
    rng = np.random.default_rng(0)
    near = cv2.dilate(seq.object_mask[0].astype(np.uint8), np.ones((31, 31), np.uint8)).astype(bool)
    ring = near & ~seq.object_mask.any(0)

    def with_outliers(t):
        points = backproject(seq.depth[t], seq.object_mask[t], seq.K, seed=t)
        leak = backproject(seq.depth[t], ring, seq.K, max_mad=0, max_points=10**6)
        count = int(OUTLIER_FRACTION * len(points))
        points[rng.choice(len(points), count, replace=False)] = leak[rng.choice(len(leak), count, replace=False)]
        return points

    source, target = with_outliers(0), with_outliers(2)
    truth = motion_between(seq, 0, 2)

    def errors(result):
        wrong = result.transform @ np.linalg.inv(truth)
        centre = seq.positions[0]
        return np.degrees(rotation_angle(wrong[:3, :3])), np.linalg.norm(apply(wrong, centre[None])[0] - centre)

    trimmed = icp(source, target, options=IcpOptions())
    plain = icp(source, target, options=IcpOptions(trim_fraction=1.0, overlap_lambda=None))
    rotation, translation = errors(trimmed)
    assert trimmed.converged and rotation < 1.0 and translation < 0.002
    plain_rotation, plain_translation = errors(plain)
    assert plain_rotation > 3.0 or plain_translation > 0.01  # plain ICP settles on a wrong pose
    assert plain.rms_m > 3 * trimmed.rms_m


def test_point_to_plane_option_recovers_an_unoccluded_motion():
    seq = render(num_frames=2, noise_m=0.001, occluder=False)
    source, target = clouds_of(seq)
    result = icp(source, target, options=IcpOptions(point_to_plane=True))
    wrong = result.transform @ np.linalg.inv(motion_between(seq, 0, 1))
    assert result.converged and np.degrees(rotation_angle(wrong[:3, :3])) < 0.5
    assert np.linalg.norm(apply(wrong, seq.positions[:1])[0] - seq.positions[0]) < 0.001


def test_frames_without_enough_points_hold_the_pose_and_are_flagged():
    seq = render(num_frames=5, noise_m=0.0, occluder=False)
    clouds = clouds_of(seq)
    clouds[2] = clouds[2][:10]
    traj = register_sequence(clouds, min_points=50)
    assert list(traj.good) == [True, True, False, True, True]
    assert np.allclose(traj.positions[2], traj.positions[1]) and "frame 2: 10 object points" in traj.reasons[0]
    err = trajectory_errors(seq, traj.rotations, traj.positions)
    assert err["position_m"][[0, 1, 3, 4]].max() < 0.002  # frame 3 registered against frame 1
    empty = register_sequence([c[:5] for c in clouds], min_points=50)
    assert not empty.good.any() and "no frame has 50 object points" in empty.reasons[0]


def test_relative_depth_is_made_consistent_and_metric():
    seq = render(num_frames=6, noise_m=0.0, occluder=False)
    truth = seq.depth.astype(np.float64)
    rng = np.random.default_rng(1)
    scale, shift = rng.uniform(0.5, 2.0, 6), rng.uniform(-0.2, 0.2, 6)  # per-frame flicker of a relative model
    disparity = scale[:, None, None] * (1 / truth) + shift[:, None, None]
    static = ~cv2.dilate(seq.object_mask.astype(np.uint8).transpose(1, 2, 0), np.ones((5, 5), np.uint8)).transpose(
        2, 0, 1).astype(bool)
    aligned = temporally_align(disparity, static, shift=True, ema=0.5)
    # Anchors: surface points seen at a few pixels (wrists, here on the background planes), in motion.npy's layout.
    pixels = [(30, 100), (170, 120), (100, 130)]
    motion = np.zeros((6, len(pixels), 10))
    for i, (u, v) in enumerate(pixels):
        z = truth[:, v, u]
        motion[:, i, :3] = np.stack([(u - seq.K[0, 2]) / seq.K[0, 0] * z, (v - seq.K[1, 2]) / seq.K[1, 1] * z, z], -1)
    anchors = hand_anchors(motion, seq.K, truth.shape[1:])
    assert len(anchors) == 18
    depth = metric_scale(aligned, anchors, kind="relative", window_px=0)
    assert np.nanmax(np.abs(depth - truth) / truth) < 0.01
    off_screen = motion.copy()
    off_screen[..., 2] = -1.0  # behind the camera: no anchors, a clear failure
    with pytest.raises(Exception, match="0 hand anchors in view"):
        metric_scale(aligned, hand_anchors(off_screen, seq.K, truth.shape[1:]), kind="relative")


def test_object_phrase_from_prompts():
    assert [object_phrase(t.prompt) for t in synthetic.TASKS] == ["red box", "blue block", "green nut", "yellow can"]
    assert object_phrase("The person picks up a cup from the table and places it in the sink.") == "cup"
    assert object_phrase("pour water") == "pour water"
    assert grounding_text("hand. Robot gripper") == "hand. robot gripper."


def test_dilated_agent_mask_covers_the_synthetic_agent():
    """A tracked mask that misses the agent's silhouette by up to 2 px (eroded by 1 px, shifted by 1 px) and dilated
    by 3 px covers 100% of the true agent pixels of data/synthetic/world.py's clips (at 192x192, where the thinnest jaw
    is a few pixels wide; the default agent.dilate_px is 8 at the paper's 480x832)."""
    for index in range(6):  # every embodiment, several tasks
        clip = synthetic.render_clip(index=index * 5, seed=0, frames=5, height=192, width=192, fps=15.0, image_size=32)
        truth = clip.agent_pixels
        assert truth.any()
        tracked = np.stack([cv2.erode(f.astype(np.uint8), np.ones((3, 3), np.uint8)) for f in truth]).astype(bool)
        tracked = np.roll(tracked, 1, axis=2)
        assert coverage(agent_mask(tracked[None], dilate_px=0), truth) < 1.0
        assert coverage(agent_mask(tracked[None], dilate_px=3), truth) == 1.0
