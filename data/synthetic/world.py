"""A small synthetic benchmark of the method: tasks x embodiments, rendered with OpenCV.

Each clip shows one agent (a hand or one of two parallel grippers) doing one task on one object
(lift, push, rotate, carry). The task fixes the object and its trajectory; the embodiment fixes the
agent's look and, on purpose, part of its motion (approach height, speed profile, closing speed,
wrist tilt), so that the motion signal carries embodiment information the disentanglement loss has
to remove. Every array stored is the true value used to render.

The prompt either names the task ("named", the default: "pick up the red box") or is one of a few
task-free phrasings drawn at random ("generic": "manipulate the object on the table", ...; "agent": the same
phrasings said of the clip's agent, "a human hand handles the item on the table"). With
named prompts the task is readable from the prompt features alone, so any task encoder separates
the tasks and the task contrast has nothing to add; with generic prompts the task must be read from
the motion and object trajectories, which is what the ablations measure (python -m bench.ablations).

    python -m data.synthetic --out DIR --num-clips 48 --seed 0 [--prompts generic] [--counterparts]

writes DIR/shard-000000.tar, ... and DIR/manifest.json; the same seed gives byte-identical tars.

Counterparts (`--counterparts`): each clip also holds its render with every other embodiment's look
(`counterpart.<embodiment>.mp4` and that agent's dilated mask `counterpart.<embodiment>.mask.mp4`,
data/schema.py): the same agent and object trajectories (the source embodiment's motion style, grip
included), background, lighting, camera and clip window; only the agent's parts (shape and colour) change.
It is the ground truth of a transfer (evaluation/evaluate.py). `--embodiments` picks a subset of them.

Camera frame (OpenCV): x right, y down, z forward, metres; the table top is the plane y = TABLE_Y.
Object frame: upright when its rotation is identity (its y axis points down). Agent frame: the
origin is the grasp point between the fingertips / jaw tips, y points from the wrist to the tips
(down when the rotation is identity), the jaws close along x.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from data.rotation import matrix_to_rotation_6d

TABLE_Y = 0.25  # table top, metres below the camera centre
TABLE_BACK_Z = 1.6  # far edge of the table
MAX_CLIP_START = 4  # each episode has frames + MAX_CLIP_START frames; the clip starts at random
LIGHT = np.array([-0.4, -0.8, -0.45]) / np.linalg.norm([-0.4, -0.8, -0.45])  # towards the light


@dataclass(frozen=True)
class Task:
    name: str
    prompt: str
    colour: tuple[int, int, int]  # RGB
    shape: str  # "box" or "prism"
    size: tuple[float, float, float]  # box: x, y (height), z; prism: radius, height, sides


@dataclass(frozen=True)
class Embodiment:
    """Look and motion style; the motion fields are what makes motion carry embodiment information."""

    name: str
    approach_height: float  # metres above the grasp point where the descent starts
    approach_end: float  # episode fraction at which the grasp point is reached
    close_duration: float  # episode fraction the grip takes to close
    grip_closed: float  # grip state when closed (a hand does not close fully)
    profile: str  # speed profile of every move: "min_jerk", "linear" or "ease"
    tilt_deg: float  # wrist roll about the camera axis at the grasp
    tremor: float  # std of the position noise, metres


TASKS = (
    Task("lift", "pick up the red box", (200, 40, 35), "box", (0.06, 0.06, 0.06)),
    Task("push", "push the blue block to the left", (40, 80, 200), "box", (0.09, 0.04, 0.05)),
    Task("rotate", "rotate the green nut in place", (40, 160, 70), "prism", (0.04, 0.035, 6)),
    Task("carry", "carry the yellow can along an arc to the right", (225, 195, 40), "prism", (0.028, 0.08, 8)),
)
# Task-free prompts (PROMPT_MODES "generic"): none names the task, the object or its colour.
GENERIC_PROMPTS = (
    "manipulate the object on the table",
    "do the task shown in the demonstration",
    "interact with the object in front of you",
    "handle the item on the table",
)
# Prompts that name the agent (PROMPT_MODES "agent"): the generic phrasings, said of the clip's agent
# ("a human hand handles the item on the table"), to measure whether the prompt overrides a swapped z_emb.
AGENT_PROMPTS = (
    "{agent} manipulates the object on the table",
    "{agent} does the task shown in the demonstration",
    "{agent} interacts with the object in front of it",
    "{agent} handles the item on the table",
)
AGENT_NAMES = {"human_hand": "a human hand", "gripper_grey": "a grey robot gripper",
               "gripper_black": "a black robot gripper"}
PROMPT_MODES = ("named", "generic", "agent")
EMBODIMENTS = (
    Embodiment("human_hand", 0.08, 0.40, 0.18, 0.75, "min_jerk", 18.0, 0.003),
    Embodiment("gripper_grey", 0.16, 0.32, 0.05, 1.0, "linear", 0.0, 0.0005),
    Embodiment("gripper_black", 0.22, 0.26, 0.09, 1.0, "ease", -8.0, 0.001),
)


@dataclass
class Clip:
    """One rendered clip; `agent_pixels` (the undilated agent silhouette) is what the mask must cover."""

    key: str
    video: np.ndarray  # uint8 [F, H, W, 3] RGB
    mask: np.ndarray  # bool [F, H, W], agent_pixels dilated
    agent_pixels: np.ndarray  # bool [F, H, W]
    motion: np.ndarray  # float32 [F, 1, 10]
    objects: np.ndarray  # float32 [F, 1, 9]
    embodiment_image: np.ndarray  # uint8 [S, S, 3] RGB
    meta: dict
    # embodiment -> (video, mask, agent_pixels) of the same clip drawn with that embodiment's look
    counterparts: dict = field(default_factory=dict)


EMBODIMENT_NAMES = tuple(e.name for e in EMBODIMENTS)


def embodiment_set(names=None) -> tuple[Embodiment, ...]:
    """The embodiments by name, in EMBODIMENTS order (None: all); ValueError naming an unknown one."""
    if names is None:
        return EMBODIMENTS
    unknown = [n for n in names if n not in EMBODIMENT_NAMES]
    if unknown or not names:
        raise ValueError(f"unknown embodiments {unknown} (known: {', '.join(EMBODIMENT_NAMES)})" if unknown else
                         "no embodiment given")
    return tuple(e for e in EMBODIMENTS if e.name in names)


def clip_assignment(index: int, embodiments: tuple[Embodiment, ...] = EMBODIMENTS) -> tuple[Task, Embodiment]:
    """Balanced: consecutive runs of len(TASKS) * len(embodiments) clips hold every pair once."""
    return TASKS[index % len(TASKS)], embodiments[(index // len(TASKS)) % len(embodiments)]


def intrinsics(*, height: int, width: int) -> np.ndarray:
    """Pinhole K [3, 3]; the principal point sits high, like a camera tilted down at the table."""
    f = 1.4 * width
    return np.array([[f, 0.0, width / 2], [0.0, f, 0.3 * height], [0.0, 0.0, 1.0]])


# --- geometry ----------------------------------------------------------------------------------


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


_BOX_FACES = ((0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5))


def box(size, centre=(0.0, 0.0, 0.0)):
    """Cuboid as (vertices [8, 3], faces); vertex i has corner bits (x, y, z) = (i>>2, i>>1, i) & 1."""
    corners = np.array([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], float) - 0.5
    return corners * np.asarray(size) + np.asarray(centre), _BOX_FACES


def prism(radius: float, height: float, sides: int, centre=(0.0, 0.0, 0.0)):
    """Regular n-gon prism, axis along y, as (vertices [2n, 3], faces)."""
    a = np.arange(sides) * 2 * np.pi / sides
    ring = np.stack([radius * np.cos(a), np.zeros(sides), radius * np.sin(a)], -1)
    vertices = np.concatenate([ring - [0, height / 2, 0], ring + [0, height / 2, 0]]) + np.asarray(centre)
    faces = [tuple(range(sides)), tuple(range(sides, 2 * sides))]
    faces += [(i, (i + 1) % sides, sides + (i + 1) % sides, sides + i) for i in range(sides)]
    return vertices, faces


def object_mesh(task: Task):
    if task.shape == "box":
        return box(task.size)
    radius, height, sides = task.size
    return prism(radius, height, int(sides))


def object_half_extent(task: Task) -> tuple[float, float]:
    """(half width along x, half height) of the upright object."""
    if task.shape == "box":
        return task.size[0] / 2, task.size[1] / 2
    return task.size[0], task.size[1] / 2


def agent_parts(embodiment: str, grip: float):
    """The agent as [(vertices [V, 3], faces, RGB)] in its own frame; grip in [0, 1], 1 = closed."""
    if embodiment == "human_hand":
        skin, finger = (222, 170, 138), (200, 146, 116)
        parts = [(*box((0.07, 0.06, 0.022), (0.0, -0.075, 0.0)), skin)]
        for x, open_deg, closed_deg in ((-0.024, 18, -8), (-0.008, 6, -3), (0.008, -6, 3), (0.024, -18, 8)):
            length = 0.043 if abs(x) > 0.01 else 0.05  # finger strokes fan open, close inwards
            v, f = box((0.013, length, 0.014), (0.0, length / 2, 0.0))
            parts.append((v @ rot_z(np.deg2rad(open_deg + (closed_deg - open_deg) * grip)).T + [x, -0.045, 0.0], f,
                          finger))
        v, f = box((0.015, 0.045, 0.016), (0.0, 0.0225, 0.0))  # the thumb swings in as the hand closes
        parts.append((v @ rot_z(np.deg2rad(45 - 63 * grip)).T + [-0.035, -0.07, 0.0], f, finger))
        return parts
    if embodiment == "gripper_grey":
        gap = 0.09 - 0.07 * grip
        parts = [
            (*box((0.03, 0.025, 0.03), (0.0, -0.112, 0.0)), (120, 120, 125)),
            (*box((0.05, 0.05, 0.035), (0.0, -0.075, 0.0)), (175, 175, 180)),
            (*box((0.11, 0.012, 0.022), (0.0, -0.045, 0.0)), (140, 140, 145)),
        ]
        for side in (-1, 1):
            parts.append((*box((0.012, 0.045, 0.02), (side * gap / 2, -0.018, 0.0)), (70, 70, 75)))
        return parts
    if embodiment == "gripper_black":
        gap = 0.1 - 0.085 * grip
        parts = [
            (*prism(0.02, 0.05, 8, (0.0, -0.12, 0.0)), (25, 25, 28)),
            (*box((0.12, 0.03, 0.03), (0.0, -0.08, 0.0)), (45, 45, 50)),
        ]
        for side in (-1, 1):
            parts.append((*box((0.008, 0.06, 0.016), (side * gap / 2, -0.035, 0.0)), (200, 200, 206)))
            parts.append((*box((0.012, 0.014, 0.018), (side * gap / 2, 0.0, 0.0)), (235, 120, 20)))
        return parts
    raise ValueError(f"unknown embodiment {embodiment!r}")


# --- rendering ---------------------------------------------------------------------------------


def _visible_faces(vertices: np.ndarray, faces, colour, light: np.ndarray):
    """[(depth, camera-frame polygon [n, 3], shaded RGB)] of the faces turned towards the camera."""
    centre = vertices.mean(0)
    out = []
    for face in faces:
        polygon = vertices[list(face)]
        mid = polygon.mean(0)
        normal = np.cross(polygon[1] - polygon[0], polygon[2] - polygon[0])
        normal *= np.sign(normal @ (mid - centre)) / (np.linalg.norm(normal) + 1e-12)
        if normal @ mid < 0:  # faces the camera at the origin
            shade = 0.55 + 0.45 * max(0.0, float(normal @ light))
            out.append((float(np.linalg.norm(mid)), polygon, tuple(int(min(255, c * shade)) for c in colour)))
    return out


def draw_parts(image: np.ndarray, parts, *, K: np.ndarray, light: np.ndarray, silhouette=None) -> None:
    """Paint camera-frame convex parts far to near; also into `silhouette` (uint8 [H, W]) if given."""
    faces = [f for vertices, fs, colour in parts for f in _visible_faces(vertices, fs, colour, light)]
    for _, polygon, colour in sorted(faces, key=lambda f: -f[0]):
        uv = polygon @ K.T
        points = np.round(uv[:, :2] / uv[:, 2:] * 16).astype(np.int32)  # 4 fractional bits
        cv2.fillConvexPoly(image, points, colour, lineType=cv2.LINE_8, shift=4)
        if silhouette is not None:
            cv2.fillConvexPoly(silhouette, points, 1, lineType=cv2.LINE_8, shift=4)


def posed(parts, R: np.ndarray, t: np.ndarray):
    """Parts from a local frame into the camera frame: x_cam = R x_local + t."""
    return [(v @ R.T + t, f, c) for v, f, c in parts]


def background(*, height: int, width: int, K: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Wall above the table's far edge, table below, with tint jitter and a soft vertical gradient."""
    horizon = int(round(K[1, 1] * TABLE_Y / TABLE_BACK_Z + K[1, 2]))
    wall = np.array([198, 202, 210]) + rng.uniform(-20, 20, 3)
    table = np.array([150, 108, 74]) + rng.uniform(-20, 20, 3)
    rows = np.arange(height)[:, None]
    ramp = np.where(rows < horizon, 1.0 - 0.1 * rows / max(horizon, 1), 0.85 + 0.15 * (rows - horizon) / height)
    colour = np.where(rows[..., None] < horizon, wall, table) * ramp[..., None]
    return np.broadcast_to(np.clip(colour, 0, 255).astype(np.uint8), (height, width, 3)).copy()


# --- trajectories ------------------------------------------------------------------------------


def speed_profile(s: np.ndarray, profile: str) -> np.ndarray:
    """Progress along a move for normalised time s in [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    if profile == "min_jerk":
        return s**3 * (10 - 15 * s + 6 * s**2)
    if profile == "linear":
        return s
    if profile == "ease":
        return 0.5 - 0.5 * np.cos(np.pi * s)
    raise ValueError(f"unknown profile {profile!r}")


def episode_trajectory(*, task: Task, embodiment: Embodiment, num_frames: int, rng: np.random.Generator):
    """True agent and object poses per episode frame.

    Returns agent position [E, 3], agent rotation [E, 3, 3], grip [E], object position [E, 3],
    object rotation [E, 3, 3]. Phases: move above the grasp point, descend, close, do the task
    (the object moves rigidly with the agent), then hold (carry: release).
    """
    u = np.linspace(0.0, 1.0, num_frames)
    half_x, half_y = object_half_extent(task)
    obj0 = np.array([rng.uniform(-0.08, 0.06), TABLE_Y - half_y, rng.uniform(0.68, 0.85)])
    yaw0 = rng.uniform(-0.4, 0.4)
    grasp = obj0 + ([half_x + 0.012, 0.0, 0.0] if task.name == "push" else [0.0, 0.0, 0.0])
    above = grasp - [0.0, embodiment.approach_height + rng.uniform(-0.01, 0.01), 0.0]
    start = above + [rng.uniform(0.05, 0.14), -rng.uniform(0.03, 0.08), rng.uniform(-0.05, 0.05)]

    t_grasp = embodiment.approach_end + rng.normal(0.0, 0.02)
    t_above = 0.55 * t_grasp
    t_closed = t_grasp + embodiment.close_duration * rng.uniform(0.85, 1.15)
    t_done = 0.88 + rng.uniform(-0.03, 0.03)
    prof = embodiment.profile

    s1 = speed_profile(u / t_above, prof)[:, None]
    s2 = speed_profile((u - t_above) / (t_grasp - t_above), prof)[:, None]
    reach = np.where(u[:, None] < t_above, start + s1 * (above - start), above + s2 * (grasp - above))
    s_task = speed_profile((u - t_closed) / (t_done - t_closed), prof)

    # The task: object displacement and yaw as functions of progress s_task.
    shift = np.zeros((num_frames, 3))
    yaw = np.zeros(num_frames)
    if task.name == "lift":
        shift[:, 1] = -(0.11 + 0.02 * rng.random()) * s_task
    elif task.name == "push":
        shift[:, 0] = -(0.13 + 0.04 * rng.random()) * s_task
    elif task.name == "rotate":
        yaw = np.deg2rad(90 + rng.uniform(-15, 15)) * s_task
    else:  # carry: half circle over to the right, ends back on the table
        radius = 0.07 + 0.02 * rng.random()
        angle = np.pi * s_task
        shift[:, 0] = radius * (1 - np.cos(angle))
        shift[:, 1] = -radius * np.sin(angle) * 1.2
    obj_pos = obj0 + shift
    obj_rot = np.stack([rot_y(yaw0 + a) for a in yaw])

    carried = u >= t_closed
    offset = grasp - obj0  # agent grasp point relative to the object, in the world at grasp time
    agent_pos = np.where(carried[:, None], obj_pos + np.einsum("fij,j->fi", np.stack([rot_y(a) for a in yaw]), offset),
                         reach)
    if task.name == "carry":  # release and lift off after placing
        lift_off = speed_profile((u - t_done) / (1.0 - t_done + 1e-6), prof)
        agent_pos = agent_pos - np.outer(lift_off, [0.0, 0.04, 0.0])
    agent_pos = agent_pos + rng.normal(0.0, embodiment.tremor, agent_pos.shape)

    tilt_grasp = np.deg2rad(embodiment.tilt_deg + rng.uniform(-4, 4))
    tilt = tilt_grasp + (1 - speed_profile(u / t_grasp, prof)) * np.deg2rad(1.5 * embodiment.tilt_deg)
    agent_yaw = yaw0 + yaw
    agent_rot = np.stack([rot_y(a) @ rot_z(b) for a, b in zip(agent_yaw, tilt)])

    grip = embodiment.grip_closed * speed_profile((u - t_grasp) / (t_closed - t_grasp), "linear")
    if task.name == "carry":
        grip = grip * (1 - speed_profile((u - t_done) / (1.0 - t_done + 1e-6), "linear"))
    return agent_pos, agent_rot, grip, obj_pos, obj_rot


# --- clips -------------------------------------------------------------------------------------


def embodiment_image(*, embodiment: Embodiment, size: int, rng: np.random.Generator) -> np.ndarray:
    """The end effector alone on a plain background, with small pose / scale / colour jitter."""
    K = np.array([[2.2 * size, 0.0, size / 2], [0.0, 2.2 * size, size / 2], [0.0, 0.0, 1.0]])
    image = np.empty((size, size, 3), np.uint8)
    image[:] = np.clip(np.array([236, 236, 232]) + rng.uniform(-12, 12, 3), 0, 255).astype(np.uint8)
    gain = rng.uniform(0.9, 1.1, 3)
    parts = [(v, f, tuple(np.clip(np.array(c) * gain, 0, 255))) for v, f, c in
             agent_parts(embodiment.name, grip=rng.uniform(0.0, 0.25))]
    R = rot_z(rng.uniform(-0.15, 0.15)) @ rot_x(np.deg2rad(-20)) @ rot_y(np.deg2rad(25 + rng.uniform(-10, 10)))
    centre = np.array([0.0, -0.06, 0.0])
    t = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), 0.42 * rng.uniform(0.9, 1.1)]) - R @ centre
    draw_parts(image, posed(parts, R, t), K=K, light=LIGHT)
    return image


def _draw(*, back, task: Task, obj_pos, obj_rot, look: str, grip, agent_pos, agent_rot, K, light, kernel):
    """The clip's frames with the agent drawn with `look`'s parts: video uint8 [F, H, W, 3], agent pixels and
    the dilated mask, bool [F, H, W]. Everything but `look` is the clip's own, so that a counterpart differs
    from the clip only where either agent is drawn."""
    frames, (height, width) = len(grip), back.shape[:2]
    vertices, faces = object_mesh(task)
    video = np.empty((frames, height, width, 3), np.uint8)
    agent_pixels = np.zeros((frames, height, width), np.uint8)
    mask = np.empty((frames, height, width), np.uint8)
    for i in range(frames):
        frame = back.copy()
        draw_parts(frame, [(vertices @ obj_rot[i].T + obj_pos[i], faces, task.colour)], K=K, light=light)
        draw_parts(frame, posed(agent_parts(look, float(grip[i])), agent_rot[i], agent_pos[i]),
                   K=K, light=light, silhouette=agent_pixels[i])
        video[i] = frame
        mask[i] = cv2.dilate(agent_pixels[i], kernel)
    return video, agent_pixels.astype(bool), mask.astype(bool)


def render_clip(*, index: int, seed: int, frames: int, height: int, width: int, fps: float, image_size: int,
                prompts: str = "named", embodiments: tuple[Embodiment, ...] = EMBODIMENTS,
                counterparts: tuple[str, ...] = ()) -> Clip:
    """Render clip `index`; its randomness comes from a Generator seeded by (seed, index) only. `counterparts`
    names the embodiments whose look the clip is also drawn with (Clip.counterparts); they draw no randomness."""
    if prompts not in PROMPT_MODES:
        raise ValueError(f"prompts must be one of {PROMPT_MODES}, got {prompts!r}")
    embodiment_set(counterparts or None)  # every name known
    rng = np.random.default_rng([seed, index])
    task, emb = clip_assignment(index, embodiments)
    K = intrinsics(height=height, width=width)
    light = LIGHT + rng.normal(0.0, 0.1, 3)
    light /= np.linalg.norm(light)
    agent_pos, agent_rot, grip, obj_pos, obj_rot = episode_trajectory(
        task=task, embodiment=emb, num_frames=frames + MAX_CLIP_START, rng=rng)
    start = int(rng.integers(0, MAX_CLIP_START + 1))
    window = slice(start, start + frames)
    agent_pos, agent_rot, grip, obj_pos, obj_rot = (a[window] for a in (agent_pos, agent_rot, grip, obj_pos, obj_rot))

    back = background(height=height, width=width, K=K, rng=rng)
    radius = max(2, round(0.04 * min(height, width)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    scene = dict(back=back, task=task, obj_pos=obj_pos, obj_rot=obj_rot, grip=grip, agent_pos=agent_pos,
                 agent_rot=agent_rot, K=K, light=light, kernel=kernel)
    video, agent_pixels, mask = _draw(look=emb.name, **scene)
    others = {name: _draw(look=name, **scene) for name in counterparts}

    motion = np.concatenate([agent_pos, matrix_to_rotation_6d(agent_rot), grip[:, None]], -1)[:, None]
    objects = np.concatenate([obj_pos, matrix_to_rotation_6d(obj_rot)], -1)[:, None]
    episode = f"synthetic-s{seed}-{index:06d}"
    image = embodiment_image(embodiment=emb, size=image_size, rng=rng)
    # Drawn last, so that every other value of the clip is the same in both modes.
    if prompts == "named":
        prompt = task.prompt
    else:
        phrasing = int(rng.integers(len(GENERIC_PROMPTS)))
        prompt = GENERIC_PROMPTS[phrasing] if prompts == "generic" else AGENT_PROMPTS[phrasing].format(
            agent=AGENT_NAMES[emb.name])
    meta = {
        "prompt": prompt,
        "task": task.name,
        "embodiment": emb.name,
        "fps": fps,
        "source": "synthetic",
        "episode": episode,
        "intrinsics": K.tolist(),
        "frame_indices": list(range(start, start + frames)),
        "clip_start": start,
        "clip_index": index,
        "embodiment_image_source": "rendered",  # data/embodiment_image.py
    }
    return Clip(
        key=f"{episode}/{start:06d}",
        video=video,
        mask=mask,
        agent_pixels=agent_pixels,
        motion=motion.astype(np.float32),
        objects=objects.astype(np.float32),
        embodiment_image=image,
        meta=meta,
        counterparts={name: (v, m, a) for name, (v, a, m) in others.items()},
    )
