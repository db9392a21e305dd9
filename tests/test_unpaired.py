"""Training says when its batches leave a loss without pairs, and which: a batch of one clip (the contrastive losses
and the bound are 0), a set of one embodiment (L_emb_contrast has no negative), a batch whose clips share no task
(L_task_contrast has no positive) -- before the first step when every batch will, else at the first step that
does; the share of such batches is logged."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from data.synthetic.shards import write_dataset
from train.main import main as train_main
from train.objective import unpaired

ROOT = Path(__file__).resolve().parents[1]


def _run(shards, out, *extra) -> list[str]:
    train_main(["--config", str(ROOT / "configs" / "demo.yaml"), f"data.shards={shards}", "data.num_frames=5",
                "data.height=32", "data.width=32", "train.max_steps=1", "train.device=cpu", "eval.every_steps=0",
                "logging.progress=false", f"train.output_dir={out}", *extra])
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_the_flags_say_what_a_batch_lacks():
    flags = {name: [float(unpaired(torch.tensor(labels), "task")[f"batches_without_{name}_task"])
                    for labels in ([0, 1, 2], [1, 1, 1], [0, 0, 1], [4])] for name in ("positive", "negative")}
    assert flags == {"positive": [1.0, 0.0, 0.0, 1.0], "negative": [0.0, 1.0, 0.0, 1.0]}


def test_a_batch_of_one_clip_is_said_before_the_first_step(tiny_shards, tmp_path, capsys):
    records = _run(tiny_shards, tmp_path / "run", "data.batch_size=1")
    captured = capsys.readouterr()
    assert not [x for x in captured.out.splitlines() if x.startswith("warning:")]  # said once, before the step
    (line,) = [x for x in captured.err.splitlines() if x.startswith("warning:")]
    assert line == ("warning: data.batch_size 1 x 1 process: every batch is 1 clip, so L_task_contrast, "
                    "L_emb_contrast, L_disentangle have no pairs and are 0 at every step (the model learns from flow "
                    "matching alone); raise data.batch_size to at least 2")
    assert records[0]["batches_of_one_clip"] == 1.0 and records[0]["loss_task_contrast"] == 0.0
    assert (tmp_path / "run" / "export").is_dir()


def test_one_embodiment_and_a_batch_without_a_shared_task_are_said_and_logged(tmp_path, capsys):
    shards = tmp_path / "three"
    write_dataset(out=str(shards), num_clips=3, seed=0, frames=5, height=32, width=32, image_size=32,
                  embodiments=("gripper_grey",))  # three clips of three tasks, one embodiment
    records = _run(shards, tmp_path / "run", "data.batch_size=3")
    captured = capsys.readouterr()
    (before,) = [x for x in captured.err.splitlines() if x.startswith("warning:")]
    assert before == ("warning: data.shards: every clip surveyed is of one embodiment (gripper_grey): L_emb_contrast "
                      "has no negative in any batch and gives no gradient")
    (during,) = [x for x in captured.out.splitlines() if x.startswith("warning:")]
    assert during == ("warning: step 0: no two clips of a batch (3 over all ranks) share a task: L_task_contrast has "
                      "no positive pair and is 0 (said once; the share of such batches is logged as "
                      "batches_without_positive_task)")
    r = records[0]
    assert r["batches_without_positive_task"] == 1.0 and r["batches_without_negative_emb"] == 1.0
    assert r["batches_without_negative_task"] == 0.0 and r["batches_of_one_clip"] == 0.0
