"""Distributed training on CPU (2 processes over gloo, the same FSDP2 code as the GPUs): exact resume,
preemption, resharding, FSDP2 vs one process. One process's loop: tests/test_trainer.py; checkpoints:
tests/test_checkpoint_state.py."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from checkpoints import state as ckpt
from checkpoints.export import load_exported
from checkpoints.export import main as export_main
from train.trainer import Trainer

from tests.helpers import STEPS, demo_args as _args, demo_config as _cfg
from tests.run_checks import ENV, assert_same_run, keys, train_command, worker_pids

ROOT = Path(__file__).resolve().parents[1]


_command = train_command


def _launch(nproc: int, args: list[str], timeout: int = 300) -> subprocess.CompletedProcess:
    result = subprocess.run(_command(nproc, args), cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=ENV)
    if result.returncode != 0:  # pytest cuts long messages: the lines that say why come first
        why = [line for line in result.stderr.splitlines()
               if any(w in line
                      for w in ("Error", "error:", "terminate", "what()", "Signal", "Traceback", "Exception"))]
        pytest.fail(f"launch exited {result.returncode}: " + " | ".join(why[:12]) + "\n--- stderr tail ---\n"
                    + result.stderr[-3000:] + "\n--- stdout tail ---\n" + result.stdout[-1000:])
    return result


@pytest.fixture(scope="module")
def reference(tiny_shards, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reference") / "run"
    _launch(2, _args(tiny_shards, out))
    return out


@pytest.mark.multiprocess
@pytest.mark.slow
@pytest.mark.parametrize("stop", [3, 4], ids=["epoch-boundary", "mid-epoch"])
def test_stopped_and_resumed_run_is_bit_identical(reference, tiny_shards, tmp_path, stop):
    out = tmp_path / "run"
    first = _launch(2, _args(tiny_shards, out, f"train.stop_after_steps={stop}"))
    assert f"stopped at step {stop}" in first.stdout
    assert json.loads((out / "preempted.json").read_text())["step"] == stop
    assert not (out / "export").exists()
    second = _launch(2, _args(tiny_shards, out))  # train.resume=auto, in fresh processes
    assert f"resumed from {ckpt.step_dir(out, stop)} at step {stop}" in second.stdout
    assert not (out / "preempted.json").exists()
    assert_same_run(reference, out, STEPS)


@pytest.mark.multiprocess
@pytest.mark.slow
def test_sigusr1_saves_at_the_next_step_and_resume_matches(reference, tiny_shards, tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen(_command(2, _args(tiny_shards, out)), cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    metrics = out / "metrics.jsonl"
    deadline = time.time() + 240
    while time.time() < deadline and not (metrics.exists() and metrics.read_text().strip()):
        time.sleep(0.05)
    workers = worker_pids(proc.pid)
    assert len(workers) == 2, workers
    for pid in workers:
        os.kill(pid, signal.SIGUSR1)
    stdout, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 0, stderr[-4000:]
    stopped = json.loads((out / "preempted.json").read_text())
    assert 1 <= stopped["step"] < STEPS and "signal" in stopped["reason"], stdout[-2000:]
    assert ckpt.complete_checkpoints(out)[-1].step == stopped["step"]
    _launch(2, _args(tiny_shards, out))
    assert_same_run(reference, out, STEPS)


@pytest.mark.multiprocess
@pytest.mark.slow
@pytest.mark.parametrize("before, after", [(2, 1), (1, 2)])
def test_checkpoint_resumes_on_another_number_of_processes(tiny_shards, tmp_path, before, after):
    out = tmp_path / "run"
    _launch(before, _args(tiny_shards, out, "train.max_steps=5", "train.stop_after_steps=3"))
    result = _launch(after, _args(tiny_shards, out, "train.max_steps=5"))  # the cosine's horizon kept
    assert "resumed from" in result.stdout and "exported weights" in result.stdout
    steps = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5]  # one numbering: the step after which its checkpoint is named
    weights = load_file(out / "export" / "model.safetensors")
    assert all(torch.isfinite(v).all() for v in weights.values())


# ----------------------------------------------------------------------------- in-process (one rank)


FSDP_SCRIPT = """
import json, sys, torch
from core.config import Config
from core.config_io import load_config
from train.trainer import Trainer
from core import distributed as du
args, out = json.loads(sys.argv[1]), sys.argv[2]
trainer = Trainer(load_config(Config, args))
batches = torch.load(out + "/batches.pt", weights_only=False)
r, w = du.rank(), du.world_size()
losses = []
for batch in batches:
    n = len(batch["key"]) // w
    local = {k: (v[r * n:(r + 1) * n] if hasattr(v, "__getitem__") else v) for k, v in batch.items()}
    m = trainer.train_step(iter([local]))
    trainer.step += 1
    losses.append(du.mean_across_ranks({k: m[k] for k in ("loss", "loss_fm", "loss_task_contrast",
                                                          "loss_emb_contrast", "loss_disentangle", "grad_norm")},
                                       trainer.device))
if r == 0:
    json.dump(losses, open(out + f"/losses-{w}.json", "w"))
du.shutdown()
"""


@pytest.mark.multiprocess
@pytest.mark.slow
def test_fsdp_and_single_process_agree_on_the_first_steps(tiny_shards, tmp_path):
    """The same global batches (4 clips, split 2 + 2 over two processes): fp32 on CPU, so the first steps'
    losses agree to 1e-5 relative or 1e-5 absolute (FSDP2 sums gradients in another order; the CLUB bound is
    a difference of two sums of ~30, so its absolute error is what is bounded; bf16 on GPUs would need ~1e-2)."""
    from data.stream import ShardStream

    stream = ShardStream(str(tiny_shards), batch_size=4, seed=0, num_frames=5, height=32, width=32)
    it = iter(stream)
    torch.save([next(it) for _ in range(3)], tmp_path / "batches.pt")
    # The two-process side also recomputes every block in backward (activation checkpointing under FSDP2).
    args = _args(tiny_shards, tmp_path / "run", "data.batch_size=2", "model.activation_checkpointing=full")
    torchrun = str(Path(sys.executable).with_name("torchrun"))
    _checked([torchrun, "--standalone", "--nproc_per_node", "2", str(_script(tmp_path)), json.dumps(args),
              str(tmp_path)])
    single = _args(tiny_shards, tmp_path / "run1", "data.batch_size=4", "train.device=cpu")
    _checked([sys.executable, str(_script(tmp_path)), json.dumps(single), str(tmp_path)])
    two = json.loads((tmp_path / "losses-2.json").read_text())
    one = json.loads((tmp_path / "losses-1.json").read_text())
    assert len(two) == len(one) == 3
    for a, b in zip(two, one):
        for k in a:
            assert a[k] == pytest.approx(b[k], rel=1e-5, abs=1e-5), (k, a, b)


GRAD_SCRIPT = """
import sys, torch
from core.config import Config
from core.config_io import load_config
from train.trainer import Trainer
from core import distributed as du
import json
args, out = json.loads(sys.argv[1]), sys.argv[2]
trainer = Trainer(load_config(Config, args))
batch = torch.load(out + "/batches.pt", weights_only=False)[0]
r, w = du.rank(), du.world_size()
n = len(batch["key"]) // w
local = {k: (v[r * n:(r + 1) * n] if hasattr(v, "__getitem__") else v) for k, v in batch.items()}
grads = {}
step = trainer.stepper.opt.step
def recording_step(*a, **kw):  # the gradients the optimizer is about to apply, whole (FSDP2 shards them)
    for name, p in trainer.model.trainable_named_parameters():
        g = p.grad.full_tensor() if hasattr(p.grad, "full_tensor") else p.grad
        grads[name.replace("_checkpoint_wrapped_module.", "")] = g.detach().clone()
    return step(*a, **kw)
trainer.stepper.opt.step = recording_step
trainer.train_step(iter([local]))
if r == 0:
    torch.save(grads, out + f"/grads-{w}.pt")
du.shutdown()
"""


@pytest.mark.multiprocess
@pytest.mark.slow
def test_fsdp2_gradients_equal_one_process_gradients_and_it_warns_of_no_view(tiny_shards, tmp_path):
    """One step's gradients of every trainable parameter, the same global batch of 4 clips split 2 + 2 over two
    FSDP2 processes (with the L_disentangle step, the contrasts gathered over the ranks) and whole in one process:
    equal to 1e-4 of each tensor's largest gradient (fp32 on CPU: FSDP2 reduces in another order). And FSDP2's
    warning that a wrapped module returned a view tensor (an in-place op on it would skip the all-gather) is
    not printed: the adapter blocks and the model return fresh tensors."""
    from data.stream import ShardStream

    stream = ShardStream(str(tiny_shards), batch_size=4, seed=0, num_frames=5, height=32, width=32)
    torch.save([next(iter(stream))], tmp_path / "batches.pt")
    script = tmp_path / "fsdp_grads.py"
    script.write_text(GRAD_SCRIPT)
    args = _args(tiny_shards, tmp_path / "run", "data.batch_size=2", "model.activation_checkpointing=full")
    torchrun = str(Path(sys.executable).with_name("torchrun"))
    two = _checked([torchrun, "--standalone", "--nproc_per_node", "2", str(script), json.dumps(args), str(tmp_path)],
                   PYTHONWARNINGS="default")
    assert "returned a view tensor" not in two.stderr, two.stderr[-3000:]
    _checked([sys.executable, str(script), json.dumps(_args(tiny_shards, tmp_path / "run1", "data.batch_size=4",
                                                            "train.device=cpu")), str(tmp_path)])
    sharded, whole = torch.load(tmp_path / "grads-2.pt"), torch.load(tmp_path / "grads-1.pt")
    assert sharded.keys() == whole.keys() and len(whole) > 10
    for name, g in whole.items():
        scale = float(g.abs().max())
        assert float((sharded[name] - g).abs().max()) <= 1e-4 * max(scale, 1e-8), name
    assert any(float(g.abs().max()) > 0 for name, g in whole.items() if "cond_tokens" in name or "encoder" in name)


def _checked(cmd: list[str], **env: str) -> subprocess.CompletedProcess:
    result = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300,
                            env=dict(ENV, PYTHONPATH=str(ROOT), **env))
    assert result.returncode == 0, (result.stdout[-2000:], result.stderr[-4000:])
    return result


def _script(tmp_path: Path) -> Path:
    path = tmp_path / "fsdp_losses.py"
    path.write_text(FSDP_SCRIPT)
    return path


def test_export_from_checkpoint_and_load_exported_prediction(tiny_shards, tmp_path):
    out = tmp_path / "run"
    trainer = Trainer(_cfg(tiny_shards, out, "train.max_steps=3"))
    result = trainer.run()
    assert export_main([str(out), "--out", str(tmp_path / "from-ckpt")]) == 0
    a, b = load_file(result.export_dir / "model.safetensors"), load_file(tmp_path / "from-ckpt" / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    model, _, frozen = load_exported(tmp_path / "from-ckpt")
    batch = next(iter(trainer.stream))

    inputs = frozen.inputs(batch, torch.device("cpu"))
    latents = inputs.pop("latents")
    t = torch.full((latents.shape[0],), 500.0)
    with torch.no_grad():
        ours = model.eval()(latents=latents, timestep=t, **inputs).pred
        trained = trainer.model.eval()(latents=latents, timestep=t, **inputs).pred
    assert torch.equal(ours, trained)


@pytest.mark.multiprocess
@pytest.mark.slow
def test_async_checkpoints_resume_exactly(reference, tiny_shards, tmp_path):
    out = tmp_path / "run"
    _launch(2, _args(tiny_shards, out, "checkpoint.every_steps=2", "checkpoint.async_save=true",
                     "checkpoint.keep=3", "train.stop_after_steps=5"))
    assert [f.step for f in ckpt.complete_checkpoints(out)] == [2, 4, 5]
    assert (ckpt.step_dir(out, 4) / "config.yaml").is_file()
    _launch(2, _args(tiny_shards, out, "checkpoint.every_steps=2", "checkpoint.async_save=true"))
    assert_same_run(reference, out, STEPS)


def _torchrun(nproc: int, args: list[str]) -> subprocess.CompletedProcess:
    torchrun = str(Path(sys.executable).with_name("torchrun"))
    result = subprocess.run([torchrun, "--standalone", "--nproc_per_node", str(nproc), "train/main.py", *args],
                            cwd=ROOT, capture_output=True, text=True, timeout=300, env=ENV)
    assert result.returncode == 0, (result.stdout[-2000:], result.stderr[-4000:])
    return result


@pytest.mark.multiprocess
@pytest.mark.slow
def test_deepspeed_zero2_stop_and_resume_is_bit_identical(tiny_shards, tmp_path):
    """ZeRO-2 on 2 CPU processes (plain torchrun: accelerate's DeepSpeed launch checks batch sizes against
    one process on CPU); the export CLI reads its checkpoints too."""
    ds = ["train.parallelism=deepspeed", "train.max_steps=4"]
    # The uninterrupted run also leaves its step-2 checkpoint, which a second launch continues in a new directory
    # (two launches instead of three: each costs DeepSpeed's start-up).
    _torchrun(2, _args(tiny_shards, tmp_path / "ref", *ds, "checkpoint.every_steps=2", "checkpoint.keep=3"))
    stopped = ckpt.step_dir(tmp_path / "ref", 2)
    assert (stopped / "deepspeed").is_dir()
    second = _torchrun(2, _args(tiny_shards, tmp_path / "res", *ds, f"train.resume={stopped}"))
    assert "resumed from" in second.stdout
    for name in ("model.safetensors", "club.safetensors"):
        a, b = load_file(tmp_path / "ref" / "export" / name), load_file(tmp_path / "res" / "export" / name)
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name
    assert {rank: records[2:] for rank, records in keys(tmp_path / "ref").items()} == keys(tmp_path / "res")
    assert export_main([str(tmp_path / "res"), "--out", str(tmp_path / "from-ckpt")]) == 0
    a, b = (load_file(tmp_path / "res" / "export" / "model.safetensors"),
            load_file(tmp_path / "from-ckpt" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.multiprocess
@pytest.mark.slow
def test_validation_over_a_set_that_does_not_divide_across_ranks(tiny_shards, counterpart_shards, tmp_path):
    """5 held-out clips with counterparts over 2 ranks: rank 0 swaps clips 0 and 2 (human_hand) to clip 4's z_emb
    (gripper_grey) and compares them with their gripper_grey counterparts; rank 1's clips are all human_hand, so
    its swaps are uncounted: the ranks still make the same model calls (no hang under FSDP2)."""
    out = tmp_path / "run"
    _launch(2, _args(tiny_shards, out, f"eval.shards={counterpart_shards}", "eval.every_steps=2", "eval.max_clips=5",
                     "eval.steps=2", "train.max_steps=2"))
    val = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if "val_psnr" in line]
    assert len(val) == 1 and val[0]["val_clips"] == 5  # 3 + 2 real clips; rank 1 padded, no hang
    assert val[0]["val_cond_ratio"] > 0 and "val_swap_inside_mask" in val[0]  # swaps on both ranks, no hang
    v = val[0]
    assert v["val_transfer_clips"] == 2 and 0 < v["val_transfer_psnr"] < 100 and 0 < v["val_transfer_agent_psnr"] < 100
    assert -1 <= v["val_transfer_agent_ssim"] <= 1
