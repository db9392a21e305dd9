"""The disentanglement measurements of an export on held-out clips, without sampling any video.

`held_out_embeddings` runs only what z_task and z_emb need (UMT5 on the prompt, CLIP on the
end-effector image, the two encoders); `probe_accuracies` fits the four held-out linear probes
(task and embodiment from each space, k-fold cross-validated). evaluation.evaluate and the ablation test
(tests/test_ablations.py) both use them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from data.stream import ShardStream
from evaluation import metrics as M

PROBES = ("task_from_z_task", "embodiment_from_z_task", "embodiment_from_z_emb", "task_from_z_emb")


@dataclass
class Embeddings:
    z_task: torch.Tensor  # [N, D]
    z_emb: torch.Tensor  # [N, D]
    tasks: list[str]
    embodiments: list[str]


@torch.no_grad()
def held_out_embeddings(model, frozen, shards: str, *, num_frames: int, height: int, width: int, fps: float = 15.0,
                        max_clips: int | None = None, batch_size: int = 1) -> Embeddings:
    """z_task and z_emb of every clip of `shards` (one pass, in shard order), with their labels.

    The stream leaves out the last `clips mod batch_size` clips of an epoch: batch_size 1 (the default,
    under a second per 100 tiny clips) reads them all."""
    model.eval()
    stream = ShardStream(shards, batch_size=batch_size, seed=0, num_frames=num_frames, height=height, width=width,
                         fps=fps, shuffle=False)
    total = sum(stream.counts) if max_clips is None else min(max_clips, sum(stream.counts))
    zt, ze, tasks, embs = [], [], [], []
    for batch in stream:
        if batch["epoch"] != 0 or len(tasks) >= total:
            break
        text_features, text_mask = frozen.encode_text(batch["prompt"])
        z_task, z_emb = model.encode(text_features=text_features, text_mask=text_mask, motion=batch["motion"],
                                     objects=batch["objects"], image_features=frozen.encode_image(batch["embodiment_image"]))
        zt.append(z_task.float().cpu())
        ze.append(z_emb.float().cpu())
        tasks += [m["task"] for m in batch["meta"]]
        embs += [m["embodiment"] for m in batch["meta"]]
    keep = min(total, len(tasks))
    return Embeddings(torch.cat(zt)[:keep], torch.cat(ze)[:keep], tasks[:keep], embs[:keep])


def probe_accuracies(e: Embeddings, *, folds: int = 4, seed: int = 0) -> dict[str, dict]:
    """The four probes (PROBES) that have two labels or more, k-fold cross-validated over the clips."""
    out = {}
    for space, z in (("z_task", e.z_task), ("z_emb", e.z_emb)):
        for name, labels in (("task", e.tasks), ("embodiment", e.embodiments)):
            if len(set(labels)) > 1:
                out[f"{name}_from_{space}"] = M.linear_probe(z, labels, folds=min(folds, len(labels)), seed=seed)
    return out
