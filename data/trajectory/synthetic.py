"""Synthetic RGB-D sequences with known rigid motion, to check lifting and registration.

A textured box moves under a known rotation and translation in front of a table and a wall, a bar
passes in front of it (partial occlusion), and the depth carries Gaussian noise. Rendering is ray
casting in numpy: every pixel's ray is intersected with the box, the bar and the background planes,
and the nearest hit wins. Pixel (u, v) (column, row index) looks along K^-1 [u, v, 1], the same
convention as the lifting in data/trajectory/lift.py.

    python -m data.trajectory.synthetic      # prints the registration errors on the default sequence

Camera frame as everywhere in the package: OpenCV axes (x right, y down, z forward), metres.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

TABLE_Y = 0.12  # the table plane y = TABLE_Y (below the camera centre)
WALL_Z = 1.2  # the back wall z = WALL_Z


@dataclass
class RgbdSequence:
    rgb: np.ndarray  # uint8 [F, H, W, 3]
    depth: np.ndarray  # float32 [F, H, W] metres (noisy)
    object_mask: np.ndarray  # bool [F, H, W]: the box is the nearest surface
    occluder_mask: np.ndarray  # bool [F, H, W]
    K: np.ndarray  # [3, 3]
    rotations: np.ndarray  # [F, 3, 3] true box-to-camera rotations
    positions: np.ndarray  # [F, 3] true box centres


def rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """[H, W, 3] ray directions with z = 1 (pixel (u, v) -> K^-1 [u, v, 1])."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)


def box_hit(directions: np.ndarray, R: np.ndarray, centre: np.ndarray, half: np.ndarray):
    """Ray parameter (= depth for z-unit rays) of the first hit on an oriented box, inf where missed,
    and the hit point in box coordinates."""
    origin = -R.T @ centre  # the camera centre in box coordinates
    d = directions @ R  # ray directions in box coordinates (R.T @ d for each ray)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - origin) / d, (half - origin) / d
    near = np.nanmax(np.minimum(t1, t2), -1)
    far = np.nanmin(np.maximum(t1, t2), -1)
    hit = (far >= near) & (near > 0)
    depth = np.where(hit, near, np.inf)
    local = origin + np.where(hit, near, 0.0)[..., None] * d
    return depth, local


def render(*, num_frames: int = 24, height: int = 144, width: int = 192, focal: float = 240.0, noise_m: float = 0.001,
           step_deg: float = 3.0, step_m: tuple[float, float, float] = (0.006, -0.002, 0.004),
           size_m: tuple[float, float, float] = (0.10, 0.07, 0.06), occluder: bool = True,
           seed: int = 0) -> RgbdSequence:
    """A box translated by step_m and turned by step_deg about a tilted axis per frame (see module doc)."""
    rng = np.random.default_rng(seed)
    K = np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])
    directions = rays(K, height, width)
    half = np.asarray(size_m) / 2
    axis = np.array([0.2, 0.2, -1.0]) / np.linalg.norm([0.2, 0.2, -1.0])
    R0 = Rotation.from_euler("xyz", [-35, 45, 0], degrees=True).as_matrix()
    p0 = np.array([-0.05, 0.0, 0.6])
    rotations = np.stack([Rotation.from_rotvec(axis * np.deg2rad(step_deg) * t).as_matrix() @ R0
                          for t in range(num_frames)])
    positions = p0 + np.arange(num_frames)[:, None] * np.asarray(step_m)
    with np.errstate(divide="ignore"):
        table = np.where(directions[..., 1] > 0, TABLE_Y / directions[..., 1], np.inf)
    background = np.minimum(table, WALL_Z)
    rgb = np.empty((num_frames, height, width, 3), np.uint8)
    depth = np.empty((num_frames, height, width), np.float32)
    object_mask = np.empty((num_frames, height, width), bool)
    occluder_mask = np.zeros((num_frames, height, width), bool)
    bar_half = np.array([0.012, 0.2, 0.01])
    for t in range(num_frames):
        box_depth, local = box_hit(directions, rotations[t], positions[t], half)
        bar_depth = np.full_like(box_depth, np.inf)
        if occluder:  # a vertical bar sweeping right to left across the box, 15 cm in front of it
            bar_centre = np.array([0.06 - 0.2 * t / max(num_frames - 1, 1), 0.0, 0.45])
            bar_depth, _ = box_hit(directions, np.eye(3), bar_centre, bar_half)
        nearest = np.minimum(np.minimum(box_depth, bar_depth), background)
        object_mask[t] = box_depth <= nearest
        occluder_mask[t] = bar_depth <= nearest
        depth[t] = nearest + rng.normal(0.0, noise_m, nearest.shape)
        checker = (np.floor(local / 0.02).astype(int).sum(-1) % 2).astype(bool)
        colour = np.where(checker[..., None], [200, 60, 40], [240, 220, 90])
        colour = np.where(object_mask[t][..., None], colour, np.where(occluder_mask[t][..., None], [60, 60, 70],
                                                                        [150, 110, 80]))
        rgb[t] = colour.astype(np.uint8)
    return RgbdSequence(rgb=rgb, depth=depth, object_mask=object_mask, occluder_mask=occluder_mask, K=K,
                        rotations=rotations, positions=positions)


def trajectory_errors(seq: RgbdSequence, rotations: np.ndarray, positions: np.ndarray) -> dict:
    """Errors of an estimated trajectory (module convention of data/trajectory/icp.py) against the truth.

    The estimate's frame 0 is the frame-0 cloud centroid with identity rotation, so it is compared
    with the true motion of that point: R_t R_0^T (c - p_0) + p_t, and rotations as R_t R_0^T.
    Returns per-frame rotation errors (degrees) of the accumulated and of the frame-to-frame motion,
    and position errors (metres).
    """
    c = positions[0]
    true_rel = seq.rotations @ seq.rotations[0].T
    true_pos = np.einsum("fij,j->fi", true_rel, c - seq.positions[0]) + seq.positions
    est_rel = rotations @ rotations[0].T

    def angle(a, b):
        return np.degrees(Rotation.from_matrix(a @ np.swapaxes(b, -1, -2)).magnitude())

    step_true = true_rel[1:] @ np.swapaxes(true_rel[:-1], -1, -2)
    step_est = est_rel[1:] @ np.swapaxes(est_rel[:-1], -1, -2)
    return {"rotation_deg": angle(est_rel, true_rel), "step_rotation_deg": angle(step_est, step_true),
            "position_m": np.linalg.norm(positions - true_pos, axis=-1)}


def main(argv: list[str] | None = None) -> None:
    from data.trajectory.icp import register_sequence
    from data.trajectory.lift import backproject

    parser = argparse.ArgumentParser(description="Registration errors on a synthetic RGB-D box sequence.")
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--noise-mm", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    seq = render(num_frames=args.frames, noise_m=args.noise_mm / 1000, seed=args.seed)
    clouds = [backproject(seq.depth[t], seq.object_mask[t], seq.K, erode_px=1, seed=t) for t in range(args.frames)]
    traj = register_sequence(clouds)
    err = trajectory_errors(seq, traj.rotations, traj.positions)
    print(f"{args.frames} frames, depth noise {args.noise_mm} mm: "
          f"rotation error max {err['rotation_deg'].max():.2f} deg "
          f"(final {err['rotation_deg'][-1]:.2f}), frame-to-frame max {err['step_rotation_deg'].max():.2f} deg, "
          f"position error max {err['position_m'].max() * 1000:.2f} mm; "
          f"good frames {int(traj.good.sum())}/{args.frames}")


if __name__ == "__main__":
    main()
