"""Registration: trimmed ICP between consecutive object clouds, chained into an SE(3) trajectory.

ICP on scipy k-d trees with the trimming of trimmed / fractional ICP (Chetverikov et al. 2002,
Phillips et al. 2007): each iteration keeps only the closest correspondences, at least
`trim_fraction` of them and more while they fit as well (`trimmed`), so points without a counterpart
(newly visible faces, occlusion, depth outliers) do not pull the estimate. `trim_fraction=1` with
`overlap_lambda=None` is plain ICP.

The rigid update is Kabsch/SVD on the kept pairs (point-to-point), or optionally the linearised
point-to-plane step, which is more precise on smooth, fully overlapping surfaces but slid by
centimetres under the heavy occlusion of the synthetic test sequence. Geometry only: a cylinder's
spin or a face sliding over a larger coplanar face are not observable, and such a fit looks good
(low RMS); the quality flag cannot see it.

Trajectory convention (`register_sequence`): camera frame of the source (OpenCV axes, metres).
The first usable frame defines the object frame: its origin is the centroid of that frame's cloud
and its axes are the camera axes (rotation identity). Frame t's pose is the rigid motion M_t that
maps that cloud onto cloud t applied to the frame: R_t = rot(M_t), p_t = M_t(origin). The stored
rotation is 6-D (data/rotation.py: first two rows).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from data.rotation import matrix_to_rotation_6d


@dataclass(frozen=True)
class IcpOptions:
    trim_fraction: float = 0.5  # the least fraction of correspondences kept
    overlap_lambda: float | None = 2.0  # None: keep exactly trim_fraction
    max_iterations: int = 100
    tolerance: float = 1e-5  # metres moved by a unit sphere's points in one update
    inlier_distance_m: float = 0.005
    point_to_plane: bool = False

    def __post_init__(self):
        if not 0 < self.trim_fraction <= 1:
            raise ValueError(f"trim_fraction must be in (0, 1], got {self.trim_fraction}")


@dataclass
class IcpResult:
    transform: np.ndarray  # [4, 4] mapping source onto target
    rms_m: float  # RMS of the minimised distance over the kept correspondences after the last update
    inlier_fraction: float  # source points whose match is within inlier_distance_m after alignment
    iterations: int
    converged: bool  # the update fell below tolerance before max_iterations


def kabsch(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The rigid [4, 4] T minimising sum ||R source_i + t - target_i||^2 (SVD, reflection-corrected)."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    u, _, vt = np.linalg.svd((source - mu_s).T @ (target - mu_t))
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rotation = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, mu_t - rotation @ mu_s
    return out


def apply(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


def rotation_angle(rotation: np.ndarray) -> float:
    """Angle (radians) of a rotation matrix."""
    return float(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0)))


def _distance(a: np.ndarray, b: np.ndarray) -> float:
    """Rotation angle plus translation distance between two rigid transforms."""
    return rotation_angle(a[:3, :3].T @ b[:3, :3]) + float(np.linalg.norm(a[:3, 3] - b[:3, 3]))


def normals(points: np.ndarray, *, k: int = 16) -> np.ndarray:
    """Unit normals [N, 3] by PCA of each point's k nearest neighbours (sign arbitrary)."""
    _, index = cKDTree(points).query(points, k=min(k, len(points)))
    local = points[index] - points[index].mean(1, keepdims=True)
    _, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))
    return vectors[:, :, 0]  # the eigenvector of the smallest eigenvalue


class Target:
    """A target cloud [M, 3] indexed once for every registration onto it: the k-d tree (and normals)."""

    def __init__(self, points: np.ndarray, options: IcpOptions):
        self.points = points
        self.tree = cKDTree(points)
        self.normals = normals(points) if options.point_to_plane else None


def trimmed(distance: np.ndarray, *, min_fraction: float, overlap_lambda: float | None) -> np.ndarray:
    """Indices of the correspondences to keep: the closest `min_fraction` of them, or, with
    `overlap_lambda`, the closest fraction f >= min_fraction minimising rms(f) / f^lambda (the
    overlap estimate of fractional ICP: more points are kept while they fit as well)."""
    num = len(distance)
    low = min(num, max(6, int(np.ceil(min_fraction * num))))
    order = np.argsort(distance)
    if overlap_lambda is None or low == num:
        return order[:low]
    counts = np.arange(low, num + 1)
    mean_sq = np.cumsum(distance[order] ** 2)[low - 1:] / counts
    score = np.sqrt(mean_sq) / (counts / num) ** overlap_lambda
    return order[: counts[int(np.argmin(score))]]


def _plane_step(moved: np.ndarray, target: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """The rigid update minimising sum ((R p + t - q) . n)^2, linearised in the rotation (Low 2004)."""
    a = np.concatenate([np.cross(moved, normal), normal], 1)
    b = -np.sum((moved - target) * normal, 1)
    x, *_ = np.linalg.lstsq(a, b, rcond=None)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = Rotation.from_rotvec(x[:3]).as_matrix(), x[3:]
    return out


def icp(source: np.ndarray, target: np.ndarray | Target, *, init: np.ndarray | None = None,
        options: IcpOptions = IcpOptions()) -> IcpResult:
    """Align `source` onto `target`; returns the transform and its fit statistics.

    Each iteration matches every moved source point [N, 3] to its nearest target point, keeps the closest pairs
    (`trimmed`) and solves for the rigid update. It stops when an
    update moves no point of a 1 m sphere by more than `tolerance` metres (rotation angle +
    translation) or the estimate comes back to one of the last eight (the kept set alternating
    between a few choices), or after max_iterations (then `converged` is False).
    """
    index = target if isinstance(target, Target) else Target(target, options)
    goal = index.points
    transform = np.eye(4) if init is None else np.array(init, dtype=np.float64)
    converged, iterations, rms = False, 0, float("inf")
    history: list[np.ndarray] = []  # the last few estimates, to notice a cycle
    for iterations in range(1, options.max_iterations + 1):
        moved = apply(transform, source)
        distance, match = index.tree.query(moved)
        kept = trimmed(distance, min_fraction=options.trim_fraction, overlap_lambda=options.overlap_lambda)
        p, q = moved[kept], goal[match[kept]]
        if options.point_to_plane:
            n = index.normals[match[kept]]
            update = _plane_step(p, q, n)
            rms = float(np.sqrt(np.mean(np.sum((apply(update, p) - q) * n, 1) ** 2)))
        else:
            update = kabsch(p, q)
            rms = float(np.sqrt(np.mean(np.sum((apply(update, p) - q) ** 2, 1))))
        transform = update @ transform
        if rotation_angle(update[:3, :3]) + np.linalg.norm(update[:3, 3]) < options.tolerance or any(
                _distance(transform, seen) < options.tolerance for seen in history):
            converged = True  # a fixed point, or a cycle: trimming can alternate between a few kept sets
            break
        history = [*history[-7:], transform]
    distance, _ = index.tree.query(apply(transform, source))
    return IcpResult(transform=transform, rms_m=rms,
                     inlier_fraction=float(np.mean(distance < options.inlier_distance_m)),
                     iterations=iterations, converged=converged)


def register_pair(source: np.ndarray, target: np.ndarray | Target, *, guesses: list[np.ndarray],
                  options: IcpOptions = IcpOptions()) -> IcpResult:
    """ICP from each initial guess and from the centroid shift; the result that explains the most
    points (inlier fraction), ties broken by the lower RMS. Not converging ranks last."""
    index = target if isinstance(target, Target) else Target(target, options)
    shift = np.eye(4)
    shift[:3, 3] = index.points.mean(0) - source.mean(0)
    results = [icp(source, index, init=g, options=options) for g in [*guesses, shift]]
    return min(results, key=lambda r: (not r.converged, -round(r.inlier_fraction, 3), r.rms_m))


@dataclass
class Trajectory:
    rotations: np.ndarray  # [F, 3, 3] object-to-camera rotation per frame
    positions: np.ndarray  # [F, 3] object origin in the camera frame, metres
    rms_m: np.ndarray  # [F] RMS of the registration that placed frame t (0 for the first frame, nan if none)
    inlier_fraction: np.ndarray  # [F] of that registration (1 for the first frame, 0 if none)
    converged: np.ndarray  # [F] bool
    num_points: np.ndarray  # [F] points in frame t's cloud
    good: np.ndarray  # [F] bool: frame passed the quality thresholds
    reasons: list[str] = field(default_factory=list)  # one line per bad frame

    def objects(self) -> np.ndarray:
        """float32 [F, 1, 9]: position 3 + 6-D rotation, the layout of objects.npy."""
        return np.concatenate([self.positions, matrix_to_rotation_6d(self.rotations)], -1)[:, None].astype(np.float32)


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """The mean point of every occupied voxel of side voxel_m."""
    cells = np.floor(points / voxel_m).astype(np.int64)
    _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.reshape(-1), points)
    return sums / counts[:, None]


def register_sequence(clouds: list[np.ndarray], *, options: IcpOptions = IcpOptions(), min_points: int = 50,
                      max_rms_m: float = 0.01, min_inlier_fraction: float = 0.5, model_overlap: float = 0.7,
                      voxel_m: float = 0.002) -> Trajectory:
    """Chain registrations of consecutive clouds into a trajectory (see the module docstring).

    Frame t is registered onto the last registered frame (initial guesses: constant velocity,
    identity, centroid shift) and the chained estimate is then refined by registering cloud t onto
    the object model, the union of the good frames' clouds brought into the first frame's
    coordinates (voxel-averaged at voxel_m): this removes the drift of chaining, and parts hidden in
    one frame (occlusion) are still in the model. The refinement is used when it converges and
    explains at least `model_overlap` of cloud t, else the chained estimate stands. A frame whose
    cloud has fewer than min_points points is not registered: it keeps the last pose and is marked
    bad. Every registered frame is judged by its fit: converged, RMS <= max_rms_m and inlier
    fraction >= min_inlier_fraction; only good frames join the model.
    """
    num = len(clouds)
    motion = np.tile(np.eye(4), (num, 1, 1))  # cloud of the first usable frame -> cloud t
    rms, inliers = np.full(num, np.nan), np.zeros(num)
    converged, good = np.zeros(num, bool), np.zeros(num, bool)
    counts = np.array([len(c) for c in clouds])
    reasons: list[str] = []
    start = next((t for t in range(num) if counts[t] >= min_points), None)
    if start is None:
        reasons.append(f"no frame has {min_points} object points (most: {int(counts.max(initial=0))})")
        return Trajectory(np.tile(np.eye(3), (num, 1, 1)), np.zeros((num, 3)), rms, inliers, converged, counts, good,
                          reasons)
    for t in range(start):
        reasons.append(f"frame {t}: {counts[t]} object points < {min_points}, before the first usable frame {start}")
    rms[start], inliers[start], converged[start], good[start] = 0.0, 1.0, True, True
    model_points = voxel_downsample(clouds[start], voxel_m)
    model = Target(model_points, options)
    last = start
    velocity = np.eye(4)  # relative motion per frame at the last registered frame
    for t in range(start + 1, num):
        motion[t] = motion[last]
        if counts[t] < min_points:
            reasons.append(f"frame {t}: {counts[t]} object points < {min_points}")
            continue
        gap = t - last
        result = register_pair(clouds[last], clouds[t], guesses=[np.linalg.matrix_power(velocity, gap), np.eye(4)],
                               options=options)
        motion[t] = result.transform @ motion[last]
        predicted = np.linalg.matrix_power(velocity, gap) @ motion[last]
        refined = register_pair(clouds[t], model, guesses=[np.linalg.inv(m) for m in (motion[t], predicted)],
                                options=options)
        if refined.converged and refined.inlier_fraction >= model_overlap:
            motion[t], result = np.linalg.inv(refined.transform), refined
        rms[t], inliers[t], converged[t] = result.rms_m, result.inlier_fraction, result.converged
        problems = _fit_problems(result, max_rms_m=max_rms_m, min_inlier_fraction=min_inlier_fraction)
        good[t] = not problems
        if problems:
            reasons.append(f"frame {t}: " + ", ".join(problems))
        else:
            model_points = voxel_downsample(np.concatenate([model_points, apply(np.linalg.inv(motion[t]), clouds[t])]),
                                            voxel_m)
            model = Target(model_points, options)
        velocity = _root(motion[t] @ np.linalg.inv(motion[last]), gap)
        last = t
    origin = clouds[start].mean(0)
    rotations = motion[:, :3, :3].copy()
    positions = np.einsum("fij,j->fi", rotations, origin) + motion[:, :3, 3]
    return Trajectory(rotations, positions, rms, inliers, converged, counts, good, reasons)


def _fit_problems(result: IcpResult, *, max_rms_m: float, min_inlier_fraction: float) -> list[str]:
    """Why a registration does not count as a good fit (none: it does)."""
    problems = []
    if not result.converged:
        problems.append(f"ICP did not converge in {result.iterations} iterations")
    if result.rms_m > max_rms_m:
        problems.append(f"RMS {result.rms_m * 1000:.1f} mm > {max_rms_m * 1000:.1f} mm")
    if result.inlier_fraction < min_inlier_fraction:
        problems.append(f"inlier fraction {result.inlier_fraction:.2f} < {min_inlier_fraction:.2f}")
    return problems


def _root(transform: np.ndarray, n: int) -> np.ndarray:
    """A rigid transform whose n-th power is close to `transform` (for a constant-velocity guess)."""
    if n == 1:
        return transform
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(transform[:3, :3]).as_rotvec() / n).as_matrix()
    out[:3, 3] = transform[:3, 3] / n
    return out
