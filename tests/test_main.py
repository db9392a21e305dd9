"""The entry point as users run it: bad input exits 2 with one line; a tiny run writes config, metrics, export."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from checkpoints.export import load_exported
from core.config import Config
from core.config_io import load_config
from train.main import main
from train.trainer import train

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


def _cli(*args: str, cwd: Path = ROOT, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "train/main.py", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout,
        # The packages of this checkout, whichever checkout the environment was installed from (`python
        # train/main.py` puts train/, not the repository root, first on sys.path).
        env=dict(os.environ, PYTHONWARNINGS="ignore",
                 PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))),
    )


def _tiny_args(shards: Path, out: Path, *extra: str) -> list[str]:
    return [
        "--config", str(CONFIGS / "demo.yaml"),
        f"data.shards={shards}", "data.num_frames=5", "data.height=32", "data.width=32", "data.batch_size=6",
        f"train.output_dir={out}", "train.max_steps=3", "logging.every=1", *extra,
    ]


@pytest.mark.parametrize(
    "args, words",
    [
        (["model.bogus=1"], ["model.bogus"]),
        (["train.max_steps=abc"], ["train.max_steps", "abc"]),
        (["train.max_steps=0"], ["train.max_steps"]),
        (["data.num_frames=16"], ["data.num_frames", "4k+1"]),
        (["--config", "no/such/file.yaml"], ["no/such/file.yaml", "not found"]),
        (["data.shards=/no/such/shards"], ["data.shards", "/no/such/shards"]),
        # eval.every_steps is 0 (the default): a held-out set that names nothing is still a mistake
        (["eval.shards=/no/such/heldout"], ["eval.shards", "/no/such/heldout"]),
        (["data.height=0"], ["data.height", "must be >= 16"]),
        (["model.preset=wan2.1-vace-1.3b"], ["model.pretrained"]),
        (["model.pretrained=/no/such/wan", "model.image_encoder=/no/such/clip"], ["model.pretrained", "/no/such/wan"]),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, words, capsys, tiny_shards, tmp_path):
    # Valid shards unless the case is about them, so that each case fails on its own input; a run directory of the
    # test's own (runs/demo of a checkout that ran `make demo` holds a finished run).
    base = ["--config", str(CONFIGS / "demo.yaml"), f"data.shards={tiny_shards}",
            f"train.output_dir={tmp_path / 'run'}"]
    with pytest.raises(SystemExit) as exc:
        main([*base, *args] if args[0] != "--config" else args)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    for word in words:
        assert word in err[0]


def test_bad_config_from_the_shell_prints_no_traceback(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("optim:\n  lr: fast\n")
    result = _cli("--config", str(bad))
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert lines == [lines[-1]] and lines[0].startswith("error: optim.lr"), result.stderr
    assert "Traceback" not in result.stderr


def test_help_lists_every_key(capsys):
    main(["--help"])
    out = capsys.readouterr().out
    for key in ("model.pretrained", "data.shards", "loss.lambda_dis", "club.main_every", "train.max_steps"):
        assert key in out


def test_help_shows_the_defaults_and_answers_without_loading_torch():
    """--help shows every option's default and answers without importing the trainer (or torch)."""
    script = ("import runpy, sys; sys.argv = ['train/main.py', '--help']; runpy.run_path('train/main.py', "
              "run_name='__main__'); print('torch loaded' if 'torch' in sys.modules else 'torch not loaded')")
    result = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=60,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[-1] == "torch not loaded"
    assert any(line.split() == ["train.max_steps", "optimizer", "steps", "to", "run", "(default:", "40)"]
               for line in lines)
    assert any(line.split()[:1] == ["optim.betas"] and line.endswith("(default: [0.9, 0.999])") for line in lines)


def test_the_built_in_defaults_are_not_the_demo_run_and_the_override_hint_is_a_key():
    """The built-in defaults name another run directory than the demo's (so `python train/main.py` after `make demo`
    is not refused as "from another run"), and a malformed override is refused (exit 2) with an example that is a
    key (optim.lr=1e-4)."""
    from train.setup import run_dir_of

    defaults, demo = load_config(Config, []), load_config(Config, ["--config", str(CONFIGS / "demo.yaml")])
    assert run_dir_of(defaults) != run_dir_of(demo) == Path("runs/demo")
    with pytest.raises(SystemExit) as exc:
        main(["lr"])
    assert exc.value.code == 2
    assert load_config(Config, ["optim.lr=1e-4"]).optim.lr == 1e-4  # the hint's example is a key


def test_a_failure_prints_its_traceback_when_asked(tmp_path, capsys, monkeypatch):
    from core import cli

    monkeypatch.setattr(cli, "_debug", False)
    with pytest.raises(SystemExit) as exc:
        main(["--debug", "train.max_steps=abc"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.startswith("Traceback")
    assert err.splitlines()[-1].startswith("error: train.max_steps")


@pytest.mark.parametrize("name", ["demo.yaml", "ph2d.yaml", "ablations/no_disentangle.yaml",
                                  "ablations/no_contrast.yaml", "ablations/vace_finetuned.yaml"])
def test_shipped_configs_load(name):
    paths = ["model.pretrained=/models/wan", "model.image_encoder=/models/clip", "data.shards=/data/ph2d"]
    cfg = load_config(Config, ["--config", str(CONFIGS / name), *([] if name == "demo.yaml" else paths)])
    if name == "demo.yaml":
        assert cfg.model.preset == "tiny" and cfg.train.device == "cpu"
        return
    # The paper's settings (Sec. 4.1), shared by the ablations.
    assert cfg.model.preset == "wan2.1-vace-1.3b" and cfg.model.embed_dim == 64
    assert (cfg.data.num_frames, cfg.data.height, cfg.data.width, cfg.data.batch_size * 8) == (81, 480, 832, 40)
    assert (cfg.optim.lr, cfg.club.lr, cfg.club.main_every) == (1e-5, 1e-4, 10)
    lambdas = (cfg.loss.lambda_dis, cfg.loss.lambda_task, cfg.loss.lambda_emb)
    assert lambdas == {
        "ph2d.yaml": (1.0, 0.5, 0.5),
        "ablations/no_disentangle.yaml": (0.0, 0.5, 0.5),
        "ablations/no_contrast.yaml": (1.0, 0.0, 0.0),
        "ablations/vace_finetuned.yaml": (0.0, 0.0, 0.0),
    }[name]


def test_tiny_run_writes_config_metrics_and_loadable_export(tiny_shards, tmp_path):
    out = tmp_path / "run"
    cfg = load_config(Config, _tiny_args(tiny_shards, out, "sampler.steps=7", "sampler.guidance_scale=1"))
    result = train(cfg)
    assert result.run_dir == out and result.num_steps == 3
    # The resolved config, loadable again, equals what ran.
    assert load_config(Config, ["--config", str(out / "config.yaml")]) == cfg
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3]
    for r in records:
        assert all(torch.isfinite(torch.tensor(r[k])) for k in ("loss", "loss_fm", "loss_disentangle", "grad_norm"))
    assert records[0]["disentangle_applied"] == 1 and records[1]["disentangle_applied"] == 0
    exported = json.loads((result.export_dir / "config.json").read_text())
    assert exported["training"]["num_steps"] == 3
    # The clip it was trained at, which translate and evaluate compare theirs with (data/fitness.py).
    assert exported["trained_clip"] == dict(num_frames=5, height=32, width=32, fps=15.0)
    # The run's sampler settings are the export's defaults, which inference.load and evaluation.evaluate use.
    assert exported["sampler"]["steps"] == 7 and exported["sampler"]["guidance_scale"] == 1.0
    assert exported["sampler"]["scheduler"] == "unipc" and exported["sampler"]["shift"] == 3.0
    model, club, frozen = load_exported(result.export_dir)
    assert any(a.gate.item() != 0 for a in model.cond_attn)


def test_data_that_does_not_match_the_config_is_refused(tiny_shards, tmp_path, capsys):
    # 5-frame clips cannot give 9-frame training clips: every sample is bad, and the run stops saying why.
    with pytest.raises(SystemExit) as exc:
        main(_tiny_args(tiny_shards, tmp_path / "run", "data.num_frames=9"))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: ") and "a clip needs 9" in err


@pytest.mark.slow
def test_accelerate_launch_single_process(tiny_shards, tmp_path):
    out = tmp_path / "run"
    accelerate = Path(sys.executable).with_name("accelerate")
    result = subprocess.run(
        [str(accelerate), "launch", "--config_file", "launch/accelerate/single.yaml", "train/main.py",
         *_tiny_args(tiny_shards, out, "train.max_steps=2")],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"run directory: {out}" in result.stdout
    assert f"exported weights: {out / 'export'}" in result.stdout
    assert yaml.safe_load((out / "config.yaml").read_text())["train"]["max_steps"] == 2
    assert (out / "export" / "model.safetensors").is_file()
