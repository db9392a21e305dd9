"""train/trainer.py's loop in one process: the CLUB schedule, non-finite steps, wandb on resume, gradient
accumulation, timed checkpoints, periodic validation, a signal before the loop."""

from __future__ import annotations

import json
import signal

import pytest
import torch

from checkpoints import state as ckpt
from train.trainer import Trainer

from tests.helpers import demo_config as _cfg


def test_club_schedule(tiny_shards, tmp_path):
    """The bound's gradient reaches the main model exactly on steps 0, 5, 10; the estimator steps every step."""
    trainer = Trainer(_cfg(tiny_shards, tmp_path / "run", "club.main_every=5", "train.max_steps=12"))
    club = trainer.club
    reached: list[int] = []
    bound = club.bound

    def recording_bound(x, y):
        value = bound(x, y)
        if value.requires_grad:
            step = trainer.step
            value.register_hook(lambda g: reached.append(step))
        return value

    club.bound = recording_bound
    batches = iter(trainer.stream)
    club_changed = []
    for _ in range(12):
        before = [p.detach().clone() for p in club.parameters()]
        metrics = trainer.train_step(batches)
        trainer.step += 1
        club_changed.append(any(not torch.equal(a, b) for a, b in zip(before, club.parameters())))
        assert metrics["disentangle_applied"] == float((trainer.step - 1) % 5 == 0)
    assert reached == [0, 5, 10]
    assert all(club_changed)


def test_non_finite_steps_are_skipped_then_stop_the_run(tiny_shards, tmp_path, monkeypatch):
    from train import losses
    from train.trainer import TrainingError

    trainer = Trainer(_cfg(tiny_shards, tmp_path / "run", "train.max_nonfinite=2"))
    real = losses.flow_matching_loss
    poisoned = {1, 3, 4}
    monkeypatch.setattr(losses, "flow_matching_loss",
                        lambda p, t: real(p, t) * (float("nan") if trainer.step in poisoned else 1.0))
    batches = iter(trainer.stream)
    for step in range(4):
        before = {n: p.detach().clone() for n, p in trainer.model.trainable_named_parameters()}
        club_before = [p.detach().clone() for p in trainer.club.parameters()]
        metrics = trainer.train_step(batches)
        unchanged = all(torch.equal(p, before[n]) for n, p in trainer.model.trainable_named_parameters())
        assert metrics["applied"] == float(step not in poisoned)
        assert unchanged == (step in poisoned)
        assert all(torch.equal(a, b) for a, b in zip(club_before, trainer.club.parameters())) == (step in poisoned)
        trainer.step += 1
    assert trainer.num_skipped == 2 and trainer.num_nonfinite == 1
    with pytest.raises(TrainingError, match=r"^non-finite loss or gradient in 2 consecutive steps \(the last: step 5;"):
        trainer.train_step(batches)


def test_resumed_run_continues_the_same_wandb_run(tiny_shards, tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_SILENT", "true")
    out = tmp_path / "run"
    first = Trainer(_cfg(tiny_shards, out, "logging.wandb.mode=offline", "train.stop_after_steps=2",
                         "train.max_steps=4"))
    result = first.run()
    run_id = ckpt.read_meta(result.checkpoint)["records"]["train_state"]["wandb_id"]
    assert run_id
    second = Trainer(_cfg(tiny_shards, out, "logging.wandb.mode=offline", "train.max_steps=4"))
    assert second.state.wandb_id == run_id
    second.run()
    assert ckpt.read_meta(ckpt.complete_checkpoints(out)[-1].path)["records"]["train_state"]["wandb_id"] == run_id
    runs = sorted(p.name for p in (out / "wandb").glob("offline-run-*"))
    assert runs and all(name.endswith(run_id) for name in runs)


def test_gradient_accumulation_equals_the_larger_batch(tiny_shards, tmp_path):
    """2 micro-batches of 2 = one batch of 4 (same samples, same per-sample noise): same update for the
    per-sample terms (FM, and the estimator's likelihood on raw embeddings). The contrastive losses, the CLUB
    bound and the standardised estimator see each micro-batch's global batch, not the accumulated one, so
    they are off here (and documented as such)."""
    per_sample = ["loss.lambda_task=0", "loss.lambda_emb=0", "loss.lambda_dis=0", "club.standardize=false"]
    big = Trainer(_cfg(tiny_shards, tmp_path / "big", "data.batch_size=4", "train.grad_accum=1", *per_sample))
    acc = Trainer(_cfg(tiny_shards, tmp_path / "acc", "data.batch_size=2", "train.grad_accum=2", *per_sample))
    # The batch-4 stream and the batch-2 stream read the same samples in the same order.
    mb, ma = big.train_step(iter(big.stream)), acc.train_step(iter(acc.stream))
    for k in ("loss_fm", "club_learning_loss", "grad_norm"):
        assert float(ma[k]) == pytest.approx(float(mb[k]), rel=1e-5), k
    # Gradients, not weights: Adam's first step is lr * sign(g) for tiny g, which turns rounding into 2 * lr.
    for (n, p), (_, q) in zip(big.model.trainable_named_parameters(), acc.model.trainable_named_parameters()):
        scale = p.grad.abs().max().item() + 1e-12
        assert (p.grad - q.grad).abs().max().item() <= 1e-4 * scale + 1e-9, n  # fp32 summation order
    with pytest.raises(Exception, match="global_batch_size"):
        Trainer(_cfg(tiny_shards, tmp_path / "bad", "data.batch_size=2", "train.grad_accum=2",
                     "data.global_batch_size=8"))


def test_timed_checkpoints(tiny_shards, tmp_path):
    out = tmp_path / "run"
    Trainer(_cfg(tiny_shards, out, "checkpoint.every_minutes=1e-6", "checkpoint.keep=10", "train.max_steps=3")).run()
    assert [f.step for f in ckpt.complete_checkpoints(out)] == [1, 2, 3]


def test_periodic_validation_in_one_process(tiny_shards, tmp_path):
    out = tmp_path / "run"
    Trainer(_cfg(tiny_shards, out, f"eval.shards={tiny_shards}", "eval.every_steps=2", "eval.max_clips=6",
                 "eval.steps=2", "train.max_steps=4")).run()
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    val = [r for r in records if "val_psnr" in r]
    assert [r["step"] for r in val] == [2, 4]
    assert all(r["val_clips"] == 6 and "val_probe_embodiment_from_z_task" in r for r in val)
    assert all(r["val_cond_ratio"] > 0 and r["val_swap_inside_mask"] >= 0 and "val_swap_outside_mask" in r for r in val)
    assert not any(k.startswith("val_transfer") for r in val for k in r)  # no counterparts in these shards


def test_a_signal_that_came_before_the_loop_stops_after_the_first_step(tiny_shards, tmp_path):
    """train/main.py installs the handler at start-up: a SIGUSR1 during model loading is kept, not lost."""
    from train.preemption import PreemptionFlag

    flag = PreemptionFlag()
    flag.requested, flag.signal = True, int(signal.SIGUSR1)
    out = tmp_path / "run"
    result = Trainer(_cfg(tiny_shards, out)).run(flag)
    assert result.stopped_early and result.num_steps == 1
    assert json.loads((out / "preempted.json").read_text())["reason"] == "signal 10"
    assert ckpt.complete_checkpoints(out)[-1].step == 1

