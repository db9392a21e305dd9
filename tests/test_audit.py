"""bench.audit: what its dispatch mode counts (FLOPs by dtype, exceptions, upcasts, host syncs), and one audited
training step of the tiny preset in bf16: one host sync (the step's finite check), no dtype-mismatch warning."""

from __future__ import annotations

import torch

from bench import audit as A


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
        opt.step()  # AdamW's step counters: host tensors on CUDA too, not counted
    assert mode.flops[("mm", "fp32")] == mode.flops[("mm", "bf16")] == 2 * 8 * 16 * 4
    assert mode.heavy_share() == 0.5 and len(mode.exceptions) == 1
    assert sum(mode.upcasts.values()) == 8 * 16
    kinds = sorted(what for what, _ in mode.syncs)
    assert kinds == [".item() / bool() / float() of a tensor", "indexing by a boolean mask (data-dependent shape)"]
    assert sum(mode.host_only.values()) >= 1


def test_one_audited_bf16_step_of_the_tiny_preset(capsys):
    assert A.main(["--preset", "tiny", "--frames", "5", "--height", "32", "--width", "32", "--batch", "2"]) == 0
    out = capsys.readouterr().out
    assert "host synchronisations the step would make on CUDA: 1\n  1 x .item()" in out
    assert "train/step.py" in out.split("host synchronisations")[1].splitlines()[1]  # the step's finite check
    assert "warnings in the audited step: 0" in out
    assert "in bf16: " in out and "not in bf16" in out and "model/club.py" in out  # the estimator: float32 on purpose
