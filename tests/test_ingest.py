"""PH2D / EgoDex ingest on tiny files built in the real on-disk layouts, with planted poses."""

import contextlib
import io
import json
import os
import subprocess
import sys

import cv2
import h5py
import numpy as np
import pytest
import webdataset as wds

from data.ingest import egodex, episode
from data.ingest.run import main as ingest_main
from data.onepass import iter_batches
from data.rotation import matrix_to_rotation_6d
from data.schema import decode_sample
from data.synthetic.world import rot_x, rot_y, rot_z

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
H, W = 48, 64
FRAMES = 5  # per clip; stride 2, so a clip spans 9 source frames
IMAGE = 32
K = np.array([[40.0, 0.0, 32.0], [0.0, 40.0, 24.0], [0.0, 0.0, 1.0]])


def colour(i):
    """RGB of source frame i: the green channel counts frames, red/blue pin the channel order."""
    return np.array([200, 10 * i, 40], np.uint8)


def frame_rgb(i):
    return np.broadcast_to(colour(i), (H, W, 3)).copy()


def expected_grip(d):
    return np.clip((episode.GRIP_OPEN_M - d) / (episode.GRIP_OPEN_M - episode.GRIP_CLOSED_M), 0, 1)


def read_samples(out):
    manifest = json.loads((out / "manifest.json").read_text())
    urls = [str(out / s) for s in manifest["shards"]]
    samples = [decode_sample(raw) for raw in wds.DataPipeline(wds.SimpleShardList(urls), wds.tarfile_to_samples())]
    return manifest, {s["key"]: s for s in samples}


# --- PH2D ------------------------------------------------------------------------------------


def ph2d_poses(n, seed):
    """Planted [n, 2, 3] wrist positions, [n, 2, 3, 3] rotations and [n, 2] thumb-index distances."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-0.3, 0.3, (n, 2, 3))
    rot = np.stack([[rot_z(0.1 * i + h) @ rot_x(0.05 * i) for h in range(2)] for i in range(n)])
    dist = np.stack([np.linspace(0.0, 0.13, n), np.linspace(0.12, 0.01, n)], 1)
    return pos, rot, dist


def write_ph2d(path, *, n, embodiment, description="pick up the cup", seed=0, bad_jpeg_at=None, states=None,
               nan_at=None, poses=ph2d_poses, frame=None):
    """A PH2D episode in the published layout; `poses(n, seed)` and `frame(i)` replace the planted ones."""
    frame = frame or frame_rgb
    pos, rot, dist = poses(n, seed)
    vec = np.zeros((n, 128), np.float32)
    vec[:, 0:9] = 0.5  # head: must not leak into the motion
    for h, (wrist, keypoints) in enumerate(((slice(80, 89), slice(10, 28)), (slice(30, 39), slice(40, 58)))):
        vec[:, wrist] = np.concatenate([pos[:, h], matrix_to_rotation_6d(rot[:, h])], -1)
        kp = np.zeros((n, 6, 3))
        kp[:, 1] = [0.03, 0.02, 0.01]  # thumb tip
        kp[:, 2] = kp[:, 1] + dist[:, h, None] * np.array([0.6, 0.8, 0.0])  # index tip at the planted distance
        kp[:, 3:] = 0.07
        vec[:, keypoints] = kp.reshape(n, 18)
    if nan_at is not None:
        vec[nan_at, 30] = np.nan
    encoded = [cv2.imencode(".jpg", frame(i), [cv2.IMWRITE_JPEG_QUALITY, 50])[1].ravel() for i in range(n)]
    if bad_jpeg_at is not None:
        encoded[bad_jpeg_at] = np.frombuffer(b"not a jpeg at all", np.uint8)
    max_len = max(len(e) for e in encoded)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        for key in ("observation.image.left", "observation.image.right"):
            images = f.create_dataset(key, (n, max_len), dtype=np.uint8)
            for i, e in enumerate(encoded):
                images[i, :len(e)] = e
        f.create_dataset("action", data=vec)
        f.create_dataset("observation.state", data=vec if states is None else np.zeros((states, 128), np.float32))
        f.attrs["sim"] = False
        f.attrs["description"] = description
        f.attrs["embodiment"] = embodiment
    return pos, rot, dist


@pytest.fixture(scope="module")
def ph2d_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("ph2d-in")
    planted = {
        "pick_cup/processed_episode_0.hdf5": write_ph2d(root / "pick_cup/processed_episode_0.hdf5", n=23,
                                                         embodiment="human_zed", seed=0),
        "stack/processed_episode_1.hdf5": write_ph2d(root / "stack/processed_episode_1.hdf5", n=12,
                                                      embodiment="h1_inspire", description="stack the blocks", seed=1),
    }
    write_ph2d(root / "stack/processed_episode_5.hdf5", n=10, embodiment="h1_inspire", nan_at=4)  # its one clip skipped
    write_ph2d(root / "pour/processed_episode_2.hdf5", n=12, embodiment="human_zed", bad_jpeg_at=6)
    write_ph2d(root / "pour/processed_episode_3.hdf5", n=12, embodiment="human_zed", states=11)
    (root / "pour/processed_episode_4.hdf5").write_bytes(b"\x89HDF truncated")
    (root / "pour/notes.hdf5").write_bytes(b"not an episode name: ignored")
    return root, planted


@pytest.fixture(scope="module")
def ph2d_run(ph2d_dir, tmp_path_factory):
    root, planted = ph2d_dir
    out = tmp_path_factory.mktemp("ph2d-out")
    log = io.StringIO()
    with contextlib.redirect_stderr(log):
        rc = ingest_main(["ph2d", "--input", str(root), "--out", str(out), "--frames", str(FRAMES),
                          "--image-size", str(IMAGE)])
    return rc, out, log.getvalue(), planted


def test_ph2d_manifest_counts_and_warnings(ph2d_run):
    rc, out, log, _ = ph2d_run
    assert rc == 0
    manifest, samples = read_samples(out)
    c = manifest["counts"]
    # episode 0: 23 frames -> 12 at 15 fps -> 2 clips + 2 dropped; episode 1: 12 -> 6 -> 1 clip + 1 dropped;
    # episode 5: 10 -> 5 -> 1 clip, skipped for its NaN.
    assert (c["episodes"], c["episodes_ok"], c["episodes_bad"]) == (6, 3, 3)
    assert c["clips"] == 3 == len(samples) and c["skipped_clips"] == 1
    assert c["dropped_frames"] == 3 and c["dropped_source_frames"] == (23 - 19) + (12 - 9) + (10 - 9)
    assert c["per_task"] == {"pick_cup": 2, "stack": 1}
    assert c["per_embodiment"] == {"human_zed": 2, "h1_inspire": 1}
    assert c["per_pair"] == {"pick_cup/human_zed": 2, "stack/h1_inspire": 1}
    assert manifest["shards"] == ["shard-000000.tar"]
    assert sorted(os.listdir(out)) == [".xembody-output.json", "manifest.json", "shard-000000.tar"]
    assert manifest["missing"] == {"objects": 3, "mask": 3, "intrinsics": 3}
    assert manifest["derived"] == {"grip": 3}
    assert manifest["embodiment_images"] == {"catalogue": 0, "agent_crop": 0, "first_frame": 3}
    problems = {b["file"]: b["problem"] for b in manifest["bad_episodes"]}
    assert set(problems) == {"pour/processed_episode_2.hdf5", "pour/processed_episode_3.hdf5",
                             "pour/processed_episode_4.hdf5"}
    assert "undecodable JPEG at frame 6" in problems["pour/processed_episode_2.hdf5"]
    assert "length mismatch" in problems["pour/processed_episode_3.hdf5"]
    assert "unreadable HDF5" in problems["pour/processed_episode_4.hdf5"]
    warnings = [line for line in log.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 4 and all(len(w.split("\n")) == 1 for w in warnings)
    assert any("processed_episode_2.hdf5: undecodable JPEG" in w for w in warnings)
    assert any("processed_episode_5/000000: non-finite motion (right hand)" in w for w in warnings)
    assert "missing from the source: intrinsics (null, 3 clips), mask (all ones, 3 clips), objects" in log


def test_ph2d_samples_frames_motion_and_labels(ph2d_run):
    _, out, _, planted = ph2d_run
    _, samples = read_samples(out)
    assert sorted(samples) == ["ph2d/pick_cup/processed_episode_0/000000", "ph2d/pick_cup/processed_episode_0/000010",
                               "ph2d/stack/processed_episode_1/000000"]
    for key, s in samples.items():
        meta = s["meta"]
        rel = meta["source_file"]
        pos, rot, dist = planted[rel]
        idx = np.array(meta["frame_indices"])
        assert len(idx) == FRAMES and (np.diff(idx) == 2).all() and idx[0] == int(key.rsplit("/", 1)[1])
        assert meta["fps"] == 15.0 and meta["source"] == "ph2d" and meta["intrinsics"] is None
        assert meta["episode"] == "ph2d/" + rel[:-len(".hdf5")]
        assert meta["task"] == rel.split("/")[0]
        assert meta["embodiment"] == ("human_zed" if meta["task"] == "pick_cup" else "h1_inspire")
        assert meta["prompt"] == ("pick up the cup" if meta["task"] == "pick_cup" else "stack the blocks")
        assert meta["sim"] is False and meta["missing"] == ["objects", "mask", "intrinsics"]
        assert "grip" in meta["derived"] and "mask" in meta["derived"]
        # frames: the right source frames, RGB
        assert s["video"].shape == (FRAMES, H, W, 3)
        np.testing.assert_allclose(s["video"][..., 1].mean(axis=(1, 2)), 10 * idx, atol=6)
        np.testing.assert_allclose(s["video"][..., 0].mean(), 200, atol=6)
        np.testing.assert_allclose(s["video"][..., 2].mean(), 40, atol=6)
        assert s["mask"].all() and s["objects"].shape == (FRAMES, 0, 9)
        assert s["embodiment_image"].shape == (IMAGE, IMAGE, 3)
        # motion: (left, right) = position as stored, 6-D rows as stored, grip from the thumb-index distance
        assert s["motion"].shape == (FRAMES, 2, 10)
        np.testing.assert_allclose(s["motion"][..., :3], pos[idx], atol=1e-6)
        np.testing.assert_allclose(s["motion"][..., 3:9], matrix_to_rotation_6d(rot[idx]), atol=1e-6)
        np.testing.assert_allclose(s["motion"][..., 9], expected_grip(dist[idx]), atol=1e-5)


def test_ph2d_reads_back_through_the_reader_and_resizes(ph2d_run, ph2d_dir, tmp_path, capsys):
    _, out, _, _ = ph2d_run
    batches = list(iter_batches(str(out), batch_size=3, seed=0, shuffle=False))
    assert len(batches) == 1
    assert batches[0]["video"].shape == (3, FRAMES, H, W, 3) and batches[0]["motion"].shape == (3, FRAMES, 2, 10)
    assert batches[0]["objects"].shape == (3, FRAMES, 0, 9)
    # --height 24 halves both sides (width by aspect); a tiny size target gives one shard per clip.
    root, _ = ph2d_dir
    small = tmp_path / "small"
    rc = ingest_main(["ph2d", "--input", str(root), "--out", str(small), "--frames", str(FRAMES), "--height", "24",
                      "--image-size", str(IMAGE), "--shard-size-mb", "0.001"])
    assert rc == 0
    manifest, samples = read_samples(small)
    assert manifest["shards"] == [f"shard-{i:06d}.tar" for i in range(3)] and manifest["counts"]["shards"] == 3
    assert {s["video"].shape for s in samples.values()} == {(FRAMES, 24, 32, 3)}
    assert {s["mask"].shape for s in samples.values()} == {(FRAMES, 24, 32)}
    # an output folder is never mixed into: ingest replaces exactly what it wrote there (and says so) ...
    capsys.readouterr()
    assert ingest_main(["ph2d", "--input", str(root), "--out", str(small), "--frames", str(FRAMES),
                        "--image-size", str(IMAGE)]) == 0
    assert f"data.ingest: replacing 4 files it wrote earlier in {small} (it was " in capsys.readouterr().err
    assert json.loads((small / "manifest.json").read_text())["counts"]["shards"] == 1
    assert sorted(p.name for p in small.glob("shard-*.tar")) == ["shard-000000.tar"]
    # ... and refuses a folder holding anything else, touching nothing
    (small / "notes.txt").write_text("mine")
    assert ingest_main(["ph2d", "--input", str(root), "--out", str(small), "--frames", str(FRAMES)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "did not write (notes.txt)" in err[0], err
    assert (small / "notes.txt").read_text() == "mine" and (small / "manifest.json").is_file()


def write_catalogue(directory, text, images=()):
    """A catalogue YAML in `directory` with the named images (solid colours) next to it."""
    directory.mkdir(parents=True, exist_ok=True)
    for name, rgb in images:
        cv2.imwrite(str(directory / name), np.full((40, 30, 3), rgb[::-1], np.uint8))
    (directory / "catalogue.yaml").write_text(text)
    return directory / "catalogue.yaml"


ROBOT_RGB, HUMAN_RGB = (10, 200, 30), (220, 20, 120)
CATALOGUE = """\
embodiments:
  h1_inspire:
    - file: h1.png
      provenance: test image, solid green
"""


def test_ph2d_with_a_catalogue_stores_its_image_for_every_clip(ph2d_dir, tmp_path, capsys):
    root, _ = ph2d_dir
    catalogue = write_catalogue(tmp_path / "cat", CATALOGUE, [("h1.png", ROBOT_RGB)])
    out = tmp_path / "out"
    assert ingest_main(["ph2d", "--input", str(root), "--out", str(out), "--frames", str(FRAMES),
                        "--image-size", str(IMAGE), "--catalogue", str(catalogue)]) == 0
    err = capsys.readouterr().err
    manifest, samples = read_samples(out)
    assert manifest["embodiment_images"] == {"catalogue": 1, "agent_crop": 0, "first_frame": 2}
    assert "warning: embodiment image: the clip's first frame (the scene, not the agent) in 2 clips" in err
    expected = episode.letterbox(np.full((40, 30, 3), ROBOT_RGB, np.uint8), IMAGE)
    for s in samples.values():
        meta = s["meta"]
        if meta["embodiment"] == "h1_inspire":
            assert meta["embodiment_image_source"] == "catalogue"
            assert np.abs(s["embodiment_image"].astype(int) - expected).max() <= 2  # PNG is lossless; BGR<->RGB only
            assert "h1.png" in meta["derived"]["embodiment_image"]
            assert "solid green" in meta["derived"]["embodiment_image"]
        else:
            assert meta["embodiment_image_source"] == "first_frame"

    # Several images: each clip gets one, chosen from its key (the same on a rerun).
    two = write_catalogue(tmp_path / "two", """\
embodiments:
  human_zed: [{file: a.png, provenance: one}, {file: b.png, provenance: two}]
  h1_inspire: {file: a.png, provenance: one}
""", [("a.png", ROBOT_RGB), ("b.png", HUMAN_RGB)])
    for run in ("r1", "r2"):
        assert ingest_main(["ph2d", "--input", str(root), "--out", str(tmp_path / run), "--frames", str(FRAMES),
                            "--image-size", str(IMAGE), "--catalogue", str(two)]) == 0
    first, second = read_samples(tmp_path / "r1")[1], read_samples(tmp_path / "r2")[1]
    assert {k: s["meta"]["embodiment_image_source"] for k, s in first.items()} == dict.fromkeys(first, "catalogue")
    assert all(np.array_equal(first[k]["embodiment_image"], second[k]["embodiment_image"]) for k in first)


@pytest.mark.parametrize("text, images, problem", [
    (CATALOGUE, [], "embodiment 'h1_inspire': image 'h1.png' does not exist"),
    (CATALOGUE, [("h1.png", None)], "embodiment 'h1_inspire': 'h1.png' is not an image"),
    ("required: true\n" + CATALOGUE, [("h1.png", ROBOT_RGB)],
     "marked required and has no entry for embodiment 'human_zed'"),
    ("embodiments:\n  h1_inspire: [{file: h1.png}]\n", [("h1.png", ROBOT_RGB)], "has no 'provenance'"),
    ("embodiments: [1, 2]\n", [], "expected a mapping with 'embodiments"),
])
def test_a_bad_catalogue_is_one_line_and_exit_2(ph2d_dir, tmp_path, capsys, text, images, problem):
    root, _ = ph2d_dir
    directory = tmp_path / "cat"
    catalogue = write_catalogue(directory, text, [(n, c) for n, c in images if c is not None])
    for name, colour_ in images:
        if colour_ is None:
            (directory / name).write_bytes(b"not a png")
    assert ingest_main(["ph2d", "--input", str(root), "--out", str(tmp_path / "out"), "--frames", str(FRAMES),
                        "--catalogue", str(catalogue)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and problem in err and str(catalogue) in err, err
    assert not (tmp_path / "out").exists()


def test_cli_exits_2_on_a_missing_input_dir(tmp_path):
    done = subprocess.run([sys.executable, "-m", "data.ingest", "egodex", "--input", str(tmp_path / "nope"),
                           "--out", str(tmp_path / "out")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "input directory" in done.stderr and "does not exist" in done.stderr
    assert not (tmp_path / "out").exists()


def test_grip_mapping():
    d = np.array([0.0, 0.02, 0.06, 0.10, 0.2])
    np.testing.assert_allclose(episode.grip_from_distance(d), [1.0, 1.0, 0.5, 0.0, 0.0])
    with pytest.raises(ValueError):
        episode.grip_from_distance(d, open_m=0.02, closed_m=0.05)


def test_square_crop_centres_the_region():
    image = np.zeros((48, 64, 3), np.uint8)
    image[30:40, 50:58] = (0, 0, 255)
    region = np.zeros((48, 64), bool)
    region[30:40, 50:58] = True
    crop = episode.square_crop(image, region, 16)
    assert crop.shape == (16, 16, 3) and crop[..., 2].mean() > 0.5 * 255
    crop = episode.square_crop(image, np.pad(np.ones((2, 2), bool), ((0, 46), (0, 62))), 8)  # at the corner: padded
    assert crop.shape == (8, 8, 3)
    assert episode.letterbox(image, 32).shape == (32, 32, 3)


def test_plan_and_sizes():
    indices, clips, dropped = episode.plan_clips(23, stride=2, frames=5)
    assert list(indices) == list(range(0, 23, 2)) and (clips, dropped) == (2, 2)
    assert episode.plan_clips(8, stride=2, frames=5)[1:] == (0, 4)
    assert episode.output_size(1080, 1920, 480) == (480, 854)
    assert episode.output_size(240, 320, None) == (240, 320) and episode.output_size(240, 320, 480) == (240, 320)
    assert episode.output_size(241, 321, None) == (240, 320)


# --- EgoDex ----------------------------------------------------------------------------------

# Camera-frame (OpenCV) joint offsets from the wrist, metres; thumb and index tips set per frame.
OTHER_JOINTS = {"MiddleFingerTip": [0.0, 0.05, 0.0], "IndexFingerKnuckle": [0.015, 0.03, 0.0],
                "LittleFingerTip": [-0.03, 0.04, 0.01]}


def pose(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def egodex_planted(n, seed):
    """camera_T_joint [n, 4, 4] (OpenCV axes) per joint name, world_T_camera [n, 4, 4], thumb-index distances."""
    rng = np.random.default_rng(seed)
    world_T_camera = np.stack([pose(rot_y(0.3 + 0.02 * i) @ rot_x(-0.4), [0.1 * i, 1.5, -0.2]) for i in range(n)])
    cam, dist = {}, {}
    for side, x in (("left", -0.08), ("right", 0.08)):
        wrist_R = np.stack([rot_z(0.2 * i + x) @ rot_y(0.1) for i in range(n)])
        wrist_t = np.stack([[x + 0.002 * i, 0.02 * np.sin(i), 0.5 + 0.005 * i] for i in range(n)])
        wrist_t = wrist_t + rng.normal(0, 0.003, (n, 3))
        cam[f"{side}Hand"] = np.stack([pose(r, t) for r, t in zip(wrist_R, wrist_t)])
        dist[side] = np.linspace(0.015, 0.11, n) if side == "left" else np.linspace(0.09, 0.03, n)
        thumb = wrist_t + [0.03, 0.03, 0.0]
        index = thumb + dist[side][:, None] * np.array([0.0, 1.0, 0.0])
        cam[f"{side}ThumbTip"] = np.stack([pose(np.eye(3), t) for t in thumb])
        cam[f"{side}IndexFingerTip"] = np.stack([pose(np.eye(3), t) for t in index])
        for name, offset in OTHER_JOINTS.items():
            cam[f"{side}{name}"] = np.stack([pose(np.eye(3), t + offset) for t in wrist_t])
        cam[f"{side}Forearm"] = np.stack([pose(np.eye(3), t + [0.0, -0.2, 0.1]) for t in wrist_t])
    return cam, world_T_camera, dist


def write_egodex(h5_path, *, n, attrs, n_video=None, seed=0, arkit=False, video=True, intrinsic=True, frame=None):
    frame = frame or frame_rgb
    cam, world_T_camera, dist = egodex_planted(n, seed)
    h5_path.parent.mkdir(parents=True, exist_ok=True)
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    with h5py.File(h5_path, "w") as f:
        if intrinsic:
            f.create_dataset("camera/intrinsic", data=K.astype(np.float32))
        f.create_dataset("transforms/camera", data=world_T_camera.astype(np.float32))
        for name, camera_T_joint in cam.items():
            stored = flip @ camera_T_joint if arkit else camera_T_joint  # ARKit camera axes: y up, z back
            f.create_dataset(f"transforms/{name}", data=(world_T_camera @ stored).astype(np.float32))
            f.create_dataset(f"confidences/{name}", data=np.full(n, 0.9, np.float32))
        for key, value in attrs.items():
            f.attrs[key] = value
    if video:
        writer = cv2.VideoWriter(str(h5_path.with_suffix(".mp4")), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"mp4v"),
                                 30.0, (W, H))
        assert writer.isOpened()
        for i in range(n if n_video is None else n_video):
            writer.write(frame(i)[..., ::-1].copy())
        writer.release()
    if intrinsic:
        return cam, dist, K
    # EgoDex's constant intrinsics belong to 1920x1080: scaled to the video
    return cam, dist, np.diag([W / 1920, H / 1080, 1.0]) @ egodex.EGODEX_DEFAULT_K


REVERSIBLE = {"llm_type": "reversible", "llm_description": "put the lid on the jar",
              "llm_description2": "take the lid off the jar"}


@pytest.fixture(scope="module")
def egodex_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("egodex-in")  # holds part1/<task>/<k>.hdf5 + <k>.mp4
    planted = {
        "part1/add_remove_lid/0.hdf5": write_egodex(root / "part1/add_remove_lid/0.hdf5", n=23,
                                                    attrs={**REVERSIBLE, "which_llm_description": "2"}),
        "part1/add_remove_lid/1.hdf5": write_egodex(root / "part1/add_remove_lid/1.hdf5", n=11, seed=1,
                                                    attrs={**REVERSIBLE, "which_llm_description": "1"}),
        "part1/fold_towel/0.hdf5": write_egodex(root / "part1/fold_towel/0.hdf5", n=12, seed=2, arkit=True,
                                                intrinsic=False, attrs={"description": "fold the towel in half"}),
    }
    write_egodex(root / "part1/fold_towel/1.hdf5", n=12, attrs={"description": "x"}, video=False)
    write_egodex(root / "part1/fold_towel/2.hdf5", n=13, n_video=11, attrs={"description": "x"})
    return root, planted


def run_egodex(root, out, *extra):
    log = io.StringIO()
    with contextlib.redirect_stderr(log):
        rc = ingest_main(["egodex", "--input", str(root), "--out", str(out), "--frames", str(FRAMES),
                          "--image-size", str(IMAGE), *extra])
    return rc, log.getvalue()


@pytest.fixture(scope="module")
def egodex_run(egodex_dir, tmp_path_factory):
    root, planted = egodex_dir
    out = tmp_path_factory.mktemp("egodex-out")
    rc, log = run_egodex(root, out)
    return rc, out, log, planted


def test_egodex_prompt_rules():
    second, first = ("take the lid off the jar", "llm_description2"), ("put the lid on the jar", "llm_description")
    assert egodex.egodex_prompt({**REVERSIBLE, "which_llm_description": "2"}) == second
    assert egodex.egodex_prompt({**REVERSIBLE, "which_llm_description": b"1"}) == first
    assert egodex.egodex_prompt({**REVERSIBLE, "which_llm_description": np.int64(2)})[1] == "llm_description2"
    not_reversible = {**REVERSIBLE, "llm_type": "not_reversible", "which_llm_description": "2"}
    assert egodex.egodex_prompt(not_reversible) == ("put the lid on the jar", "llm_description")
    no_second = {"llm_type": "reversible", "llm_description": "a", "which_llm_description": "2"}
    assert egodex.egodex_prompt(no_second) == ("a", "llm_description")
    assert egodex.egodex_prompt({"description": " old style "}) == ("old style", "description")
    assert egodex.egodex_prompt({}) == (None, None)


def test_egodex_manifest_and_bad_episodes(egodex_run):
    rc, out, log, _ = egodex_run
    assert rc == 0
    manifest, samples = read_samples(out)
    c = manifest["counts"]
    # 23 -> 12 -> 2 clips + 2 dropped; 11 -> 6 -> 1 + 1; 12 -> 6 -> 1 + 1
    assert (c["episodes"], c["episodes_ok"], c["episodes_bad"], c["clips"]) == (5, 3, 2, 4) and len(samples) == 4
    assert c["dropped_frames"] == 4
    assert c["per_task"] == {"add_remove_lid": 3, "fold_towel": 1} and c["per_embodiment"] == {"human": 4}
    assert manifest["missing"] == {"objects": 4}
    # fold_towel/0 has no camera/intrinsic: EgoDex's constant default, scaled, is used and said so
    assert manifest["derived"] == {"grip": 4, "motion_frame": 4, "mask": 4, "intrinsics": 1}
    assert manifest["embodiment_images"] == {"catalogue": 0, "agent_crop": 4, "first_frame": 0}
    problems = {b["file"]: b["problem"] for b in manifest["bad_episodes"]}
    assert problems["part1/fold_towel/1.hdf5"] == "missing paired video 1.mp4"
    assert problems["part1/fold_towel/2.hdf5"] == "length mismatch: video has 11 frames, transforms have 13"
    assert "fold_towel/2.hdf5: length mismatch" in log and "missing from the source: objects" in log


def test_egodex_samples_camera_frame_motion_mask_and_prompt(egodex_run):
    _, out, _, planted = egodex_run
    _, samples = read_samples(out)
    assert sorted(samples) == ["egodex/part1/add_remove_lid/0/000000", "egodex/part1/add_remove_lid/0/000010",
                               "egodex/part1/add_remove_lid/1/000000", "egodex/part1/fold_towel/0/000000"]
    prompts = {"part1/add_remove_lid/0.hdf5": "take the lid off the jar",
               "part1/add_remove_lid/1.hdf5": "put the lid on the jar",
               "part1/fold_towel/0.hdf5": "fold the towel in half"}
    for key, s in samples.items():
        meta = s["meta"]
        rel = meta["source_file"]
        cam, dist, K_used = planted[rel]
        idx = np.array(meta["frame_indices"])
        assert (np.diff(idx) == 2).all() and len(idx) == FRAMES and meta["fps"] == 15.0
        assert meta["task"] == rel.split("/")[1] and meta["embodiment"] == "human" and meta["source"] == "egodex"
        assert meta["prompt"] == prompts[rel] and meta["missing"] == ["objects"]
        assert meta["episode"] == "egodex/" + rel[:-len(".hdf5")]
        np.testing.assert_allclose(meta["intrinsics"], K_used, atol=1e-4)  # native size: not rescaled
        assert ("arkit" in meta["derived"]["motion_frame"]) == ("fold_towel" in rel)
        np.testing.assert_allclose(s["video"][..., 1].mean(axis=(1, 2)), 10 * idx, atol=8)
        np.testing.assert_allclose(s["video"][..., 0].mean(), 200, atol=8)
        # motion: camera-frame wrist pose (OpenCV axes), rows of its rotation, grip from the tips' distance
        for h, side in enumerate(("left", "right")):
            T = cam[f"{side}Hand"][idx]
            np.testing.assert_allclose(s["motion"][:, h, :3], T[:, :3, 3], atol=2e-5)
            np.testing.assert_allclose(s["motion"][:, h, 3:9], matrix_to_rotation_6d(T[:, :3, :3]), atol=2e-5)
            np.testing.assert_allclose(s["motion"][:, h, 9], expected_grip(dist[side][idx]), atol=1e-4)
        # mask: covers every projected hand joint, and not the whole frame
        for j, i in enumerate(idx):
            for name, T in cam.items():
                if name.endswith("Forearm"):
                    continue
                u, v, z = K_used @ T[i, :3, 3]
                assert s["mask"][j, int(round(v / z)), int(round(u / z))], (key, j, name)
        assert 0.01 < s["mask"].mean() < 0.6
        assert "crop around the" in meta["derived"]["embodiment_image"]
        assert s["embodiment_image"].shape == (IMAGE, IMAGE, 3)


def test_egodex_workers_give_the_same_shards_and_read_back(egodex_run, egodex_dir, tmp_path):
    _, out, _, _ = egodex_run
    root, _ = egodex_dir
    rc, _ = run_egodex(root, tmp_path / "w2", "--workers", "2")
    assert rc == 0
    assert (tmp_path / "w2" / "shard-000000.tar").read_bytes() == (out / "shard-000000.tar").read_bytes()
    batches = list(iter_batches(str(out), batch_size=2, seed=0))
    assert len(batches) == 2 and batches[0]["motion"].shape == (2, FRAMES, 2, 10)
    assert batches[0]["mask"].shape == (2, FRAMES, H, W)
    assert batches[0]["embodiment_image"].shape == (2, IMAGE, IMAGE, 3)


def test_egodex_mask_ones_and_resize(egodex_dir, tmp_path):
    root, _ = egodex_dir
    rc, log = run_egodex(root, tmp_path / "ones", "--mask", "ones", "--height", "24", "--limit", "1")
    assert rc == 0
    manifest, samples = read_samples(tmp_path / "ones")
    assert manifest["missing"] == {"objects": 2, "mask": 2} and "mask (all ones, 2 clips)" in log
    for s in samples.values():
        assert s["video"].shape == (FRAMES, 24, 32, 3) and s["mask"].all()
        np.testing.assert_allclose(s["meta"]["intrinsics"], np.diag([0.5, 0.5, 1.0]) @ K, atol=1e-4)
        assert s["meta"]["missing"] == ["objects", "mask"]
