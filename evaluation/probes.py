"""The disentanglement measurements of an export on held-out clips, without sampling any video.

`held_out_embeddings` runs only what z_task and z_emb need (UMT5 on the prompt, CLIP on the
end-effector image, the two encoders); `probe_accuracies` fits the four held-out linear probes
(task and embodiment from each space, k-fold cross-validated). evaluation.evaluate and the ablation test
(tests/test_ablations.py) both use them.
"""

from __future__ import annotations

import torch

from evaluation import metrics as M
from evaluation.heldout import Embeddings, embed, held_out_batches, labels

PROBES = ("task_from_z_task", "embodiment_from_z_task", "embodiment_from_z_emb", "task_from_z_emb")


@torch.no_grad()
def held_out_embeddings(model, frozen, shards: str, *, num_frames: int, height: int, width: int, fps: float = 15.0,
                        max_clips: int | None = None, batch_size: int = 1) -> Embeddings:
    """z_task and z_emb of every clip of `shards` (one pass, in shard order), with their labels; runs only
    what the encoders need (UMT5 on the prompt, CLIP on the end-effector image), no VAE."""
    model.eval()
    rows = []
    for batch in held_out_batches(shards, num_frames=num_frames, height=height, width=width, fps=fps,
                                  max_clips=max_clips, batch_size=batch_size):
        z_task, z_emb = embed(model, frozen.encoder_inputs(batch, device=frozen.device))
        rows.append((z_task.float().cpu(), z_emb.float().cpu(), *labels(batch)))
    e = Embeddings.of(rows)
    n = len(e.tasks) if max_clips is None else min(max_clips, len(e.tasks))  # the last batch may run past it
    return Embeddings(e.z_task[:n], e.z_emb[:n], e.tasks[:n], e.embodiments[:n])


def probe_accuracies(e: Embeddings, *, folds: int = 4, seed: int = 0) -> dict[str, dict]:
    """The four probes (PROBES) that have two labels or more, k-fold cross-validated over the clips."""
    out = {}
    for space, z in (("z_task", e.z_task), ("z_emb", e.z_emb)):
        for name, classes in (("task", e.tasks), ("embodiment", e.embodiments)):
            if len(set(classes)) > 1:
                out[f"{name}_from_{space}"] = M.linear_probe(z, classes, folds=min(folds, len(classes)), seed=seed)
    return out
