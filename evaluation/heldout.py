"""The held-out set, read one way by validation, the evaluate command and the probes: its clips once, in
shard order, and the z_task / z_emb of each.

`held_out_batches` yields the first epoch of a shard set without shuffling, up to `max_clips` clips
(batch size 1 reads them all: the stream leaves out the last `clips mod batch_size` of an epoch).
`embed` runs the two encoders on what the frozen models computed; `Embeddings` holds the result with the
labels, the input of every latent-space measurement (probes, cross-correlation, CLUB bound, plots).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch

from data.stream import ShardStream


@dataclass
class Embeddings:
    z_task: torch.Tensor  # [N, D]
    z_emb: torch.Tensor  # [N, D]
    tasks: list[str]
    embodiments: list[str]

    @classmethod
    def of(cls, rows: list[tuple[torch.Tensor, torch.Tensor, list[str], list[str]]]) -> "Embeddings":
        """From (z_task [n, D], z_emb [n, D], tasks, embodiments) rows, e.g. one per batch."""
        return cls(torch.cat([r[0] for r in rows]), torch.cat([r[1] for r in rows]),
                   [t for r in rows for t in r[2]], [e for r in rows for e in r[3]])


def held_out_batches(shards: str, *, num_frames: int, height: int, width: int, fps: float = 15.0,
                     max_clips: int | None = None, batch_size: int = 1, seed: int = 0,
                     mask_kind: str = "tracked") -> Iterator[dict]:
    """The first epoch of `shards` in shard order, batch by batch, stopping after `max_clips` clips; agent masks of
    `mask_kind` (data/masks.py)."""
    stream = ShardStream(shards, batch_size=batch_size, seed=seed, num_frames=num_frames, height=height, width=width,
                         fps=fps, shuffle=False, mask_kind=mask_kind)
    total = sum(stream.counts) if max_clips is None else min(max_clips, sum(stream.counts))
    seen = 0
    for batch in stream:
        if batch["epoch"] != 0 or seen >= total:
            return
        seen += len(batch["key"])
        yield batch


@torch.no_grad()
def embed(model, inputs: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """(z_task, z_emb) of a batch from the frozen models' outputs (`FrozenModels.inputs` or `encoder_inputs`)."""
    return model.encode(text_features=inputs["text_features"], text_mask=inputs["text_mask"], motion=inputs["motion"],
                        objects=inputs["objects"], image_features=inputs["image_features"])


def labels(batch: dict) -> tuple[list[str], list[str]]:
    """(tasks, embodiments) of a batch's clips."""
    return [m["task"] for m in batch["meta"]], [m["embodiment"] for m in batch["meta"]]
