"""The benchmark scripts run on CPU at tiny shapes and print their table (figures themselves are not tested)."""

from __future__ import annotations

import pytest

from bench import train as bench_train


@pytest.mark.parametrize("checkpointing", ["none", "selective"])
def test_training_step_benchmark_prints_its_table(capsys, checkpointing):
    bench_train.main(["--preset", "tiny", "--frames", "5", "--height", "32", "--width", "32", "--batch", "1,2",
                      "--steps", "2", "--warmup", "1", "--checkpointing", checkpointing, "--no-data"])
    out = capsys.readouterr().out
    assert f"checkpointing {checkpointing}" in out
    rows = [line.split() for line in out.splitlines() if line.startswith("5x32x32")]
    assert [r[1] for r in rows] == ["1", "2"], out
    assert all(float(r[3]) > 0 and float(r[4]) > 0 for r in rows), out


def test_the_benchmark_times_the_trainers_own_step(monkeypatch, capsys, tiny_shards, tmp_path):
    """bench.train and the Trainer build their step with the same function and run the same TrainStep, with
    the config's club.estimator_steps (10 by default) estimator AdamW steps in each timed step."""
    from core.config import Config
    from core.config_io import load_config
    from train import setup
    from train.step import TrainStep
    from train.trainer import Trainer

    built, called = [], []
    real_build, real_call = setup.training_step, TrainStep.__call__

    def build(*args, **kwargs):
        built.append(real_build(*args, **kwargs))
        return built[-1]

    def call(self, batches, step):
        called.append(self)
        return real_call(self, batches, step)

    monkeypatch.setattr(setup, "training_step", build)
    monkeypatch.setattr(TrainStep, "__call__", call)
    for extra, estimator_steps in (([], 10), (["club.estimator_steps=3"], 3)):
        built.clear(), called.clear()
        bench_train.main(["--frames", "5", "--height", "32", "--width", "32", "--batch", "2", "--steps", "2",
                          "--warmup", "1", "--no-data", *extra])
        assert f"estimator steps {estimator_steps}" in capsys.readouterr().out
        assert len(built) == 1 and called == [built[0]] * 3  # warm-up + timed steps, all through TrainStep
        (adam,) = {int(s["step"]) for s in built[0].objective.opt.state.values()}
        assert adam == estimator_steps * 3

    built.clear()
    trainer = Trainer(load_config(Config, ["--config", "configs/demo.yaml", f"data.shards={tiny_shards}",
                                           "data.num_frames=5", "data.height=32", "data.width=32",
                                           f"train.output_dir={tmp_path / 'run'}"]))
    assert built == [trainer.stepper]
    trainer.train_step(iter(trainer.stream))
    assert called[-1] is trainer.stepper


def test_the_step_reads_the_real_stream_and_measures_its_data_wait(capsys):
    """--stream precomputed: batches come from data/stream.py over precomputed shards of the shape, and the row
    ends with the measured data-wait fraction (the step's own StepStats.data_wait_s over the timed time)."""
    bench_train.main(["--frames", "5", "--height", "32", "--width", "32", "--batch", "2", "--steps", "2",
                      "--warmup", "1", "--stream", "precomputed", "--no-data", "club.estimator_steps=1"])
    out = capsys.readouterr().out
    (row,) = [line for line in out.splitlines() if line.startswith("5x32x32")]
    assert row.endswith("(workers 0)") and 0 <= float(row.split()[-3].rstrip("%")) <= 100, out


def test_the_side_by_side_times_diffsynths_step_and_ours_in_one_process(capsys):
    """bench/diffsynth_step.py at a tiny shape (runs where diffsynth is installed: the device check's offline
    wheels, `make rehearse-device`; skipped in CI, which does not install it)."""
    pytest.importorskip("diffsynth")
    from bench import diffsynth_step

    diffsynth_step.main(["--frames", "5", "--height", "32", "--width", "32", "--batch", "1", "--steps", "1",
                         "--warmup", "1", "club.estimator_steps=1"])
    out = capsys.readouterr().out
    (row,) = [line.split() for line in out.splitlines() if line.startswith("5x32x32")]
    ours, theirs, ratio = float(row[2]), float(row[3]), float(row[4].rstrip("x"))
    assert ours > 0 and theirs > 0 and abs(ratio - theirs / ours) < 0.01 * ratio + 0.01, out


@pytest.mark.parametrize("args, words", [(["--steps", "0"], ["--steps", ">= 1"]),
                                         (["--batch", "1,0"], ["--batch", ">= 1"]), (["--batch", "-2"], ["--batch"]),
                                         (["--warmup", "-1"], ["--warmup", ">= 0"]),
                                         (["--frames", "16"], ["4k+1"]), (["data.fps=0"], ["data.fps", "> 0"])])
def test_bad_arguments_are_one_line_and_exit_2(args, words, capsys):
    from bench.train import main

    with pytest.raises(SystemExit) as exc:
        main(["--no-data", *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: python -m bench.train: ") and all(w in err[0] for w in words), \
        err


def test_a_variant_that_trains_nothing_exports_the_format_training_writes(tmp_path):
    """bench.fit's untrained export (the VACE baseline) records the configs its model was built from, as a trained
    run's export does, and loads as one."""
    import dataclasses

    from bench.fit import fit, resolve
    from checkpoints.export import load_exported, read_export_config

    cfg = resolve(["model.num_cond_tokens=3"], train_data=tmp_path / "no-data", run=tmp_path / "run", steps=1,
                  seed=0, frames=5, size=32, batch_size=2, resume=False)
    export = fit(cfg, trains=False, quiet=True)
    config = read_export_config(export)
    assert config["model"] == dataclasses.asdict(cfg.model) and config["club"] == dataclasses.asdict(cfg.club)
    assert config["sampler"] == dict(dataclasses.asdict(cfg.sampler), vace_scale=cfg.model.vace_scale)
    assert config["training"]["num_steps"] == 0 and load_exported(export)[0].cond_tokens.num_tokens == 3
