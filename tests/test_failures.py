"""A failing rank ends the whole job (core/watchdog.py): one kind of failure per test, on 2 gloo processes, each real
(a SIGKILL, a SIGSTOP, a read-only remount, a FIFO, unreadable or poisoned shards in one rank's own mount namespace).
Each asserts the bound, the exit status, the one `error:` line naming the rank and the cause, that the newest
complete checkpoint is still there, and that the run resumed from it equals an uninterrupted one (bit for bit).

The namespace tests start the two ranks as two "machines" (launch/slurm/node.sh, one process each), rank 1's inside
`unshare -m`, so that a file system can change under rank 1 alone, as on one node of a cluster; they need root.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import signal
import subprocess
import tarfile
import time
from pathlib import Path

import numpy as np
import pytest

from checkpoints import state as ckpt
from tests.run_checks import ENV, assert_same_run, free_port, train_command, worker_pids

ROOT = Path(__file__).resolve().parents[1]
STEPS = 8
pytestmark = [pytest.mark.slow, pytest.mark.multiprocess]
FAST = ("comm.train_timeout_s=10",)  # the bound these tests wait out; the stopped rank's test keeps the defaults


def _args(shards, out, *extra) -> list[str]:
    # data.chunk_size=2: a batch a chunk, so a rank opens a shard at every step (and meets a changed file at once).
    return ["--config", "configs/demo.yaml", f"data.shards={shards}", "data.num_frames=5", "data.height=32",
            "data.width=32", "data.batch_size=2", "data.chunk_size=2", f"train.max_steps={STEPS}", "logging.every=1",
            "club.main_every=2", "train.record_keys=true", "optim.lr=1e-3", "checkpoint.every_steps=2",
            "checkpoint.keep=3", f"train.output_dir={out}", *extra]


def _run(args: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    done = subprocess.run(train_command(2, args), cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stderr[-4000:]
    return done


@pytest.fixture(scope="module")
def reference(tiny_shards, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reference") / "run"
    _run(_args(tiny_shards, out))
    return out


def _wait(what: str, until, procs: list[subprocess.Popen], timeout: float = 240) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if until():
            return
        if any(p.poll() is not None for p in procs):
            raise AssertionError(f"the job ended before {what}")
        time.sleep(0.05)
    raise AssertionError(f"no {what} within {timeout} s")


def _checkpointed(out: Path, step: int):
    return lambda: ckpt.latest_complete(out) == ckpt.step_dir(out, step)


def _ended(procs: list[subprocess.Popen], since: float, bound: float, logs: list[Path]) -> tuple[float, str]:
    """Waits (up to twice the bound) for every launcher; returns (seconds since `since`, the job's error line)."""
    try:
        for p in procs:
            p.wait(timeout=max(1.0, since + 2 * bound - time.time()))
    except subprocess.TimeoutExpired:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
        raise AssertionError("the job did not end:\n" + "\n".join(log.read_text()[-3000:] for log in logs))
    elapsed = time.time() - since
    text = "\n".join(log.read_text(errors="replace") for log in logs)
    assert all(p.returncode != 0 for p in procs), ([p.returncode for p in procs], text[-3000:])
    assert "SIGABRT" not in text and "Signal 6 " not in text, text[-3000:]  # no rank aborted in its teardown
    lines = [line for line in text.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, (lines, text[-4000:])
    assert elapsed <= bound, f"ended {elapsed:.0f} s after the failure, bound {bound} s:\n{text[-2000:]}"
    return elapsed, lines[0]


def _resumes_to_the_reference(out: Path, reference: Path, shards, at: int) -> None:
    assert ckpt.latest_complete(out) == ckpt.step_dir(out, at)  # the newest complete checkpoint is intact
    done = _run(_args(shards, out))
    assert f"resumed from {ckpt.step_dir(out, at)} at step {at}" in done.stdout, done.stdout[-2000:]
    assert not (out / "failed.json").exists()
    assert_same_run(reference, out, STEPS)


# ----------------------------------------------------------------------------------------- one launcher
def _launch(args: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(train_command(2, args), cwd=ROOT, env=ENV, stdout=log.open("w"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def test_a_killed_rank_ends_the_job_at_once_and_the_run_resumes(reference, tiny_shards, tmp_path):
    out, log = tmp_path / "run", tmp_path / "job.log"
    job = _launch(_args(tiny_shards, out, *FAST), log)
    _wait("the step-2 checkpoint", _checkpointed(out, 2), [job])
    workers = worker_pids(job.pid)
    assert len(workers) == 2, workers
    os.kill(workers[1], signal.SIGKILL)
    killed = time.time()
    _, line = _ended([job], killed, 30, [log])
    assert line.startswith("error: rank 1 (") and f"pid {workers[1]}) is gone (killed or crashed)" in line, line
    failed = (out / "failed.json").read_text()
    assert '"rank": 0' in failed and '"status": 1' in failed and "step-00000002" in failed  # the reporter: rank 0
    _resumes_to_the_reference(out, reference, tiny_shards, 2)


def test_a_stopped_rank_ends_the_job_within_two_minutes_at_the_default_timeouts(reference, tiny_shards, tmp_path):
    """SIGSTOP: the process is there but answers nothing. At comm.train_timeout_s=100 (the default) the job ends
    within 2 minutes of the stall, the stopped process ended too (a stopped process waits for a SIGKILL)."""
    out, log = tmp_path / "run", tmp_path / "job.log"
    job = _launch(_args(tiny_shards, out), log)
    _wait("the step-2 checkpoint", _checkpointed(out, 2), [job])
    workers = worker_pids(job.pid)
    os.kill(workers[1], signal.SIGSTOP)
    stopped = time.time()
    try:
        elapsed, line = _ended([job], stopped, 120, [log])
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(workers[1], signal.SIGKILL)
    assert elapsed >= 90, f"ended {elapsed:.0f} s after the stall: before the 100-s timeout"
    assert line.startswith("error: rank 1 (") and "is stopped (SIGSTOP or a debugger)" in line, line
    assert "comm.train_timeout_s 100 s" in line and "last seen in step " in line, line
    _resumes_to_the_reference(out, reference, tiny_shards, 2)


# ------------------------------------------------------------------------- two machines, rank 1 unshared
@pytest.fixture
def machines(tmp_path):
    """start(args) -> (launchers, logs): ranks 0 and 1 as two one-process machines; rank 1 in a mount namespace of
    its own, which `inside_rank_1(cmd...)` runs commands in."""
    if os.geteuid() != 0 or not shutil.which("unshare") or not shutil.which("nsenter"):
        pytest.skip("a mount namespace of rank 1's own needs root, unshare and nsenter")
    started: list[subprocess.Popen] = []

    class Machines:
        def start(self, args: list[str]) -> tuple[list[subprocess.Popen], list[Path]]:
            port, logs = str(free_port()), [tmp_path / "machine-0.log", tmp_path / "machine-1.log"]
            for rank, prefix in enumerate([(), ("unshare", "-m", "--propagation", "private")]):
                env = dict(ENV, NUM_MACHINES="2", MACHINE_RANK=str(rank), PROCS_PER_NODE="1",
                           MAIN_PROCESS_IP="127.0.0.1", MAIN_PROCESS_PORT=port,
                           ACCELERATE_CONFIG="launch/accelerate/cpu.yaml")
                started.append(subprocess.Popen([*prefix, "bash", "launch/slurm/node.sh", *args], cwd=ROOT, env=env,
                                                stdout=logs[rank].open("w"), stderr=subprocess.STDOUT,
                                                start_new_session=True))
            return list(started), logs

        def inside_rank_1(self, *cmd: str) -> None:
            subprocess.run(["nsenter", "-t", str(started[1].pid), "-m", *cmd], check=True, capture_output=True)

    yield Machines()
    for p in started:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _over_each_shard(machines, shards: Path, source) -> None:
    """Bind-mount `source(shard)` over every shard file, in rank 1's mount namespace only."""
    for shard in sorted(shards.glob("*.tar")):
        machines.inside_rank_1("mount", "--bind", str(source(shard)), str(shard))


def test_a_rank_whose_data_stream_raises_ends_the_job(reference, tiny_shards, tmp_path, machines):
    out = tmp_path / "run"
    procs, logs = machines.start(_args(tiny_shards, out, *FAST))
    _wait("the step-2 checkpoint", _checkpointed(out, 2), procs)
    empty = tmp_path / "empty"
    empty.write_bytes(b"")
    _over_each_shard(machines, tiny_shards, lambda shard: empty)  # rank 1's shards turn unreadable
    _, line = _ended(procs, time.time(), 60, logs)
    assert line.startswith("error: rank 1: a whole pass over its") and "gave no usable sample" in line, line
    _resumes_to_the_reference(out, reference, tiny_shards, 2)


def test_a_rank_whose_checkpoint_write_fails_ends_the_job(reference, tiny_shards, tmp_path, machines):
    out = tmp_path / "run"
    procs, logs = machines.start(_args(tiny_shards, out, *FAST))
    _wait("the step-2 checkpoint", _checkpointed(out, 2), procs)
    root = str(ckpt.root(out))
    machines.inside_rank_1("mount", "--bind", root, root)
    machines.inside_rank_1("mount", "-o", "remount,bind,ro", root)  # read-only for rank 1 alone
    _, line = _ended(procs, time.time(), 60, logs)
    step4 = ckpt.step_dir(out, 4)
    assert line.startswith(f"error: rank 1: checkpoint {step4} could not be written (") and \
        "read-only file system" in line.lower() and "(in step 4, checkpoint: writing this rank's files)" in line and \
        f"the newest complete checkpoint is still {ckpt.step_dir(out, 2)}" in line
    assert not step4.exists() and not Path(f"{step4}.tmp").exists()  # rank 0 removed the partial write
    _resumes_to_the_reference(out, reference, tiny_shards, 2)


def test_a_rank_stuck_in_io_ends_the_job_within_its_timeout(reference, tiny_shards, tmp_path, machines):
    """Rank 1's shards become FIFOs no one writes: its next open() blocks, as on a dead network file system."""
    out = tmp_path / "run"
    procs, logs = machines.start(_args(tiny_shards, out, *FAST))
    _wait("the step-2 checkpoint", _checkpointed(out, 2), procs)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    _over_each_shard(machines, tiny_shards, lambda shard: fifo)
    _, line = _ended(procs, time.time(), 10 + 40, logs)  # the timeout, a step or two before it, the teardown
    assert line.startswith("error: rank 1 (") and "is stuck in step " in line and "reading its batch" in line, line
    assert "the other ranks are past it" in line and "comm.train_timeout_s 10 s" in line, line
    _resumes_to_the_reference(out, reference, tiny_shards, 2)


def _poisoned(shards: Path, to: Path) -> Path:
    """The same shards, byte for byte the same layout, with every motion and object array at 3e38 (finite, so the
    stream takes them; the model's sums overflow)."""
    to.mkdir()
    for shard in sorted(shards.glob("*.tar")):
        data = bytearray(shard.read_bytes())
        with tarfile.open(shard) as tar:
            for member in tar.getmembers():
                if member.name.endswith(("motion.npy", "objects.npy")):
                    raw = bytes(data[member.offset_data:member.offset_data + member.size])
                    array = np.load(io.BytesIO(raw))
                    header = len(raw) - array.nbytes
                    data[member.offset_data + header:member.offset_data + member.size] = \
                        np.full(array.shape, 3e38, array.dtype).tobytes()
        (to / shard.name).write_bytes(bytes(data))
    return to


def test_a_rank_whose_loss_alone_is_not_finite_ends_the_job_naming_it(reference, tiny_shards, tmp_path, machines):
    out = tmp_path / "run"
    # train.max_nonfinite=1: the first such step stops the run (a checkpoint after a skipped step would resume to
    # another run than the uninterrupted one: that step was not trained).
    procs, logs = machines.start(_args(tiny_shards, out, *FAST, "train.max_nonfinite=1"))
    poisoned = _poisoned(tiny_shards, tmp_path / "poisoned")
    _wait("the step-2 checkpoint", _checkpointed(out, 2), procs)
    _over_each_shard(machines, tiny_shards, lambda shard: poisoned / shard.name)
    _, line = _ended(procs, time.time(), 60, logs)
    assert line.startswith("error: rank 1 of 2: non-finite loss or gradient in 1 consecutive step (the last: step "), \
        line
    text = logs[0].read_text()
    assert "non-finite loss or gradient on rank 1 of 2, step skipped on all ranks (1 in a row)" in text
    _resumes_to_the_reference(out, reference, tiny_shards, 2)
