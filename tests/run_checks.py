"""Shared by the multi-process tests: a free rendezvous port, and comparisons of finished training runs (the
final checkpoint's state: trainable and CLUB weights, both optimizers; the exported weights; the clip keys each
rank trained on)."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import torch
from safetensors.torch import load_file
from torch.distributed.checkpoint.format_utils import dcp_to_torch_save

from checkpoints import state as ckpt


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
