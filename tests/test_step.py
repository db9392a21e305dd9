"""train/step.py's TrainStep, called directly as the trainer built it (the tiny preset on the tiny shards): one
step moves the trainable weights and nothing frozen; a non-finite batch moves nothing and says so; the loop's
flags and scalars come back in the step's one agreement."""

from __future__ import annotations

import pytest
import torch

from train.trainer import Trainer

from tests.helpers import demo_config


@pytest.fixture(scope="module")
def trainer(tiny_shards, tmp_path_factory):
    trainer = Trainer(demo_config(tiny_shards, tmp_path_factory.mktemp("step") / "run"))
    yield trainer
    trainer.close()


def _weights(trainer: Trainer) -> dict[str, dict[str, torch.Tensor]]:
    """Every weight the step could touch, copied: the model's (trainable and backbone), the CLUB estimator's and
    the frozen encoders'."""
    model = dict(trainer.model.named_parameters())
    trainable = {n for n, _ in trainer.model.trainable_named_parameters()}
    parts = dict(trainable={n: p for n, p in model.items() if n in trainable},
                 backbone={n: p for n, p in model.items() if n not in trainable},
                 club=dict(trainer.club.named_parameters()),
                 **{name: dict(m.named_parameters()) for name, m in trainer.frozen.modules().items()})
    return {part: {n: p.detach().clone() for n, p in ps.items()} for part, ps in parts.items()}


def _moved(before: dict, after: dict) -> dict[str, bool]:
    """Per part: whether any of its weights changed."""
    return {part: any(not torch.equal(w, after[part][n]) for n, w in ws.items()) for part, ws in before.items()}


def _opt_state(opt: torch.optim.Optimizer) -> dict[tuple[int, str], torch.Tensor]:
    return {(i, k): v.clone() for i, state in enumerate(opt.state.values()) for k, v in state.items()
            if torch.is_tensor(v)}


def test_one_step_moves_the_trainable_weights_and_nothing_frozen(trainer):
    s = trainer.stepper
    before, lr = _weights(trainer), s.sched.get_last_lr()
    assert before["backbone"] and before["trainable"]  # the tiny preset has both
    metrics = s(iter(trainer.stream), 0)
    moved = _moved(before, _weights(trainer))
    assert metrics["applied"] == 1.0 and metrics["agreement"].finite
    assert moved.pop("trainable") and moved.pop("club")
    assert not any(moved.values()), moved  # the backbone and every frozen encoder
    assert all(isinstance(metrics[k], float) for k in ("loss", "loss_fm", "grad_norm"))
    assert s.sched.get_last_lr() != lr  # the schedule stepped with the optimizer


def test_a_non_finite_batch_skips_every_update_and_says_so(trainer):
    s = trainer.stepper
    batch = next(iter(trainer.stream))
    batch["motion"] = torch.full_like(batch["motion"], float("nan"))
    before, lr = _weights(trainer), s.sched.get_last_lr()
    opt_before = _opt_state(s.opt)
    metrics = s(iter([batch]), 1)
    assert metrics["applied"] == 0.0 and metrics["agreement"].nonfinite_ranks == [0]
    assert not any(_moved(before, _weights(trainer)).values())  # nor the CLUB estimator
    opt_after = _opt_state(s.opt)
    assert opt_before.keys() == opt_after.keys() and all(torch.equal(v, opt_after[k]) for k, v in opt_before.items())
    assert s.sched.get_last_lr() == lr


def test_the_loops_flags_and_scalars_come_back_in_the_steps_agreement(trainer):
    s = trainer.stepper
    s.loop = lambda: ({"preempted": True}, {"loop_value": 3.0}, {"loop_peak": 7.0})
    try:
        metrics = s(iter(trainer.stream), 2)
    finally:
        s.loop = None
    assert metrics["agreement"].flags == {"preempted": True}
    assert metrics["loop_value"] == 3.0 and metrics["loop_peak"] == 7.0
