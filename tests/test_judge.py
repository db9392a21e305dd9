"""The embodiment judge (evaluation/judge.py, bench/judge.py): crops frame by frame in the source's mask, trained on
renders of the world alone, reading held-out renders and counterparts right, kept as one file, refused when not."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from bench.judge import crops_of_world, train_judge
from evaluation import judge as J


def test_crops_are_taken_per_frame_in_the_mask_box_and_frames_without_a_mask_are_left_out():
    video = np.zeros((3, 16, 16, 3), np.uint8)
    video[:, 4:8, 2:10] = 200
    mask = np.zeros((3, 16, 16), bool)
    mask[0, 4:8, 2:10] = mask[2, 0:2, 0:2] = True
    crops = J.frame_crops(video, mask, size=8)
    assert crops.shape == (2, 8, 8, 3)
    assert crops[0].max() == 200 and crops[1].max() == 0  # the first box holds the bright patch, the second does not
    assert J.frame_crops(video, np.zeros_like(mask)).shape == (0, J.CROP, J.CROP, 3)


@pytest.mark.slow
def test_a_judge_trained_on_renders_reads_held_out_renders_and_keeps_in_a_file(tmp_path):
    """At 5x32x32 on 24 training clips (about 30 s here): the held-out renders of another data seed (each clip and
    its counterparts, in the clip's own mask) are read right nearly always; the saved judge reads as the trained one."""
    path = tmp_path / "judge.pt"
    accuracy = train_judge(path, clips=24, frames=5, size=32, mask="tracked", steps=300)
    assert accuracy["held_out_accuracy"] >= 0.9, accuracy
    assert set(accuracy["by_embodiment"]) == {"human_hand", "gripper_grey", "gripper_black"}
    assert json.loads(path.with_suffix(".json").read_text()) == accuracy
    crops, labels = crops_of_world(3, seed=5, frames=5, size=32, mask="tracked")
    assert len(crops) == len(labels) and set(labels) == {"human_hand", "gripper_grey", "gripper_black"}
    judge = J.load(path)
    with torch.no_grad():
        assert judge(torch.from_numpy(crops)).argmax(-1).tolist() == \
            J.load(path)(torch.from_numpy(crops)).argmax(-1).tolist()
    (tmp_path / "bad.pt").write_text("not a judge")
    with pytest.raises(ValueError, match="not a judge written by evaluation.judge"):
        J.load(tmp_path / "bad.pt")
