"""The launch scripts as users run them: launch/slurm/train.sbatch under a real one-node SLURM (preempted
with SIGUSR1, requeued, resumed), and launch/slurm/node.sh on two "hosts" made of network namespaces.

Both compare against one uninterrupted 2-process run on one host, started by the same node.sh: the
final state, exports and data order must be bit-identical. Needs root; SLURM needs Debian's slurm-wlm and
munge (.ci/run installs them); each test skips, saying why, where its part cannot run.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from checkpoints import state as ckpt
from tests.run_checks import assert_same_run, free_port

ROOT = Path(__file__).resolve().parents[1]
STEPS = 40  # ~0.2 s a step here: long enough for a signal to land mid-run
pytestmark = [pytest.mark.slow, pytest.mark.multiprocess]

ENV = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore", ACCELERATE_CONFIG="launch/accelerate/cpu.yaml")


def _args(shards, out) -> list[str]:
    return [
        "--config", "configs/demo.yaml", f"data.shards={shards}", "data.num_frames=5", "data.height=32",
        "data.width=32", "data.batch_size=2", f"train.max_steps={STEPS}", "logging.every=1", "club.main_every=2",
        "train.record_keys=true", "optim.lr=1e-3", f"train.output_dir={out}",
    ]


def _node(args: list[str], *, env: dict, prefix: tuple[str, ...] = ()) -> subprocess.Popen:
    return subprocess.Popen([*prefix, "bash", "launch/slurm/node.sh", *args], cwd=ROOT, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)


def _finish(proc: subprocess.Popen, timeout: float = 300) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        raise AssertionError(f"timed out:\n{out[-4000:]}")
    assert proc.returncode == 0, out[-4000:]
    return out


@pytest.fixture(scope="module")
def reference(tiny_shards, tmp_path_factory) -> Path:
    """One host, two processes, no interruption."""
    out = tmp_path_factory.mktemp("reference") / "run"
    env = dict(ENV, NUM_MACHINES="1", MACHINE_RANK="0", PROCS_PER_NODE="2", MAIN_PROCESS_IP="127.0.0.1",
               MAIN_PROCESS_PORT=str(free_port()))
    _finish(_node(_args(tiny_shards, out) + ["train.resume=never"], env=env))
    return out


# ---------------------------------------------------------------------------------------------- SLURM
def _job(job_id: str) -> dict[str, str]:
    text = subprocess.run(["scontrol", "-o", "show", "job", job_id], capture_output=True, text=True).stdout
    return dict(f.split("=", 1) for f in text.split() if "=" in f)


def _wait_job(job_id: str, until, what: str, timeout: float = 300) -> dict[str, str]:
    deadline = time.time() + timeout
    while time.time() < deadline:
        job = _job(job_id)
        if until(job):
            return job
        time.sleep(0.5)
    raise AssertionError(f"job {job_id}: no {what} within {timeout} s: {_job(job_id)}")


@pytest.fixture(scope="module")
def slurm():
    if shutil.which("sbatch") is None or shutil.which("slurmctld") is None:
        pytest.skip("SLURM is not installed (apt-get install slurm-wlm munge; .ci/run installs it)")
    if os.geteuid() != 0:
        pytest.skip("the one-node SLURM cluster of launch/slurm/local_cluster.sh needs root")
    started = subprocess.run(["bash", "launch/slurm/local_cluster.sh", "start"], cwd=ROOT, capture_output=True,
                             text=True, timeout=120)
    if started.returncode != 0:
        pytest.skip(f"SLURM is installed but the one-node cluster did not start: {started.stderr.strip()[-1500:]}")


def _release_and_finish(job_id: str, job: dict) -> dict:
    """A requeued job run again at once, then waited for to its end."""
    # SLURM holds a requeued job for two minutes (BeginTime); on a cluster that is fine, here it is waiting.
    # Released only once the node is idle and a few seconds have passed: slurmd revokes the old attempt's
    # credential at requeue and, comparing whole seconds, refuses a launch in that same second.
    if job.get("JobState") == "PENDING":
        deadline = time.time() + 60
        while time.time() < deadline and subprocess.run(["sinfo", "-h", "-o", "%t"], capture_output=True,
                                                        text=True).stdout.strip() != "idle":
            time.sleep(0.5)
        time.sleep(3)
        subprocess.run(["scontrol", "update", f"JobId={job_id}", "StartTime=now"], check=True)
    return _wait_job(job_id, lambda j: j.get("JobState") in ("COMPLETED", "FAILED", "CANCELLED", "TIMEOUT"), "end")


def _submit(run: Path, tmp_path: Path, args: list[str]) -> tuple[str, Path]:
    env = dict(ENV, PROCS_PER_NODE="2", RUN_DIR=str(run))
    submit = subprocess.run(
        ["sbatch", "--parsable", "--job-name=xembody-test", "--gpus-per-node=0", "--cpus-per-task=2",
         "--time=10", f"--output={tmp_path}/%x-%j.out", "launch/slurm/train.sbatch", *args],
        cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    job_id = submit.stdout.strip().split(";")[0]
    return job_id, tmp_path / f"xembody-test-{job_id}.out"


def test_sbatch_a_killed_rank_fails_the_attempt_which_is_requeued_and_resumes(slurm, reference, tiny_shards,
                                                                               tmp_path):
    """A rank killed mid-run (an OOM kill, say): the job ends with the line naming it and failed.json, the batch
    script requeues it (MAX_REQUEUES), and the next attempt resumes from the newest complete checkpoint to the
    uninterrupted run's state."""
    run = tmp_path / "run"
    job_id, log = _submit(run, tmp_path, _args(tiny_shards, run)[:-1] + ["checkpoint.every_steps=5"])
    try:
        _wait_for(lambda: ckpt.latest_complete(run) is not None, 240, log, job_id)
        workers = {}
        _wait_for(lambda: len(workers.update(_workers(run)) or workers) == 2, 60, log, job_id)
        os.kill(workers[1][0], signal.SIGKILL)
        job = _wait_job(job_id, lambda j: j.get("Restarts", "0") != "0", "requeue")
        job = _release_and_finish(job_id, job)
        text = log.read_text(errors="replace")
        assert job["JobState"] == "COMPLETED" and job["Restarts"] == "1", (job, text[-4000:])
    finally:
        subprocess.run(["scancel", job_id], capture_output=True)
    errors = [line for line in text.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and errors[0].startswith("error: rank 1 (") and "is gone (killed or crashed)" in errors[0]
    assert "a rank failed (" in text and "requeueing (attempt 1 of at most 3 requeues)" in text, text[-4000:]
    assert "resumed from " in text and not (run / "failed.json").exists(), text[-4000:]
    assert_same_run(reference, run, STEPS)


def _wait_for(until, timeout: float, log: Path, job_id: str) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline and not until():
        time.sleep(0.1)
    assert until(), log.read_text()[-3000:] if log.exists() else _job(job_id)


def test_sbatch_preempted_requeued_and_resumed_equals_an_uninterrupted_run(slurm, reference, tiny_shards, tmp_path):
    run = tmp_path / "run"
    job_id, log = _submit(run, tmp_path, _args(tiny_shards, run)[:-1])
    try:
        metrics = run / "metrics.jsonl"
        deadline = time.time() + 240
        while time.time() < deadline and not (metrics.exists() and len(metrics.read_text().splitlines()) >= 3):
            time.sleep(0.1)
        assert metrics.exists(), log.read_text() if log.exists() else _job(job_id)
        # What SLURM does 120 s before the time limit (#SBATCH --signal=B:USR1@120): USR1 to the batch shell.
        subprocess.run(["scancel", "--signal=USR1", "--batch", job_id], check=True)
        job = _wait_job(job_id, lambda j: j.get("Restarts", "0") != "0", "requeue")
        preempted = json.loads((run / "preempted.json").read_text())
        assert 1 <= preempted["step"] < STEPS and preempted["reason"] == "signal 10", preempted
        job = _release_and_finish(job_id, job)
        text = log.read_text(errors="replace")
        assert job["JobState"] == "COMPLETED" and job["Restarts"] == "1", (job, text[-4000:])
    finally:
        subprocess.run(["scancel", job_id], capture_output=True)
    assert "SIGUSR1, passing it on" in text and "requeueing" in text, text[-4000:]
    assert f"resumed from {ckpt.step_dir(run, preempted['step'])} at step {preempted['step']}" in text, text[-4000:]
    assert not (run / "preempted.json").exists()
    assert json.loads((run / "export" / "config.json").read_text())["training"]["num_steps"] == STEPS
    assert_same_run(reference, run, STEPS)
    # The submit script and both attempts' command lines are kept with the run, beside the resolved config.
    assert (run / "slurm" / "train.sbatch").read_text() == (ROOT / "launch/slurm/train.sbatch").read_text()
    submissions = (run / "slurm" / "submissions.log").read_text()
    assert f"job {job_id} attempt 0" in submissions and f"job {job_id} attempt 1" in submissions
    assert (run / "config.yaml").exists()


# ------------------------------------------------------------------------------------ two hosts (netns)
def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@pytest.fixture
def two_hosts():
    """Two network namespaces joined by a veth pair, with addresses of their own; removed afterwards."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2")
    tag = f"{os.getpid() % 10000}"
    hosts = [(f"xe{tag}h0", f"xe{tag}v0", "10.213.7.1"), (f"xe{tag}h1", f"xe{tag}v1", "10.213.7.2")]
    try:
        for ns, _, _ in hosts:
            _ip("netns", "add", ns)
        _ip("link", "add", hosts[0][1], "type", "veth", "peer", "name", hosts[1][1])
        for ns, dev, addr in hosts:
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
    except subprocess.CalledProcessError as e:
        for ns, _, _ in hosts:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        pytest.skip(f"cannot make network namespaces here: {e.stderr.strip()}")
    yield hosts
    for ns, _, _ in hosts:
        out = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
        for pid in out:
            try:
                os.kill(int(pid), signal.SIGKILL)
            except ProcessLookupError:
                pass
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)
    assert not any(ns in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
                   for ns, _, _ in hosts)


def _workers(run: Path) -> dict[int, tuple[int, str]]:
    """{rank: (pid, network namespace)} of the training processes of `run` (not their launchers)."""
    found = {}
    for proc in Path("/proc").iterdir():
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
            if b"train/main.py" not in argv or any(a.endswith(b"accelerate") for a in argv[:2]):
                continue
            if f"train.output_dir={run}".encode() not in argv:
                continue
            env = dict(e.split(b"=", 1) for e in (proc / "environ").read_bytes().split(b"\0") if b"=" in e)
            found[int(env[b"RANK"])] = (int(proc.name), os.readlink(proc / "ns" / "net"))
        except (OSError, KeyError, ValueError):
            continue
    return found


def test_two_hosts_over_network_namespaces_equal_one_host(two_hosts, reference, tiny_shards, tmp_path):
    run = tmp_path / "run"
    port = str(free_port())
    procs = []
    for rank, (ns, dev, _) in enumerate(two_hosts):
        env = dict(ENV, NUM_MACHINES="2", MACHINE_RANK=str(rank), PROCS_PER_NODE="1",
                   MAIN_PROCESS_IP=two_hosts[0][2], MAIN_PROCESS_PORT=port, GLOO_SOCKET_IFNAME=dev)
        procs.append(_node(_args(tiny_shards, run) + ["train.resume=never"], env=env,
                           prefix=("ip", "netns", "exec", ns)))
    seen: dict[int, str] = {}
    deadline = time.time() + 240
    while time.time() < deadline and len(seen) < 2 and all(p.poll() is None for p in procs):
        seen.update({rank: ns for rank, (_, ns) in _workers(run).items()})
        time.sleep(0.2)
    outs = [_finish(p) for p in procs]
    # Rank r ran in host r's namespace, the two namespaces differ, and rank 0 saw a 2-process group.
    host_ns = [subprocess.run(["ip", "netns", "exec", ns, "readlink", "/proc/self/ns/net"], capture_output=True,
                              text=True, check=True).stdout.strip() for ns, _, _ in two_hosts]
    assert host_ns[0] != host_ns[1] and seen == {0: host_ns[0], 1: host_ns[1]}, (seen, host_ns, outs[0][-2000:])
    assert "processes: 2 (fsdp)" in outs[0], outs[0][-3000:]
    assert_same_run(reference, run, STEPS)
