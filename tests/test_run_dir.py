"""The run directory as users treat it: one writer at a time, moved between file systems, named by a relative
path, continued from a checkpoint into a new directory, interrupted with Ctrl-C."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from checkpoints import state as ckpt
from core.config import Config
from core.config_io import load_config
from core.lock import Busy, FolderLock
from train.trainer import Trainer

from tests.run_checks import assert_same_run, final_state, keys

ROOT = Path(__file__).resolve().parents[1]
STEPS = 6
ENV = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore", PYTHONPATH=str(ROOT))


def _args(shards, out, *extra) -> list[str]:
    return ["--config", str(ROOT / "configs" / "demo.yaml"), f"data.shards={shards}", "data.num_frames=5",
            "data.height=32", "data.width=32", "data.batch_size=2", f"train.max_steps={STEPS}", "logging.every=1",
            "logging.progress=false", "train.record_keys=true", "optim.lr=1e-3", f"train.output_dir={out}", *extra]


def _run(shards, out, *extra) -> Trainer:
    trainer = Trainer(load_config(Config, _args(shards, out, *extra)))
    trainer.run()
    return trainer


@pytest.fixture(scope="module")
def reference(tiny_shards, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reference") / "run"
    _run(tiny_shards, out)
    return out


# ----------------------------------------------------------------------------- the lock


def test_a_folder_lock_has_one_holder_and_names_it(tmp_path):
    first = FolderLock(tmp_path).acquire()
    with pytest.raises(Busy, match=rf"host {os.uname().nodename}, PID {os.getpid()}, started 20"):
        FolderLock(tmp_path).acquire()
    first.release()
    with FolderLock(tmp_path):  # free again
        pass


def test_a_lock_whose_holder_died_is_free(tmp_path):
    """What a requeued SLURM job meets: the first attempt killed outright, its record left in the file."""
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from core.lock import FolderLock; "
                               f"lock = FolderLock({str(tmp_path)!r}).acquire(); print('held', flush=True); "
                               "time.sleep(60)"],
                              cwd=ROOT, env=ENV, stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(Busy, match=f"PID {holder.pid}"):
        FolderLock(tmp_path).acquire()
    holder.kill()
    holder.wait()
    lock = FolderLock(tmp_path).acquire()
    assert json.loads((tmp_path / "run.lock").read_text())["pid"] == os.getpid()
    lock.release()


@pytest.mark.slow
def test_a_second_run_into_a_busy_directory_is_refused_and_the_first_is_untouched(tiny_shards, tmp_path):
    out = tmp_path / "run"
    first = subprocess.Popen([sys.executable, "train/main.py", *_args(tiny_shards, out, "train.max_steps=400")],
                             cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = out / "metrics.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (metrics.exists() and metrics.read_text().strip()):
        time.sleep(0.05)
    second = subprocess.run([sys.executable, "train/main.py", *_args(tiny_shards, out, "train.max_steps=400")],
                            cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)
    assert first.poll() is None, "the first run ended before the second was refused"
    assert second.returncode == 2 and "Traceback" not in second.stderr
    err = second.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: train.output_dir: {out} is in use by another run (host ")
    assert f"PID {first.pid}, started " in err[0], err
    first.send_signal(signal.SIGTERM)  # stop the first run early: it saves at the step boundary
    stdout, stderr = first.communicate(timeout=120)
    assert first.returncode == 0, stderr[-3000:]
    steps = [json.loads(line)["step"] for line in metrics.read_text().splitlines()]
    stopped = ckpt.complete_checkpoints(out)[-1].step
    assert steps == list(range(1, stopped + 1)), "the first run's records hold each of its steps once"
    # The holder is gone: the same command (a requeued job) takes the directory over and resumes.
    again = subprocess.run([sys.executable, "train/main.py", *_args(tiny_shards, out, "train.max_steps=400",
                                                                    "train.stop_after_steps=1")],
                           cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and f"resumed from {ckpt.step_dir(out, stopped)}" in again.stdout, again.stderr[-3000:]


# ----------------------------------------------------------------------------- where the run sits


@pytest.mark.slow
def test_a_moved_run_resumes_bit_identically(reference, tiny_shards, tmp_path):
    scratch, project = tmp_path / "scratch" / "run", tmp_path / "project" / "run"
    _run(tiny_shards, scratch, "train.stop_after_steps=3")
    project.parent.mkdir()
    shutil.move(scratch, project)
    trainer = _run(tiny_shards, project)
    assert trainer.step == STEPS
    assert_same_run(reference, project, STEPS)


@pytest.mark.slow
def test_a_run_resumes_through_a_relative_path(reference, tiny_shards, tmp_path, monkeypatch):
    _run(tiny_shards, tmp_path / "run", "train.stop_after_steps=2")
    monkeypatch.chdir(tmp_path)
    trainer = _run(tiny_shards, "run")
    assert trainer.run_dir == Path("run") and trainer.step == STEPS
    assert_same_run(reference, tmp_path / "run", STEPS)


@pytest.mark.slow
def test_a_checkpoint_continues_into_a_new_directory(reference, tiny_shards, tmp_path, capsys):
    old, new = tmp_path / "old", tmp_path / "new"
    _run(tiny_shards, old, "train.stop_after_steps=3")
    seed = ckpt.step_dir(old, 3)
    before = sorted(p.relative_to(old) for p in old.rglob("*"))
    _run(tiny_shards, new, f"train.resume={seed}")
    assert f"resumed from {seed} at step 3 into a new run directory, {new}" in capsys.readouterr().out
    # The new run's state is the uninterrupted run's; its records are its own steps; the old run is as it was.
    ref, ours = final_state(reference, STEPS), final_state(new, STEPS)
    assert all(ref[k].equal(ours[k]) for k in ref)
    assert keys(new)[0] == keys(reference)[0][3:]
    assert [json.loads(line)["step"] for line in (new / "metrics.jsonl").read_text().splitlines()] == [4, 5, 6]
    assert sorted(p.relative_to(old) for p in old.rglob("*")) == before
    # The seed is recorded in the new run's checkpoints and export.
    assert ckpt.read_meta(ckpt.step_dir(new, STEPS))["seeded_from"] == str(seed.resolve())
    assert json.loads((new / "export" / "config.json").read_text())["training"]["seeded_from"] == str(seed.resolve())
    # The same command again (a requeued job) continues the new run from its own checkpoints.
    trainer = Trainer(load_config(Config, _args(tiny_shards, new, f"train.resume={seed}", "train.max_steps=7")))
    assert trainer.step == STEPS
    trainer.close()
    # A directory holding another run's checkpoints is not seeded.
    with pytest.raises(Exception, match="holds checkpoints already"):
        Trainer(load_config(Config, _args(tiny_shards, reference, f"train.resume={seed}")))


def test_a_refused_checkpoint_says_what_differs_and_the_advice_works(tiny_shards, tmp_path):
    out = tmp_path / "run"
    _run(tiny_shards, out, "train.stop_after_steps=2")
    with pytest.raises(ckpt.CheckpointError) as exc:
        Trainer(load_config(Config, _args(tiny_shards, out, "loss.lambda_emb=0.25")))
    message = str(exc.value)
    assert "it differs in loss.lambda_emb (0.25 here, 0.5 there): set them back" in message
    assert "another, empty train.output_dir" in message
    _run(tiny_shards, tmp_path / "another", "loss.lambda_emb=0.25", "train.max_steps=1")  # the advice works


def test_a_cosine_run_resumes_only_with_its_horizon_and_then_equals_the_uninterrupted_run(tiny_shards, tmp_path):
    """train.max_steps is the cosine schedule's horizon: a resumed run that moves it is refused, naming the key and
    why; with it kept (stopping early with train.stop_after_steps) the resumed run is the uninterrupted one."""
    cosine = ("optim.schedule=cosine", "optim.warmup_steps=1")
    _run(tiny_shards, tmp_path / "ref", *cosine)
    out = tmp_path / "run"
    _run(tiny_shards, out, *cosine, "train.stop_after_steps=2")
    with pytest.raises(ckpt.CheckpointError) as exc:
        Trainer(load_config(Config, _args(tiny_shards, out, *cosine, f"train.max_steps={2 * STEPS}")))
    assert len(str(exc.value).splitlines()) == 1
    assert (f"it differs in train.max_steps ({2 * STEPS} here, {STEPS} there; the horizon of optim.schedule=cosine: "
            "the learning rates from here on would not be the uninterrupted run's") in str(exc.value)
    _run(tiny_shards, out, *cosine)
    assert_same_run(tmp_path / "ref", out, STEPS)


def test_a_checkpoint_from_before_a_key_resumes_with_the_value_that_behaves_as_it_did(tiny_shards, tmp_path):
    """A checkpoint written before club.margin existed (config.yaml without it) resumes with club.margin=0, the
    old behaviour (core.config.PREDATING); with the default the refusal says which value continues it."""
    out = tmp_path / "run"
    _run(tiny_shards, out, "train.stop_after_steps=2", "club.margin=0")
    path = ckpt.step_dir(out, 2)
    config = yaml.safe_load((path / "config.yaml").read_text())
    del config["club"]["margin"]
    (path / "config.yaml").write_text(yaml.safe_dump(config))
    with pytest.raises(ckpt.CheckpointError) as exc:
        Trainer(load_config(Config, _args(tiny_shards, out)))
    assert "club.margin (0.2 here; the checkpoint predates the key; club.margin=0.0 behaves as it did)" in \
        str(exc.value)
    trainer = Trainer(load_config(Config, _args(tiny_shards, out, "club.margin=0")))
    assert trainer.step == 2
    trainer.close()


# ----------------------------------------------------------------------------- Ctrl-C


def _popen(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "train/main.py", *args], cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _interrupt(proc: subprocess.Popen, metrics: Path, times: int) -> tuple[str, str]:
    deadline = time.time() + 120
    while time.time() < deadline and not (metrics.exists() and len(metrics.read_text().splitlines()) >= 2):
        time.sleep(0.05)
    for _ in range(times):
        proc.send_signal(signal.SIGINT)
        time.sleep(0.2)
    return proc.communicate(timeout=120)


@pytest.mark.slow
def test_ctrl_c_saves_exits_130_and_the_resumed_run_equals_an_uninterrupted_one(tiny_shards, tmp_path):
    steps = "train.max_steps=12"
    ref = subprocess.run([sys.executable, "train/main.py", *_args(tiny_shards, tmp_path / "ref", steps)], cwd=ROOT,
                         env=ENV, capture_output=True, text=True, timeout=300)
    assert ref.returncode == 0, ref.stderr[-3000:]
    out = tmp_path / "run"
    proc = _popen(_args(tiny_shards, out, steps))
    stdout, stderr = _interrupt(proc, out / "metrics.jsonl", 1)
    assert proc.returncode == 130 and "Traceback" not in stderr, stderr[-3000:]
    stopped = ckpt.complete_checkpoints(out)[-1]
    assert 1 <= stopped.step < 12
    assert stdout.strip().splitlines()[-1] == (f"stopped at step {stopped.step}; resume with the same command "
                                               f"(train.resume=auto): {stopped.path}")
    assert stderr.strip().splitlines() == ["interrupted: saving a checkpoint at the next step boundary, then "
                                           "stopping (Ctrl-C again to stop at once)"]
    resumed = subprocess.run([sys.executable, "train/main.py", *_args(tiny_shards, out, steps)], cwd=ROOT, env=ENV,
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert_same_run(tmp_path / "ref", out, 12)


@pytest.mark.slow
def test_a_second_ctrl_c_stops_at_once_naming_the_last_complete_checkpoint(tiny_shards, tmp_path):
    out = tmp_path / "run"
    proc = _popen(_args(tiny_shards, out, "train.max_steps=400", "checkpoint.every_steps=1", "checkpoint.keep=400"))
    stdout, stderr = _interrupt(proc, out / "metrics.jsonl", 2)
    assert proc.returncode == 130 and "Traceback" not in stderr, stderr[-3000:]
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("interrupted again: stopped at once; last complete checkpoint: "), stderr
    named = Path(last.split("checkpoint: ")[1].split(" (resume")[0])
    assert ckpt.is_complete(named) and named == ckpt.complete_checkpoints(out)[-1].path


# ----------------------------------------------------------------------------- no silent no-ops, no leftovers


def _snapshot(run: Path) -> dict[str, tuple[bytes, int]]:
    """Every file of a run directory (bytes, mtime), the lock aside (taking it records the holder)."""
    return {str(p.relative_to(run)): (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(run.rglob("*"))
            if p.is_file() and p.name != "run.lock"}


def _main(capsys, args) -> tuple[int, str, list[str]]:
    """(exit status, stdout, stderr lines) of train/main.py's main, in process."""
    from train.main import main

    capsys.readouterr()
    try:
        main(args)
        code = 0
    except SystemExit as exc:
        code = exc.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err.strip().splitlines()


def test_a_finished_run_relaunched_trains_nothing_and_rewrites_nothing(reference, tiny_shards, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(reference, run)
    before = _snapshot(run)
    code, out, err = _main(capsys, _args(tiny_shards, run))
    assert code == 0 and err == [], err
    assert out.strip().splitlines()[-1] == (f"{run}: finished at step {STEPS} (train.max_steps {STEPS}): nothing to "
                                            f"train, nothing rewritten; exported weights: {run / 'export'} (raise "
                                            "train.max_steps to train on)")
    assert _snapshot(run) == before
    from train.trainer import train

    result = train(load_config(Config, _args(tiny_shards, run)))  # the library call: the export as it stands
    assert result.nothing_to_train.startswith(f"{run}: finished") and result.export_dir == run / "export"
    assert result.num_steps == STEPS and _snapshot(run) == before
    # Below the checkpoint's step: refused, nothing rewritten either (the export keeps its hash and world size).
    code, out, err = _main(capsys, _args(tiny_shards, run, "train.max_steps=4"))
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith(f"error: train.max_steps: 4, but {ckpt.step_dir(run, STEPS)} is at step {STEPS}: "
                             "nothing to train and a run does not go back")
    assert _snapshot(run) == before


def test_a_refused_run_leaves_its_run_directory_as_it_found_it(tiny_shards, tmp_path, capsys, read_only_dir):
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "shard-000000.tar").write_text("a text file, renamed")
    code, out, err = _main(capsys, _args(damaged, tmp_path / "run"))
    assert code == 2 and len(err) == 1 and err[0].startswith("error: "), err
    assert not (tmp_path / "run").exists()  # neither config.yaml nor run.lock
    existing = tmp_path / "existing"
    existing.mkdir()
    code, out, err = _main(capsys, _args(tiny_shards, existing, "model.pretrained=/no/such/wan",
                                         "model.image_encoder=/no/such/clip"))
    assert code == 2 and "/no/such/wan" in err[-1] and list(existing.iterdir()) == [], err
    code, out, err = _main(capsys, _args(tiny_shards, read_only_dir / "run"))
    assert code == 1 and len(err) == 1 and err[0].startswith(f"error: {read_only_dir / 'run'}: "), err
    assert list(read_only_dir.iterdir()) == []


def test_a_checkpoint_that_cannot_be_written_leaves_the_previous_one_the_newest_and_says_why(tiny_shards, tmp_path,
                                                                                             capsys, monkeypatch):
    import errno

    out, saves = tmp_path / "run", []
    save = ckpt.dcp.save

    def full_at_the_second(state, checkpoint_id, **kw):
        saves.append(checkpoint_id)
        if len(saves) == 2:
            raise OSError(errno.ENOSPC, "No space left on device", f"{checkpoint_id}/__0_0.distcp")
        return save(state, checkpoint_id=checkpoint_id, **kw)

    monkeypatch.setattr(ckpt.dcp, "save", full_at_the_second)
    code, _, err = _main(capsys, _args(tiny_shards, out, "checkpoint.every_steps=1", "train.max_steps=3"))
    assert code == 1 and err[-1].startswith(f"error: checkpoint {ckpt.step_dir(out, 2)} could not be written ("
                                            f"{ckpt.step_dir(out, 2)}.tmp/dcp/__0_0.distcp: "
                                            "no space left on device"), err
    assert "; the newest complete checkpoint is still " + str(ckpt.step_dir(out, 1)) in err[-1]
    assert "free space there and resume with the same command" in err[-1] and not any("Traceback" in e for e in err)
    assert ckpt.latest_complete(out) == ckpt.step_dir(out, 1)
    assert sorted(p.name for p in ckpt.root(out).iterdir()) == ["latest", "step-00000001"]  # no step-*.tmp
