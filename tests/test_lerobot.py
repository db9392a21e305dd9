"""python -m inference.lerobot: a translated set as a LeRobot v3.0 dataset -- what it declares is what it holds,
an interrupted export resumes to the same bytes, 2 processes write what 1 writes, bad clips are reported, bad
input is one line; and LeRobot's own LeRobotDataset loads a real translation and ACT trains on it
(bench/lerobot_act.py in LeRobot's environment, `make lerobot-env`)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from data.synthetic import shards as synthetic_shards
from data.schema import decode_sample
from data.shards import list_shards
from data.tarindex import index_shard, read_sample
from inference import lerobot
from inference.lerobot import main as export
from inference.translate import main as translate

from tests.helpers import translation_inputs, write_tar
from tests.run_checks import free_port

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore", PYTHONPATH=str(ROOT))
LEROBOT_PY = ROOT / ".venv-lerobot" / "bin" / "python"


def _clips(shards: Path) -> list[dict]:
    out = []
    for url in list_shards(str(shards)):
        index = index_shard(url)
        out += [decode_sample(read_sample(index, i)) for i in range(len(index.samples))]
    return out


@pytest.fixture(scope="module")
def human(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lerobot") / "human"
    synthetic_shards.write_dataset(out=str(out), num_clips=5, seed=0, frames=5, height=32, width=32, image_size=32,
                            clips_per_shard=2, embodiments=("gripper_grey",))
    return out


@pytest.fixture(scope="module")
def reference(human) -> Path:
    out = human.parent / "reference"
    assert export(["--shards", str(human), "--out", str(out), "--no-progress"]) == 0
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != ".xembody-output.json"}


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255.0 ** 2 / max(np.mean((a.astype(float) - b.astype(float)) ** 2), 1e-10)))


def test_the_dataset_holds_what_it_declares(human, reference):
    import av

    clips = _clips(human)
    info = json.loads((reference / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 15 and info["robot_type"] == "gripper_grey"
    assert (info["total_episodes"], info["total_frames"]) == (5, 25) and info["splits"] == {"train": "0:5"}
    feats = info["features"]
    assert feats["observation.state"]["shape"] == [10] == feats["action"]["shape"]
    assert feats["observation.state"]["names"][:3] == ["x", "y", "z"]
    assert feats["observation.state"]["names"][-1] == "grip"
    assert feats["observation.images.head"]["shape"] == [32, 32, 3]
    assert feats["observation.images.head"]["info"]["video.codec"] == "h264"

    episodes = pq.read_table(reference / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    tasks = pq.read_table(reference / "meta" / "tasks.parquet").to_pandas()
    provenance = json.loads((reference / "meta" / "provenance.json").read_text())
    assert provenance["action"] == lerobot.ACTION_RULE
    start = 0
    for e, (clip, ep) in enumerate(zip(clips, episodes)):
        assert (ep["episode_index"], ep["length"], ep["dataset_from_index"], ep["dataset_to_index"]) == (e, 5, start,
                                                                                                       start + 5)
        assert ep["tasks"] == [clip["meta"]["prompt"]] and ep["videos/observation.images.head/to_timestamp"] == 5 / 15
        data = pq.read_table(reference / "data" / "chunk-000" / f"file-{e:03d}.parquet").to_pydict()
        state, action = np.array(data["observation.state"]), np.array(data["action"])
        motion = clip["motion"].reshape(5, -1)
        assert np.array_equal(state, motion) and np.array_equal(action[:-1], motion[1:])
        assert np.array_equal(action[-1], motion[-1])  # the last frame holds
        assert data["index"] == list(range(start, start + 5)) and data["frame_index"] == list(range(5))
        assert np.allclose(data["timestamp"], np.arange(5) / 15)
        assert {tasks.index[i] for i in data["task_index"]} == {clip["meta"]["prompt"]}
        with av.open(str(reference / "videos" / "observation.images.head" / "chunk-000" / f"file-{e:03d}.mp4")) as c:
            frames = np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])
        assert frames.shape == clip["video"].shape and _psnr(frames, clip["video"]) > 30
        row = provenance["episodes"][e]
        assert (row["key"], row["embodiment"]) == (clip["key"], "gripper_grey") and row["mask_source"] == "synthetic"
        start += 5
    stats = json.loads((reference / "meta" / "stats.json").read_text())
    every = np.concatenate([c["motion"].reshape(5, -1) for c in clips])
    assert np.allclose(stats["observation.state"]["mean"], every.mean(0), atol=1e-5)
    assert np.allclose(stats["observation.state"]["std"], every.std(0), atol=1e-5)
    assert stats["observation.state"]["count"] == [25]
    assert np.array(stats["observation.images.head"]["mean"]).shape == (3, 1, 1)


def test_an_interrupted_export_resumes_to_the_same_bytes(human, reference, tmp_path, monkeypatch, capsys):
    calls = []
    real = lerobot.Export.export_clip

    def stop_at_the_third(self, i, sample, ref):
        calls.append(i)
        if len(calls) == 3:
            raise KeyboardInterrupt
        real(self, i, sample, ref)

    monkeypatch.setattr(lerobot.Export, "export_clip", stop_at_the_third)
    out = tmp_path / "robot"
    assert export(["--shards", str(human), "--out", str(out), "--no-progress"]) == 130
    assert len(list((out / "parts").glob("*.json"))) == 2 and not (out / "meta").exists()
    monkeypatch.setattr(lerobot.Export, "export_clip", real)
    capsys.readouterr()
    assert export(["--shards", str(human), "--out", str(out), "--no-progress"]) == 0
    assert _files(out) == _files(reference)
    assert export(["--shards", str(human), "--out", str(out), "--no-progress"]) == 0  # complete: kept as it is
    assert "complete already" in capsys.readouterr().err


def test_the_same_frames_are_encoded_to_the_same_bytes(human, tmp_path):
    """What the resume above rests on: x264 with its macroblock tree wrote 2-4 different files for one of these
    clips over 40 encodings; now every encoding is the same file."""
    import hashlib

    videos = [clip["video"] for clip in _clips(human)]
    per_clip: dict[int, set] = {}
    for _ in range(16):
        for i, v in enumerate(videos):
            lerobot.encode_video(v, tmp_path / "v.mp4", fps=15.0, vcodec="h264", crf=23)
            per_clip.setdefault(i, set()).add(hashlib.sha256((tmp_path / "v.mp4").read_bytes()).hexdigest())
    assert all(len(h) == 1 for h in per_clip.values()), {i: len(h) for i, h in per_clip.items()}


@pytest.mark.multiprocess
@pytest.mark.slow
def test_two_processes_write_what_one_writes(human, reference, tmp_path):
    out = tmp_path / "two"
    torchrun = str(Path(sys.executable).with_name("torchrun"))
    result = subprocess.run([torchrun, "--nproc_per_node", "2", "--master_port", str(free_port()), "-m",
                             "inference.lerobot", "--shards", str(human), "--out", str(out), "--no-progress"],
                            cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert _files(out) == _files(reference)


def test_a_clip_unlike_the_set_is_reported_and_skipped(human, tmp_path, capsys):
    shards = tmp_path / "mixed"
    shutil.copytree(human, shards)
    other = tmp_path / "other"
    synthetic_shards.write_dataset(out=str(other), num_clips=1, seed=3, frames=5, height=48, width=32, image_size=32,
                            embodiments=("gripper_grey",))
    (odd,) = list_shards(str(other))
    raw = {k: v for k, v in read_sample(index_shard(odd), 0).items() if k != "__url__"}
    write_tar(shards / "zz-odd.tar", [dict(raw, __key__="odd-clip")])
    out = tmp_path / "robot"
    # Found from the members' headers before any clip is exported: refused, nothing written.
    assert export(["--shards", str(shards), "--out", str(out), "--no-progress"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("error: --shards: 1 of 6 clips are unlike the rest (first: ") and "odd-clip: size [48, 32]" \
        in line and "the set's: size [32, 32], hands 1, fps 15.0" in line and "--max-failed-fraction 0.17" in line
    assert not out.exists()
    # Accepted, the odd clip is skipped and reported, the rest exported.
    assert export(["--shards", str(shards), "--out", str(out), "--no-progress", "--max-failed-fraction", "0.2"]) == 0
    err = capsys.readouterr().err
    assert "odd-clip" in err and "size [48, 32] (the set's: [32, 32])" in err
    assert json.loads((out / "meta" / "info.json").read_text())["total_episodes"] == 5


def test_a_set_of_several_embodiments_needs_a_robot_type_before_a_clip_is_exported(tmp_path, capsys):
    shards = tmp_path / "human"
    synthetic_shards.write_dataset(out=str(shards), num_clips=8, seed=0, frames=5, height=32, width=32, image_size=32,
                            embodiments=("human_hand", "gripper_grey"))  # 4 tasks of each
    out = tmp_path / "robot"
    assert export(["--shards", str(shards), "--out", str(out), "--no-progress"]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert err == ("error: --robot-type: the clips are of 2 embodiments (gripper_grey, human_hand); name the "
                   "dataset's robot type")
    assert not out.exists()
    assert export(["--shards", str(shards), "--out", str(out), "--no-progress", "--robot-type", "mixed"]) == 0
    assert json.loads((out / "meta" / "info.json").read_text())["robot_type"] == "mixed"


@pytest.mark.parametrize("argv, says", [
    (["--camera", "head.left"], "--camera: 'head.left'"),
    (["--crf", "99"], "--crf: 99"),
    (["--shards-missing"], "--shards: "),
])
def test_bad_input_is_one_line_and_writes_nothing(human, tmp_path, capsys, argv, says):
    out = tmp_path / "robot"
    shards = str(tmp_path / "nowhere") if argv == ["--shards-missing"] else str(human)
    extra = [] if argv == ["--shards-missing"] else argv
    assert export(["--shards", shards, "--out", str(out), "--no-progress", *extra]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: " + says) and not out.exists()


@pytest.mark.parametrize("missing", ["av", "pyarrow"])
def test_without_the_lerobot_extra_the_export_is_refused_in_one_line_before_anything_is_written(human, tmp_path,
                                                                                                capsys, monkeypatch,
                                                                                                missing):
    """Without the lerobot extra the export gives no ModuleNotFoundError traceback midway, but one line naming the
    install command, exit 2, no folder. The extra's module is made missing as Python marks one (None in sys.modules)."""
    out = tmp_path / "robot"
    monkeypatch.setitem(sys.modules, missing, None)
    assert export(["--shards", str(human), "--out", str(out), "--no-progress"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"error: python -m inference.lerobot needs the optional 'lerobot' dependencies ({missing} is not installed): "
        "pip install '.[lerobot]'"]
    assert not out.exists()


def test_precomputed_shards_are_refused_naming_what_they_hold(tmp_path, capsys):
    import torch

    from data.schema import encode_precomputed

    features = {n: torch.zeros(2) for n in ("latents", "vace_context", "text_features", "text_mask", "image_features",
                                           "motion", "objects")}
    (tmp_path / "pre").mkdir()
    write_tar(tmp_path / "pre" / "shard-000000.tar",
              [encode_precomputed(key="ep/0", features=features, meta={"clip": {}})])
    out = tmp_path / "robot"
    assert export(["--shards", str(tmp_path / "pre"), "--out", str(out), "--no-progress"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "features.safetensors" in line and "precomputed features have no video" in line and not out.exists()


def test_a_folder_holding_other_files_is_refused(human, tmp_path, capsys):
    out = tmp_path / "robot"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert export(["--shards", str(human), "--out", str(out), "--no-progress"]) == 2
    assert "notes.txt" in capsys.readouterr().err and sorted(os.listdir(out)) == ["notes.txt"]


@pytest.mark.slow
def test_lerobot_loads_a_translation_and_act_trains_on_it(tmp_path):
    """The paper's downstream step: human clips translated by an export, exported, loaded by LeRobot's own
    LeRobotDataset (episodes, frames, shapes, every video decoded) and a few steps of LeRobot's ACT on it."""
    if not LEROBOT_PY.is_file():
        if os.environ.get("XEMBODY_REQUIRE_LEROBOT") == "1":
            pytest.fail(f"{LEROBOT_PY} is missing: `make lerobot-env` builds LeRobot's environment")
        pytest.skip(f"LeRobot's environment is not built ({LEROBOT_PY}): `make lerobot-env`")
    s = translation_inputs(tmp_path)
    translated = tmp_path / "translated"
    assert translate(["--export", str(s["export"]), "--shards", str(s["shards"]), "--embodiment-image", str(s["image"]),
                      "--embodiment", "robot_x", "--out", str(translated), "--steps", "2", "--no-progress"]) == 0
    out = tmp_path / "robot_x"
    assert export(["--shards", str(translated), "--out", str(out), "--no-progress"]) == 0
    env = {k: v for k, v in ENV.items() if k != "PYTHONPATH"} | dict(HF_HUB_OFFLINE="1", HF_HOME=str(tmp_path / "hf"))
    check = [str(LEROBOT_PY), str(ROOT / "bench" / "lerobot_act.py"), str(out), "--steps", "2", "--batch-size", "2"]
    result = subprocess.run(check, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    (line,) = [x for x in result.stdout.splitlines() if x.startswith("result: ")]
    got = json.loads(line.removeprefix("result: "))
    assert (got["episodes"], got["frames"], got["decoded_frames"], got["fps"]) == (8, 40, 40, 15)
    assert got["robot_type"] == "robot_x" and got["state_shape"] == [10] == got["action_shape"]
    assert got["video_key"] == "observation.images.head" and got["video_shape"] == [3, 32, 32]
    assert got["act_steps"] == 2 and all(np.isfinite(got["act_losses"]))
    provenance = json.loads((out / "meta" / "provenance.json").read_text())
    assert all(e["export"] and e["source_key"] == e["key"] for e in provenance["episodes"])
