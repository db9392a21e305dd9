"""Shared by the multi-process tests: a free rendezvous port, and comparisons of finished training runs (the
final checkpoint's state: trainable and CLUB weights, both optimizers; the exported weights; the clip keys each
rank trained on)."""

from __future__ import annotations

import json
import os
import socket
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file
from torch.distributed.checkpoint.format_utils import dcp_to_torch_save

from checkpoints import state as ckpt


# Every multi-process test: one thread per process (2 processes on 2 cores), no warnings in the logs.
ENV = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")


def train_command(nproc: int, args: list[str]) -> list[str]:
    """train/main.py in one process, or under `accelerate launch` in `nproc` gloo processes."""
    if nproc == 1:
        return [sys.executable, "train/main.py", *args]
    accelerate = str(Path(sys.executable).with_name("accelerate"))
    # A port of its own per launch: a previous job's rendezvous port may still be held while it shuts down.
    return [accelerate, "launch", "--config_file", "launch/accelerate/cpu.yaml", "--num_processes", str(nproc),
            "--main_process_port", str(free_port()), "train/main.py", *args]


def worker_pids(pid: int) -> list[int]:
    """Descendants of `pid` running train/main.py (the ranks under accelerate's torchrun), by rank when known."""
    found, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            children = Path(f"/proc/{p}/task/{p}/children").read_text().split()
        except OSError:
            continue
        for c in map(int, children):
            todo.append(c)
            try:
                argv = Path(f"/proc/{c}/cmdline").read_bytes()
                if b"train/main.py" in argv and b"accelerate" not in argv and b"node.sh" not in argv:
                    found.append(c)
            except OSError:
                pass

    def rank(p: int) -> int:
        try:
            env = Path(f"/proc/{p}/environ").read_bytes().split(b"\0")
            return int(next(e for e in env if e.startswith(b"RANK=")).split(b"=", 1)[1])
        except (OSError, StopIteration, ValueError):
            return 1 << 30

    return sorted(found, key=rank)


def free_port() -> int:
    """A port of its own per launch: a previous job's rendezvous port may still be held while it shuts down."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def keys(run: Path) -> dict[int, list]:
    """The keys-rank-R.jsonl records (train.record_keys) as {rank: [(step, micro, keys), ...]}."""
    out = {}
    for path in sorted(run.glob("keys-rank-*.jsonl")):
        records = [json.loads(line) for line in path.read_text().splitlines()]
        out[int(path.stem.split("-")[-1])] = [(r["step"], r["micro"], r["keys"]) for r in records]
    return out


def final_state(run: Path, steps: int) -> dict[str, torch.Tensor]:
    """Trainable weights, the objective (CLUB weights, its optimizer) and the main optimizer state of a run's final
    checkpoint, flattened."""
    final = ckpt.complete_checkpoints(run)[-1]
    assert final.step == steps
    flat = run / "final.pt"
    dcp_to_torch_save(str(final.path / "dcp"), str(flat))
    state = torch.load(flat, weights_only=True)
    out = {}

    def walk(prefix, value):
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}/{k}", v)
        elif isinstance(value, torch.Tensor):
            out[prefix] = value

    walk("", state)
    assert any(k.startswith("/optim/state") for k in out) and any(k.startswith("/objective/optim/state") for k in out)
    return out


def assert_same_run(a: Path, b: Path, steps: int) -> None:
    """Bit-identical final state, exports and per-rank data order."""
    sa, sb = final_state(a, steps), final_state(b, steps)
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), f"{k} differs"
    for name in ("model.safetensors", "club.safetensors"):
        wa, wb = load_file(a / "export" / name), load_file(b / "export" / name)
        assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa), name
    assert keys(a) == keys(b)
