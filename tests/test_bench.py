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
