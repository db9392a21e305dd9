"""checkpoints/state.py: complete and incomplete checkpoints, the format, keeping the last k, a write that
fails on a full disk."""

from __future__ import annotations

import json

import pytest

from checkpoints import state as ckpt
from train.trainer import Trainer

from tests.helpers import demo_config as _cfg


def test_incomplete_checkpoints_are_skipped_and_foreign_ones_refused(tiny_shards, tmp_path, capsys):
    out = tmp_path / "run"
    Trainer(_cfg(tiny_shards, out, "checkpoint.every_steps=2", "checkpoint.keep=3", "train.stop_after_steps=4")).run()
    assert [f.step for f in ckpt.complete_checkpoints(out)] == [2, 4]
    assert (ckpt.root(out) / "latest").read_text().strip() == "step-00000004"
    # Killed mid-save: a .tmp directory, and a renamed one whose meta.json never came.
    (ckpt.root(out) / "step-00000006.tmp" / "dcp").mkdir(parents=True)
    (ckpt.root(out) / "step-00000008" / "dcp").mkdir(parents=True)
    trainer = Trainer(_cfg(tiny_shards, out))
    assert trainer.step == 4
    printed = capsys.readouterr().out
    assert "step-00000006.tmp: incomplete" in printed and "step-00000008: incomplete" in printed
    trainer.close()  # frees the run directory's lock for the next Trainer in this process
    with pytest.raises(ckpt.CheckpointError, match=r"another run; it differs in optim.lr \(0.0005 here, 0.001 there\)"):
        Trainer(_cfg(tiny_shards, out, "optim.lr=5e-4"))
    with pytest.raises(ckpt.CheckpointError, match="not a complete checkpoint"):
        Trainer(_cfg(tiny_shards, out, f"train.resume={ckpt.root(out) / 'step-00000008'}"))
    with pytest.raises(Exception, match="holds checkpoints of an earlier run"):
        Trainer(_cfg(tiny_shards, out, "train.resume=never"))


def test_a_checkpoint_of_another_format_is_refused_naming_it(tiny_shards, tmp_path):
    """Format 1 was written only during the package's own development: it is refused, not read."""
    run = tmp_path / "run"
    Trainer(_cfg(tiny_shards, run, "train.stop_after_steps=1", "train.max_steps=3")).run()
    stopped = ckpt.complete_checkpoints(run)[-1].path
    meta = json.loads((stopped / "meta.json").read_text())
    (stopped / "meta.json").write_text(json.dumps(dict(meta, format_version=1)))
    with pytest.raises(ckpt.CheckpointError,
                       match=r"not a xembody-checkpoint v2 checkpoint \(format 'xembody-checkpoint' v1\)"):
        Trainer(_cfg(tiny_shards, run, "train.max_steps=3"))


def test_keep_deletes_only_older_complete_checkpoints(tiny_shards, tmp_path):
    out = tmp_path / "run"
    Trainer(_cfg(tiny_shards, out, "checkpoint.every_steps=1", "checkpoint.keep=2", "train.max_steps=5")).run()
    assert [f.step for f in ckpt.complete_checkpoints(out)] == [4, 5]



def test_a_full_disk_during_a_checkpoint_is_named_as_such(full_disk):
    """On a real small disk: torch's own error (`unexpected pos ...`) becomes one line that says the disk is full."""
    import torch

    class Counter:
        def state_dict(self):
            return {"n": 1}

        def load_state_dict(self, state):
            pass

    run = full_disk / "run"
    ckpt.save(run, 1, ckpt.Parts(tensors={"model": torch.nn.Linear(10, 10)}, records={"c": Counter()}), meta={},
              keep=2, config_yaml="a: 1\n")
    with pytest.raises(ckpt.CheckpointWriteError) as err:
        ckpt.save(run, 2, ckpt.Parts(tensors={"model": torch.nn.Linear(1000, 1000)}, records={"c": Counter()}),
                  meta={}, keep=2, config_yaml="a: 1\n")
    assert str(err.value).startswith(f"checkpoint {ckpt.step_dir(run, 2)} could not be written (")
    assert ": the disk is full; the newest complete checkpoint is still " + str(ckpt.step_dir(run, 1)) in str(err.value)
    assert sorted(p.name for p in ckpt.root(run).iterdir()) == ["latest", "step-00000001"]

