"""Every numeric field of the run config declares its domain, and every value outside it is refused while the
config loads: one line naming the key, exit 2, no traceback."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import types
import typing
from pathlib import Path

import pytest

from core.config import PARAM_GROUP_NAMES, Config
from core.cli import refusing
from core.config_io import field_domain, load_config

ROOT = Path(__file__).resolve().parents[1]

# Each numeric field with values a user may type that are nonsense for it (NaN is refused everywhere).
BAD = {
    "model.seed": [-1, 2**32], "model.embed_dim": [0, -64], "model.encoder_heads": [0, -4],
    "model.num_cond_tokens": [0, -1], "model.vace_scale": [-1.0, "nan"], "model.max_text_len": [0, -16],
    "data.batch_size": [0, -1], "data.global_batch_size": [0, -40], "data.num_frames": [0, -3],
    "data.height": [0, -16], "data.width": [0, -32], "data.fps": [0, -15], "data.num_workers": [-1],
    "data.chunk_size": [0, -64], "data.max_bad_fraction": [-0.1, 1.5, "nan"],
    "loss.lambda_dis": [-1, "nan"], "loss.lambda_task": [-0.5], "loss.lambda_emb": [-0.5],
    "loss.temperature": [0, -0.1],
    "loss.sigma_shift": [0, -5], "loss.logit_mean": ["nan", "inf", "-.inf"], "loss.logit_std": [0, -1],
    "club.lr": [0, -1e-4, "nan"], "club.weight_decay": [-0.1], "club.hidden_dim": [0, -128],
    "club.main_every": [0, -10],
    "club.estimator_steps": [0, -1], "club.warmup_steps": [-1], "club.margin": [-0.1, "nan"],
    "optim.lr": [0, -1e-5, "nan"], "optim.weight_decay": [-0.01],
    "optim.betas": ["[0.9,1.0]", "[-0.1,0.999]", "[1.5,0.9]"],
    "optim.warmup_steps": [-10], "optim.grad_clip": [-1],
    "train.max_steps": [0, -40], "train.seed": [-1, 2**32], "train.max_nonfinite": [0, -3], "train.grad_accum": [0, -2],
    "train.stop_after_steps": [0, -1], "train.peak_tflops": [0, -989],
    "checkpoint.every_steps": [-1], "checkpoint.every_minutes": [-0.5, "nan"], "checkpoint.keep": [1, 0, -2],
    "comm.init_timeout_s": [0, -300, "nan"], "comm.train_timeout_s": [0, -1, "nan"],
    "eval.every_steps": [-1], "eval.max_clips": [0, -1], "eval.steps": [0, -10], "eval.videos": [-1],
    "eval.swap_clips": [-1], "optim.groups.gate.lr_scale": [0, -1, "nan"], "optim.groups.gate.weight_decay": [-0.01],
    "logging.every": [0, -5],
    "sampler.steps": [0, -50], "sampler.guidance_scale": [-1.0, "nan"], "sampler.shift": [0, -3.0, "nan"],
}


def _numeric(tp) -> bool:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return any(_numeric(a) for a in typing.get_args(tp) if a is not type(None))
    if typing.get_origin(tp) is tuple:
        return all(_numeric(a) for a in typing.get_args(tp))
    return tp in (int, float)


def numeric_fields(cls=Config, prefix="") -> dict[str, dataclasses.Field]:
    found = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            found.update(numeric_fields(tp, f"{prefix}{f.name}."))
        elif typing.get_origin(tp) is dict and dataclasses.is_dataclass(typing.get_args(tp)[1]):
            # a dict of settings (optim.groups.<name>): its entries' fields, under the first name it takes
            found.update(numeric_fields(typing.get_args(tp)[1], f"{prefix}{f.name}.{PARAM_GROUP_NAMES[0]}."))
        elif _numeric(tp):
            found[f"{prefix}{f.name}"] = f
    return found


def test_every_numeric_field_declares_a_domain_and_is_in_the_table():
    fields = numeric_fields()
    assert sorted(fields) == sorted(BAD), "a numeric field without a row here (or a row without its field)"
    assert [k for k, f in fields.items() if field_domain(f) is None] == []


@pytest.mark.parametrize("key, value", [(k, v) for k, values in BAD.items() for v in values])
def test_a_value_outside_the_domain_is_one_line_and_exit_2(key, value, capsys):
    command = refusing()(lambda: load_config(Config, [f"{key}={value}"]) and pytest.fail(f"{key}={value} was accepted"))
    assert command() == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {key}") and "must be" in err[0], err


def test_the_defaults_and_the_domains_edges_load():
    cfg = load_config(Config, ["optim.betas=[0,0.999]", "loss.lambda_dis=0", "optim.warmup_steps=0", "train.seed=0",
                               f"train.seed={2**32 - 1}", "data.max_bad_fraction=1", "checkpoint.keep=2",
                               "optim.grad_clip=0", "data.height=16", "data.num_frames=1"])
    assert cfg.optim.betas == (0.0, 0.999) and cfg.train.seed == 2**32 - 1


def test_from_the_shell_too():
    result = subprocess.run([sys.executable, "train/main.py", "data.height=0", "optim.betas=[0.9,1.5]"], cwd=ROOT,
                            capture_output=True, text=True, timeout=120,
                            env=dict(os.environ, PYTHONPATH=str(ROOT), PYTHONWARNINGS="ignore"))
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == ["error: data.height: must be >= 16, got 0"], result.stderr


# The trajectory config (data/trajectory/config.py) declares its domains the same way, with its edges inside.
TRAJECTORY_BAD = {
    "detection.max_agents": [0, -2], "detection.search_frames": [0], "depth.batch_size": [0, -8],
    "depth.ema": [1, -0.1, "nan"], "camera.min_anchors": [0], "icp.trim_fraction": [0, 1.5, "nan"],
    "quality.min_good_fraction": [-0.1, 1.5], "agent.dilate_px": [-1],
}
TRAJECTORY_MODELS = [f"{stage}.model=x" for stage in ("detection", "tracking", "depth")]


@pytest.mark.parametrize("key, value", [(k, v) for k, values in TRAJECTORY_BAD.items() for v in values])
def test_a_trajectory_value_outside_its_domain_is_one_line_naming_it(key, value, capsys):
    from data.trajectory.config import TrajectoryConfig

    command = refusing()(lambda: load_config(TrajectoryConfig, [*TRAJECTORY_MODELS, f"{key}={value}"])
                         and pytest.fail(f"{key}={value}"))
    assert command() == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {key}: must be "), err


def test_the_trajectory_domains_edges_load():
    from data.trajectory.config import TrajectoryConfig

    cfg = load_config(TrajectoryConfig, [*TRAJECTORY_MODELS, "detection.max_agents=1", "depth.ema=0",
                                         "icp.trim_fraction=1", "quality.min_good_fraction=0", "agent.dilate_px=0"])
    assert (cfg.depth.ema, cfg.icp.trim_fraction, cfg.agent.dilate_px) == (0, 1, 0)
