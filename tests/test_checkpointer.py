"""The checkpointer's contract (checkpoints/checkpointer.py), in one process: the save cadence, one write in flight
(finished before the next begins), keep-last-K, loading, and where a run resumes (a finished run trains nothing)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.distributed as dist

from checkpoints import state as ckpt
from checkpoints.checkpointer import Checkpointer, resume_point
from core.config import Config
from core.config_io import ConfigError, yaml_text


class Counter:
    """A record part: its value is what a checkpoint stores."""

    def __init__(self):
        self.n = 0

    def state_dict(self) -> dict:
        return {"n": self.n}

    def load_state_dict(self, state: dict) -> None:
        self.n = state["n"]


def _parts(seed: int = 0) -> ckpt.Parts:
    torch.manual_seed(seed)
    return ckpt.Parts(tensors={ckpt.MODEL: torch.nn.Linear(4, 3)}, records={ckpt.TRAIN_STATE: Counter()})


def _checkpointer(run, parts=None, cfg: Config | None = None, **settings) -> Checkpointer:
    cfg = cfg or Config()
    return Checkpointer(parts or _parts(), dataclasses.replace(cfg.checkpoint, **settings), run, meta={},
                        config_yaml=yaml_text(cfg))


def _steps(run) -> list[int]:
    return [f.step for f in ckpt.complete_checkpoints(run)]


def test_it_saves_every_n_steps_when_due_and_at_the_last_step(tmp_path):
    run = tmp_path / "run"
    c = _checkpointer(run, every_steps=3, keep=10)
    written = {step: c.maybe_save(step, last=step == 7) for step in range(1, 8)}
    assert {s: p for s, p in written.items() if p is not None} == {s: ckpt.step_dir(run, s) for s in (3, 6, 7)}
    assert _steps(run) == [3, 6, 7] and c.latest == ckpt.step_dir(run, 7) == ckpt.latest_complete(run)
    assert c.maybe_save(8, due=True) == ckpt.step_dir(run, 8)  # a timed one, off the cadence
    assert c.maybe_save(10) is None and _steps(run) == [3, 6, 7, 8]


def test_a_timed_checkpoint_is_due_after_every_minutes(tmp_path):
    assert not _checkpointer(tmp_path / "off").due()  # every_minutes 0: never
    c = _checkpointer(tmp_path / "run", every_minutes=1e-9)
    assert c.due()
    c.save(1)
    c.restart_clock()
    assert not _checkpointer(tmp_path / "run", every_minutes=60).due()


def test_it_keeps_the_last_k_complete_checkpoints(tmp_path):
    run = tmp_path / "run"
    c = _checkpointer(run, every_steps=1, keep=2)
    for step in range(1, 5):
        c.maybe_save(step)
        assert _steps(run) == list(range(max(1, step - 1), step + 1))
    assert (ckpt.root(run) / "latest").read_text().strip() == "step-00000004"


def test_it_loads_what_it_saved(tmp_path):
    run = tmp_path / "run"
    parts = _parts(0)
    parts.records[ckpt.TRAIN_STATE].n = 5
    _checkpointer(run, parts).save(5)
    fresh = _parts(1)
    assert not torch.equal(fresh.tensors[ckpt.MODEL].weight, parts.tensors[ckpt.MODEL].weight)
    meta = _checkpointer(run, fresh).load(ckpt.step_dir(run, 5))
    assert meta["step"] == 5 and meta["records"][ckpt.TRAIN_STATE] == {"n": 5}
    assert fresh.records[ckpt.TRAIN_STATE].n == 5
    assert torch.equal(fresh.tensors[ckpt.MODEL].weight, parts.tensors[ckpt.MODEL].weight)


@pytest.fixture
def process_group(tmp_path):
    """A process group of one rank: what an asynchronous write needs."""
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1)
    try:
        yield
    finally:
        dist.destroy_process_group()


def test_an_async_write_is_finished_before_the_next_and_by_finish(tmp_path, process_group):
    run = tmp_path / "run"
    c = _checkpointer(run, every_steps=1, keep=10, async_save=True)
    assert c.maybe_save(1) == ckpt.step_dir(run, 1)
    assert _steps(run) == []  # still being written: not complete, not `latest`
    c.maybe_save(2)
    assert _steps(run) == [1]  # the first completed before the second began
    assert c.finish() == ckpt.step_dir(run, 2) and _steps(run) == [1, 2]
    assert c.maybe_save(3, last=True) == ckpt.step_dir(run, 3) and _steps(run) == [1, 2, 3]  # the last one: waited for
    assert c.finish() == ckpt.step_dir(run, 3)


def _run_config(run, **train) -> Config:
    cfg = Config()
    cfg.train = dataclasses.replace(cfg.train, output_dir=str(run), **train)
    return cfg


def _export(run, num_steps: int) -> None:
    from checkpoints.export import write_export
    from core.config import ClubConfig, ModelConfig
    from model import build

    m, c = ModelConfig(preset="tiny"), ClubConfig()
    net, _ = build.build(m, torch.device("cpu"), encoders=False)
    write_export(run / "export", model=net, club=build.club_estimator(m, c), model_config=m, club_config=c,
                 training=dict(num_steps=num_steps))


def test_where_a_run_resumes_and_whether_it_is_finished(tmp_path):
    run = tmp_path / "run"
    assert resume_point(_run_config(run, max_steps=4), run).path is None  # a fresh run
    _checkpointer(run, cfg=_run_config(run, max_steps=4)).save(4)
    point = resume_point(_run_config(run, max_steps=4), run)
    assert (point.path, point.step, point.own, point.finished) == (ckpt.step_dir(run, 4), 4, True, None)  # no export
    _export(run, 3)
    assert resume_point(_run_config(run, max_steps=4), run).finished is None  # an export of another step
    _export(run, 4)
    assert resume_point(_run_config(run, max_steps=4), run).finished == (
        f"{run}: finished at step 4 (train.max_steps 4): nothing to train, nothing rewritten; exported weights: "
        f"{run / 'export'} (raise train.max_steps to train on)")
    assert resume_point(_run_config(run, max_steps=6), run).finished is None  # more steps to train
    with pytest.raises(ConfigError, match=r"train.max_steps: 3, but .*step-00000004 is at step 4: nothing to train "
                                          "and a run does not go back"):
        resume_point(_run_config(run, max_steps=3), run)
