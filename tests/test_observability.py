"""What a run reports: an offline wandb run of the demo read back through wandb's own record format, the
same scalars in metrics.jsonl, media at the validation steps, no secret under the run directory, the
progress bar, and the InfoNCE top-1 diagnostic."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from train import losses
from core.config import Config
from core.config_io import load_config
from train.trainer import Trainer
from tests.wandb_records import history

ROOT = Path(__file__).resolve().parents[1]
SECRET = "xe0c0ffee0c0ffee0c0ffee0c0ffee0c0ffee0c0f"  # 40 characters, like a real API key
OTHER_SECRET = "xe-token-7f3a9b1d"

# What the dashboard must show (issue "Launch and observability", item 5), at every logged step.
SCALARS = [
    "loss", "loss_fm", "loss_task_contrast", "loss_emb_contrast", "loss_disentangle", "club_learning_loss",
    "club_log_likelihood", "infonce_top1_task", "infonce_top1_emb", "grad_norm", "lr", "club_lr", "samples_per_s",
    "latent_tokens_per_s", "tflops_per_device", "peak_memory_gib", "data_wait_fraction", "bad_samples",
    "skipped_steps",
]
FIGURES = ["tsne_z_task_by_task", "tsne_z_task_by_embodiment", "tsne_z_emb_by_task", "tsne_z_emb_by_embodiment",
           "correlation_task_embodiment"]


def test_contrastive_top1_counts_hits_over_anchors_with_a_positive():
    z = torch.tensor([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0], [0.1, 0.9], [-1.0, 0.0]])
    labels = torch.tensor([0, 0, 1, 0, 2])
    hits, anchors = losses.contrastive_top1(z, labels)
    # Anchors with a positive: 0, 1, 3 (label 0). 0 and 1 are each other's nearest (hits); 3's nearest is 2 (a miss).
    assert (hits.item(), anchors.item()) == (2.0, 3.0)
    assert losses.contrastive_top1(z, torch.arange(5)) == (0.0, 0.0)


@pytest.fixture(scope="module")
def offline_run(tiny_shards, tmp_path_factory):
    out = tmp_path_factory.mktemp("observed") / "run"
    # Batches of 6 over 4 tasks and 3 embodiments: every batch has positives in both spaces (top-1 defined).
    mp = pytest.MonkeyPatch()
    mp.delenv("WANDB_MODE", raising=False)  # CI disables wandb globally; this run asks for offline itself
    mp.setenv("WANDB_API_KEY", SECRET)
    mp.setenv("XE_TEST_TOKEN", OTHER_SECRET)
    mp.setenv("WANDB_SILENT", "true")
    cfg = load_config(Config, [
        "--config", str(ROOT / "configs" / "demo.yaml"), f"data.shards={tiny_shards}", "data.num_frames=5",
        "data.height=32", "data.width=32", "data.batch_size=6", "train.max_steps=4", "logging.every=1",
        "logging.wandb.mode=offline", "logging.wandb.tags=[test,demo]", f"eval.shards={tiny_shards}",
        "eval.every_steps=2", "eval.max_clips=6", "eval.steps=2", "eval.videos=1", f"train.output_dir={out}",
    ])
    try:
        Trainer(cfg).run()
    finally:
        mp.undo()
    return out


def _jsonl(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_offline_wandb_run_holds_the_dashboard(offline_run):
    (log,) = offline_run.glob("wandb/offline-run-*/run-*.wandb")
    rows = history(log)
    assert sorted(rows) == [1, 2, 3, 4]
    for step, row in rows.items():
        missing = [k for k in SCALARS if k not in row]
        assert not missing, f"step {step}: {missing}"
        assert 0.0 <= row["infonce_top1_task"] <= 1.0 and 0.0 <= row["data_wait_fraction"] <= 1.0
        assert row["peak_memory_gib"] > 0 and row["latent_tokens_per_s"] > 0
    # Validation every 2 steps (after steps 2 and 4, logged as steps 2 and 4): metrics, pictures, a video.
    files = log.parent / "files"
    for step in (2, 4):
        row = rows[step]
        assert "val_psnr" in row and "val_probe_embodiment_from_z_task" in row
        for name in FIGURES:
            assert row[f"val/{name}/_type"] == "image-file", sorted(row)
            assert (files / row[f"val/{name}/path"]).is_file()
        assert row["val/video_0/_type"] == "video-file" and (files / row["val/video_0/path"]).is_file()
    assert all(not any(k.startswith("val/") for k in rows[s]) for s in (1, 3))


def test_metrics_jsonl_carries_the_same_scalars(offline_run):
    (log,) = offline_run.glob("wandb/offline-run-*/run-*.wandb")
    rows = history(log)
    records = _jsonl(offline_run)
    scalars: dict[int, dict] = {}
    media: dict[int, dict] = {}
    for r in records:
        target = media if "media" in r else scalars
        target.setdefault(r.pop("step"), {}).update(r.get("media", r))
    for step, row in rows.items():
        wandb_scalars = {k: v for k, v in row.items() if not k.startswith(("_", "val/"))}
        assert wandb_scalars.keys() == scalars[step].keys(), step
        for k, v in wandb_scalars.items():
            assert v == pytest.approx(scalars[step][k], rel=1e-12, nan_ok=True), k
    assert sorted(media) == [2, 4]
    for step, files in media.items():
        assert sorted(files) == sorted([f"val/{n}" for n in FIGURES] + ["val/video_0"])
        assert all((offline_run / path).is_file() for path in files.values())


def test_no_secret_under_the_run_directory(offline_run):
    checked = 0
    for path in offline_run.rglob("*"):
        if path.is_file() and not path.is_symlink():
            data = path.read_bytes()
            assert SECRET.encode() not in data and OTHER_SECRET.encode() not in data, path
            checked += 1
    assert checked > 10


def test_progress_bar_on_rank_0(tiny_shards, tmp_path, capsys):
    cfg = load_config(Config, [
        "--config", str(ROOT / "configs" / "demo.yaml"), f"data.shards={tiny_shards}", "data.num_frames=5",
        "data.height=32", "data.width=32", "data.batch_size=4", "train.max_steps=3", "logging.every=1",
        f"train.output_dir={tmp_path / 'run'}",
    ])
    Trainer(cfg).run()
    out = capsys.readouterr().out  # the bar shares stdout with the metric lines (ASCII when not a terminal)
    assert "train: 100%" in out and "3/3" in out and "loss=" in out and "samples/s=" in out, out[-2000:]
    assert out.isascii()
