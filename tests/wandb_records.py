"""Reading an offline wandb run's transaction log (run-<id>.wandb) back, record by record.

wandb 0.31 has no Python reader of its own any more (the Go core reads the file); the framing is the
LevelDB log format its older `wandb/sdk/internal/datastore.py` wrote and read: a 7-byte header
(":W&B", key 0xBEE1, version 0), then 32 KiB blocks of chunks, each chunk a 7-byte header (masked
CRC-32C, little-endian length, type FULL=1 / FIRST=2 / MIDDLE=3 / LAST=4) and its bytes. Every record is
parsed with wandb's own protobuf class, `wandb.proto.wandb_internal_pb2.Record`.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

from wandb.proto import wandb_internal_pb2

BLOCK = 32 * 1024
HEADER = b":W&B" + struct.pack("<HB", 0xBEE1, 0)
FULL, FIRST, MIDDLE, LAST = 1, 2, 3, 4


def records(path: Path) -> list:
    data = path.read_bytes()
    assert data[:7] == HEADER, f"{path}: not a wandb transaction log"
    pos, out, parts = 7, [], []
    while pos + 7 <= len(data):
        left = BLOCK - pos % BLOCK
        if left < 7:  # a block's tail too short for a chunk header is zero padding
            pos += left
            continue
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if kind == 0 and length == 0:
            pos += left
            continue
        chunk = data[pos + 7:pos + 7 + length]
        pos += 7 + length
        if kind == FULL:
            parts = [chunk]
        elif kind == FIRST:
            parts = [chunk]
            continue
        elif kind == MIDDLE:
            parts.append(chunk)
            continue
        elif kind == LAST:
            parts.append(chunk)
        else:
            raise AssertionError(f"{path}: chunk type {kind} at byte {pos}")
        record = wandb_internal_pb2.Record()
        record.ParseFromString(b"".join(parts))
        out.append(record)
    return out


def history(path: Path) -> dict[int, dict]:
    """{step: {key: value}} of every wandb.log call in the run (values decoded from their JSON)."""
    steps: dict[int, dict] = {}
    for record in records(path):
        if record.WhichOneof("record_type") != "history":
            continue
        row = {}
        for item in record.history.item:
            key = item.key or "/".join(item.nested_key)
            row[key] = json.loads(item.value_json)
        steps.setdefault(int(record.history.step.num), {}).update(row)
    return steps
