"""The trajectory pipeline's model stages and its run, on tiny random-weight models (data/trajectory/tiny.py).

The models are the real transformers classes saved with save_pretrained and loaded through from_pretrained,
as real checkpoints are; their outputs are arbitrary, so these tests check shapes, types, the failure
reasons, resumption, the rank split and the merged shards, not accuracy (tests/test_trajectory_geometry.py
checks that on synthetic RGB-D).
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
import webdataset as wds

from data.schema import decode_sample
from data.synthetic.shards import write_dataset
from data.trajectories import main
from data.trajectory.config import TrajectoryConfig
from data.trajectory.depth import DepthEstimator
from data.trajectory.detect import Detector
from data.trajectory.run import CLIPS, REPORT, iter_samples, merge, result_paths
from data.trajectory.tiny import save_tiny_models
from data.trajectory.track import Tracker
from core.config_io import load_config

FRAMES, SIZE = 5, 32
# Random weights: every box passes a zero threshold, every pixel a very low mask logit, any fit the quality bar.
PERMISSIVE = ["detection.box_threshold=0", "detection.text_threshold=0", "tracking.mask_threshold=-1e9",
              "quality.max_rms_m=1e9", "quality.min_inlier_fraction=0", "quality.min_good_fraction=0"]


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    paths = save_tiny_models(tmp_path_factory.mktemp("tiny-models"))
    return [f"{section}.model={path}" for section, path in paths.items()]


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    out = tmp_path_factory.mktemp("trajectory-shards")
    write_dataset(out=str(out), num_clips=3, seed=0, frames=FRAMES, height=SIZE, width=SIZE, image_size=32,
                  clips_per_shard=2)
    return out


def samples_of(directory) -> list[dict]:
    return [decode_sample(raw) for _, _, raw in iter_samples(sorted(str(p) for p in directory.glob("*.tar")))]


@pytest.mark.slow
def test_model_stages_give_shapes_and_types(models, shards):
    cfg = load_config(TrajectoryConfig, models)
    video = samples_of(shards)[0]["video"]
    cpu = torch.device("cpu")
    detector = Detector(cfg.detection.model, device=cpu, dtype=torch.float32, box_threshold=0.0, text_threshold=0.0)
    boxes = detector(video[0], "red box", max_boxes=2)
    assert 1 <= len(boxes) <= 2
    for d in boxes:
        assert d.box.shape == (4,) and 0 <= d.box[0] < d.box[2] <= SIZE and 0 <= d.box[1] < d.box[3] <= SIZE
        assert 0 <= d.score <= 1 and isinstance(d.label, str)
    detector.box_threshold = 1.01
    assert detector(video[0], "red box") == []
    masks = Tracker(cfg.tracking.model, device=cpu, dtype=torch.float32)(video, [boxes[0].box, boxes[0].box], 2)
    assert masks.shape == (2, FRAMES, SIZE, SIZE) and masks.dtype == bool
    depth = DepthEstimator(cfg.depth.model, device=cpu, dtype=torch.float32, batch_size=2)
    prediction = depth(video)
    assert depth.kind == "relative" and prediction.shape == (FRAMES, SIZE, SIZE) and prediction.dtype == np.float32
    assert np.isfinite(prediction).all()


@pytest.mark.slow
def test_cli_end_to_end_split_resume_and_merge(models, shards, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    args = ["--input", str(shards), "--out", str(out), "--config", "configs/trajectories.yaml", *models, *PERMISSIVE]
    # Two ranks, one after the other, as `accelerate launch` would run them side by side (rank 0 claims the folder,
    # rank 1 finds it claimed for the same settings).
    all_shards = sorted(str(p) for p in shards.glob("*.tar"))
    for rank in (0, 1):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "2")
        assert main(args + ["--no-merge"]) == 0
    monkeypatch.delenv("RANK")
    monkeypatch.delenv("WORLD_SIZE")
    done = [json.loads((out / CLIPS / f"rank-{r:03d}-of-002.json").read_text())["done"] for r in (0, 1)]
    assert done == [2, 1]
    assert main(args + ["--merge"]) == 0
    report = json.loads((out / REPORT).read_text())
    counts = report["counts"]
    assert counts["clips"] == 3 and counts["kept"] + counts["failed"] == 3 and counts["kept"] >= 1
    assert len(report["left_out"]) == counts["failed"] and all(e["reason"] for e in report["left_out"])
    assert sum(e["kept"] for e in report["episodes"].values()) == counts["kept"] and len(report["episodes"]) == 3
    kept = samples_of(out)
    assert len(kept) == counts["kept"]
    inputs = {s["key"]: s for s in samples_of(shards)}
    for sample in kept:
        assert sample["objects"].shape == (FRAMES, 1, 9) and sample["objects"].dtype == np.float32
        assert sample["mask"].shape == (FRAMES, SIZE, SIZE) and sample["mask"].dtype == bool
        assert sample["meta"]["trajectory"]["object_phrase"] == "red box" or sample["meta"]["task"] != "lift"
        source = inputs[sample["key"]]
        assert np.array_equal(sample["video"], source["video"]) and np.array_equal(sample["motion"], source["motion"])
    raw_in = {r["__key__"]: r for r in wds.WebDataset(all_shards, shardshuffle=False)}
    for raw in wds.WebDataset(sorted(str(p) for p in out.glob("*.tar")), shardshuffle=False):
        assert raw["video.mp4"] == raw_in[raw["__key__"]]["video.mp4"]  # copied byte for byte, not re-encoded

    # A rerun (one process, as after a restart) finds every clip finished and changes nothing.
    stamps = {p: p.stat().st_mtime_ns for p in (out / CLIPS).glob("*.json") if not p.name.startswith("rank-")}
    capsys.readouterr()
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "0 clips processed" in err and "3 already finished" in err
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert main(args + ["--retry-failed"]) == 0  # only the failed clips run again
    err = capsys.readouterr().err
    assert f"{counts['failed']} clips processed" in err and f"{counts['kept']} already finished" in err
    # Other settings replace what this command wrote (and say so); a folder of someone else's files is refused.
    assert main(args + ["--merge", "run.seed=1"]) == 2  # nothing of these settings to merge
    assert main(args + ["run.seed=1", "detection.box_threshold=1.01"]) == 1
    assert "data.trajectories: replacing" in capsys.readouterr().err
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    assert main(["--input", str(shards), "--out", str(tmp_path / "mine"), *models]) == 2
    assert "not empty and not written by data.trajectories (notes.txt)" in capsys.readouterr().err


def test_no_detection_is_reported_and_left_out(models, shards, tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["--input", str(shards), "--out", str(out), *models, "detection.box_threshold=1.01",
                 "detection.search_frames=2"])
    assert code == 1  # nothing kept
    report = json.loads((out / REPORT).read_text())
    assert report["counts"] == {"clips": 3, "kept": 0, "failed": 3, "bad": 0, "not_processed": 0, "duplicate": 0}
    for entry in report["left_out"]:
        assert entry["reason"].startswith("detection: no box for ")
        assert "above box_threshold 1.01 in frames [0, 4]" in entry["reason"]
    assert samples_of(out) == []
    record = json.loads(result_paths(out, report["left_out"][0]["key"])[0].read_text())
    assert record["status"] == "failed" and record["stats"]["object_phrase"] in ("red box", "blue block", "green nut")


def test_unprocessed_clips_are_left_out_with_a_reason(models, shards, tmp_path):
    cfg = load_config(TrajectoryConfig, models)
    report = merge(cfg, sorted(str(p) for p in shards.glob("*.tar")), tmp_path)
    assert report["counts"]["not_processed"] == 3 and report["counts"]["kept"] == 0
    assert {e["reason"] for e in report["left_out"]} == {"not processed (no result file)"}


def test_bad_usage_exits_2_with_one_line(models, shards, tmp_path, capsys):
    assert main(["--input", str(tmp_path / "missing"), "--out", str(tmp_path / "o"), *models]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "missing" in err and err.startswith("error: no shards match")
    assert main(["--input", str(shards), "--out", str(tmp_path / "o"), *models, "icp.trim=0.5"]) == 2
    assert "icp.trim: unknown key" in capsys.readouterr().err
    assert main(["--input", str(shards), "--out", str(tmp_path / "o")]) == 2
    assert "detection.model: required" in capsys.readouterr().err
    assert main(["--input", str(shards), "--out", str(shards), *models]) == 2
    assert "would overwrite the input shards" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "o")
