"""bench.audit: what its dispatch mode counts (FLOPs by dtype, exceptions, upcasts, host syncs), one audited
training step of the tiny preset in bf16: one host sync (the step's agreement), no dtype-mismatch warning; and one
iteration of the trainer's loop on two gloo processes: one host sync on each step there too."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from bench import audit as A
from tests.run_checks import ENV, free_port

ROOT = Path(__file__).resolve().parents[1]


def test_the_mode_counts_flops_by_dtype_upcasts_and_syncs():
    a, b = torch.randn(8, 16), torch.randn(16, 4)
    params = [torch.nn.Parameter(torch.randn(3))]
    opt = torch.optim.AdamW(params)
    params[0].grad = torch.ones(3)
    mode = A.Audit()
    with mode:
        a @ b  # fp32: an exception
        a.bfloat16() @ b.bfloat16()
        a.bfloat16().float()  # an upcast of 128 elements
        float(a.sum())  # a host sync
        a[a[:, 0] > 0]  # a data-dependent shape
        a.sum(0).tolist()  # a read without an aten op (a copy to the host on CUDA)
        opt.step()  # AdamW's step counters: host tensors on CUDA too, not counted
    assert mode.flops[("mm", "fp32")] == mode.flops[("mm", "bf16")] == 2 * 8 * 16 * 4
    assert mode.heavy_share() == 0.5 and len(mode.exceptions) == 1
    assert sum(mode.upcasts.values()) == 8 * 16
    kinds = sorted(what for what, _ in mode.syncs)
    assert kinds == [".item() / bool() / float() of a tensor", ".tolist() of a tensor (a copy to the host on CUDA)",
                     "indexing by a boolean mask (data-dependent shape)"]
    assert torch.Tensor.tolist(a[0, :1]) == [float(a[0, 0])]  # restored after the audit
    assert sum(mode.host_only.values()) >= 1


def test_one_audited_bf16_step_of_the_tiny_preset(capsys):
    assert A.main(["--preset", "tiny", "--frames", "5", "--height", "32", "--width", "32", "--batch", "2"]) == 0
    out = capsys.readouterr().out
    assert "host synchronisations the step would make on CUDA: 1\n  1 x .tolist() of a tensor" in out
    assert "core/distributed.py" in out.split("host synchronisations")[1].splitlines()[1]  # the step's agreement
    assert "warnings in the audited step: 0" in out
    assert "in bf16: " in out and "not in bf16" in out and "model/club.py" in out  # the estimator: float32 on purpose


@pytest.mark.slow
@pytest.mark.multiprocess
def test_one_iteration_of_the_loop_on_two_processes_makes_one_host_sync(tmp_path):
    """The loop around the step (its flags, the logged metrics averaged over the ranks, peak memory, the gates) adds no
    sync of its own: on 2 gloo ranks, a logging step makes exactly the agreement's one read."""
    torchrun = str(Path(sys.executable).with_name("torchrun"))
    done = subprocess.run([torchrun, "--nproc_per_node", "2", "--master_port", str(free_port()), "-m", "bench.audit",
                           "--loop", "--frames", "5", "--height", "32", "--width", "32", "--batch", "2", "--out",
                           str(tmp_path)], cwd=ROOT, env=dict(ENV, PYTHONPATH=str(ROOT)), capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    out = done.stdout
    assert "audit of one iteration of the training loop on rank 0 of 2 processes" in out, out[-3000:]
    syncs = out.split("host synchronisations the step would make on CUDA: ")[1].splitlines()
    assert syncs[0] == "1" and "core/distributed.py" in syncs[1] and "agree" in syncs[1], out[-3000:]
