"""The main optimizer's parameter groups (optim.groups): learning rates and weight decay per group, refused
names, logged per group, kept across a resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from core.config import Config, ModelConfig, OptimConfig, ParamGroupConfig
from core.config_io import ConfigError, load_config
from model.build import build
from model.conditioned import PARAM_GROUPS, param_group
from train.optim import main_optimizer, param_groups
from train.trainer import train

from tests.run_checks import final_state

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def named():
    model, _ = build(ModelConfig(), torch.device("cpu"), encoders=False)
    return model.trainable_named_parameters()


def test_every_group_at_its_rate_and_decay(named):
    o = OptimConfig(lr=1e-5, weight_decay=0.01, groups={"gate": ParamGroupConfig(lr_scale=100, weight_decay=0.0),
                                                         "encoders": ParamGroupConfig(lr_scale=3)})
    groups = {g["name"]: g for g in param_groups(named, o)}
    assert list(groups) == list(PARAM_GROUPS)
    assert groups["gate"]["lr"] == pytest.approx(1e-3) and groups["gate"]["weight_decay"] == 0.0
    assert groups["encoders"]["lr"] == pytest.approx(3e-5) and groups["encoders"]["weight_decay"] == 0.01
    assert groups["vace"]["lr"] == 1e-5
    # every trainable parameter in exactly one group, the right one
    ids = [id(p) for g in groups.values() for p in g["params"]]
    assert sorted(ids) == sorted(id(p) for _, p in named)
    for n, p in named:
        assert any(p is q for q in groups[param_group(n)]["params"])
    opt, sched = main_optimizer(named, o, total_steps=10)
    assert [g["lr"] for g in opt.param_groups] == pytest.approx([g["lr"] for g in groups.values()])


def test_group_defaults_open_the_gates_faster(named):
    """Unconfigured: the gates at 100x optim.lr without decay, the rest at optim.lr and optim.weight_decay; a group
    named with only one setting keeps its default for the other; a zero_proj model (no gates) needs nothing."""
    groups = {g["name"]: g for g in param_groups(named, OptimConfig(lr=1e-5, weight_decay=0.01))}
    assert groups["gate"]["lr"] == pytest.approx(1e-3) and groups["gate"]["weight_decay"] == 0.0
    assert all(groups[n]["lr"] == 1e-5 and groups[n]["weight_decay"] == 0.01 for n in groups if n != "gate")
    o = OptimConfig(lr=1e-5, groups={"gate": ParamGroupConfig(weight_decay=0.1)})
    assert o.group_settings("gate") == (100.0, 0.1)
    assert OptimConfig(groups={"gate": ParamGroupConfig(lr_scale=1)}).group_settings("gate") == (1, 0.0)
    model, _ = build(ModelConfig(injection="zero_proj"), torch.device("cpu"), encoders=False)
    assert "gate" not in {g["name"] for g in param_groups(model.trainable_named_parameters(), OptimConfig())}


@pytest.mark.parametrize("args, message", [
    (["optim.groups.gates.lr_scale=2"], "optim.groups: gates names no parameter group; the groups are gate, "
                                        "cond_attn, cond_tokens, encoders, vace"),
    (["optim.groups.gate.lr_scale=0"], "optim.groups.gate.lr_scale: must be > 0, got 0.0"),
    (["optim.groups.vace.weight_decay=-1"], "optim.groups.vace.weight_decay: must be >= 0, got -1.0"),
    (["optim.groups.gate.bogus=1"], "optim.groups.gate.bogus"),
])
def test_bad_groups_are_named(args, message):
    with pytest.raises(ConfigError) as err:
        load_config(Config, args)
    assert message in str(err.value)


def test_a_group_this_model_does_not_have_is_refused():
    model, _ = build(ModelConfig(injection="zero_proj"), torch.device("cpu"), encoders=False)
    o = OptimConfig(groups={"gate": ParamGroupConfig(lr_scale=100)})
    with pytest.raises(ConfigError, match=r"optim.groups: gate holds no parameter of this model \(gate: the "
                                          r"injection gates"):
        param_groups(model.trainable_named_parameters(), o)


def _args(shards, out, *extra):
    return ["--config", str(ROOT / "configs" / "demo.yaml"), f"data.shards={shards}", "data.num_frames=5",
            "data.height=32", "data.width=32", "data.batch_size=6", f"train.output_dir={out}", "train.max_steps=4",
            "logging.every=1", "optim.warmup_steps=4", "optim.groups.gate.lr_scale=10",
            "optim.groups.gate.weight_decay=0", "optim.groups.encoders.lr_scale=0.5", *extra]


def test_groups_are_logged_and_resume_exactly(tiny_shards, tmp_path):
    whole = tmp_path / "whole"
    train(load_config(Config, _args(tiny_shards, whole)))
    records = [json.loads(line) for line in (whole / "metrics.jsonl").read_text().splitlines()]
    first = records[0]  # logged after step 0: the rate of step 1, half-way up the 4-step warm-up
    assert first["lr"] == pytest.approx(5e-4) and first["lr/vace"] == pytest.approx(5e-4)
    assert first["lr/gate"] == pytest.approx(5e-3) and first["lr/encoders"] == pytest.approx(2.5e-4)
    assert records[-2]["lr/gate"] == pytest.approx(1e-2)

    split = tmp_path / "split"
    train(load_config(Config, _args(tiny_shards, split, "train.stop_after_steps=2")))
    train(load_config(Config, _args(tiny_shards, split)))
    a, b = final_state(whole, 4), final_state(split, 4)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
