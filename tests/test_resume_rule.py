"""The one resume rule (checkpoints/resume.py) on configs alone: no training, no weights."""

from __future__ import annotations

import pytest
import yaml

from checkpoints.resume import check_same_run, differences, flat
from checkpoints.state import CheckpointError
from core.config import HORIZONS, LOCATION, PREDATING, RESUMABLE_CHANGES, Config
from core.config_io import load_config, yaml_text


def _recorded(tmp_path, *overrides, drop: str | None = None):
    """A checkpoint folder holding only the config.yaml a run with `overrides` would record."""
    config = yaml.safe_load(yaml_text(load_config(Config, list(overrides))))
    if drop:
        section, key = drop.split(".")
        del config[section][key]
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(config))
    return tmp_path


def test_the_same_config_resumes_and_free_keys_may_change(tmp_path):
    path = _recorded(tmp_path)
    check_same_run(load_config(Config, []), path)
    check_same_run(load_config(Config, ["train.max_steps=999", "train.output_dir=/elsewhere", "train.name=moved",
                                        "data.shards=/new/place", "eval.every_steps=7", "logging.every=3"]), path)


def test_every_free_key_is_a_key_or_section_of_the_config():
    keys = flat(yaml.safe_load(yaml_text(Config())))
    for free in RESUMABLE_CHANGES + LOCATION:
        assert any(k == free or k.startswith(free + ".") for k in keys), free
    assert all(k in keys for k in PREDATING)


def test_a_horizon_may_change_only_while_nothing_decays_over_it(tmp_path):
    """train.max_steps is free under a constant schedule; under a cosine one it is the schedule's horizon, and a
    resumed run with another would not be the uninterrupted run: refused in one line naming the key and why."""
    (tmp_path / "constant").mkdir()
    (tmp_path / "cosine").mkdir()
    constant = _recorded(tmp_path / "constant")
    check_same_run(load_config(Config, ["train.max_steps=999"]), constant)
    cosine = _recorded(tmp_path / "cosine", "optim.schedule=cosine")
    check_same_run(load_config(Config, ["optim.schedule=cosine", "train.stop_after_steps=3"]), cosine)
    with pytest.raises(CheckpointError) as exc:
        check_same_run(load_config(Config, ["optim.schedule=cosine", "train.max_steps=999"]), cosine)
    lines = str(exc.value).splitlines()
    assert len(lines) == 1 and ("it differs in train.max_steps (999 here, 40 there; the horizon of optim.schedule="
                                "cosine: the learning rates from here on would not be the uninterrupted run's; "
                                "train.stop_after_steps stops a run earlier): set them back") in lines[0]


def test_every_horizon_is_a_free_key_under_settings_of_the_config():
    keys = flat(yaml.safe_load(yaml_text(Config())))
    for key, schedules in HORIZONS.items():
        assert key in RESUMABLE_CHANGES and key in keys and all(k in keys for k in schedules), key


def test_a_changed_key_is_refused_naming_both_values(tmp_path):
    path = _recorded(tmp_path)
    with pytest.raises(CheckpointError) as exc:
        check_same_run(load_config(Config, ["optim.lr=5e-4", "loss.lambda_emb=0.25"]), path)
    first = str(exc.value).splitlines()
    assert len(first) == 1
    assert "it differs in loss.lambda_emb (0.25 here, 0.5 there), optim.lr (0.0005 here, " in first[0]
    assert "set them back to continue it, or start a new run in another, empty train.output_dir" in first[0]


def test_many_differences_are_counted_after_the_first_four(tmp_path):
    path = _recorded(tmp_path)
    changed = ["optim.lr=5e-4", "loss.lambda_emb=0.25", "loss.lambda_task=0.25", "loss.lambda_dis=0.5",
               "train.seed=3", "model.embed_dim=32"]
    with pytest.raises(CheckpointError, match=r"and 2 more: set them back"):
        check_same_run(load_config(Config, changed), path)


def test_a_key_the_checkpoint_lacks_takes_its_declared_old_value(tmp_path):
    key, old = next(iter(PREDATING.items()))
    path = _recorded(tmp_path, f"{key}={old}", drop=key)
    check_same_run(load_config(Config, [f"{key}={old}"]), path)
    with pytest.raises(CheckpointError,
                       match=rf"{key} \(.* here; the checkpoint predates the key; {key}={old} behaves"):
        check_same_run(load_config(Config, [f"{key}={old + 0.5}"]), path)


def test_keys_on_one_side_only_are_named():
    assert differences({"a.b": 1}, {}) == ["a.b (1 here; the checkpoint has no such key)"]
    assert differences({}, {"a.b": 1}) == ["a.b (no such key here, 1 there)"]
    assert differences({"train.name": "x"}, {"train.name": "y"}) == []


def test_a_checkpoint_without_a_config_is_refused(tmp_path):
    with pytest.raises(CheckpointError, match="no config.yaml"):
        check_same_run(Config(), tmp_path)
    (tmp_path / "config.yaml").write_text("[1, 2")
    with pytest.raises(CheckpointError, match="config.yaml unreadable"):
        check_same_run(Config(), tmp_path)
