"""Files a person looks at, written the same way by `evaluation.evaluate` and by validation inside a run:
side-by-side comparison videos and the latent-space pictures of the paper's Figure 4."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from evaluation import metrics as M
from evaluation import plots
from model.frozen import conditioning_video, pixels


def write_video(path: Path, panels: list[np.ndarray], fps: float) -> Path:
    """uint8 [F, H, W, 3] RGB clips, side by side, as an mp4."""
    frames = np.concatenate(panels, axis=2)  # [F, H, sum W, 3]
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (frames.shape[2], frames.shape[1]))
    for frame in frames:
        writer.write(np.ascontiguousarray(frame[..., ::-1]))
    writer.release()
    return path


def comparison_panels(batch: dict, generated: torch.Tensor) -> list[np.ndarray]:
    """source | masked context | generated | target of a batch's first clip (target: the clip itself, which a
    reconstruction should reproduce); `generated` is uint8 [F, H, W, 3]."""
    video, mask = pixels(batch, device=torch.device("cpu"), dtype=torch.float32)
    masked = ((conditioning_video(video, mask)[0].permute(1, 2, 3, 0) + 1) * 127.5).round().to(torch.uint8)
    source = batch["video"][0].numpy()
    return [source, masked.numpy(), generated.numpy(), source]


def latent_figures(z_task: torch.Tensor, z_emb: torch.Tensor, tasks: list, embodiments: list, out_dir: Path, *,
                   seed: int = 0) -> dict[str, Path]:
    """t-SNE of z_task and of z_emb, each coloured by task and by embodiment, and the |correlation| heatmap
    between the two spaces, as PNGs in out_dir; {name: path}. Needs at least 4 clips."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = {}
    for space, z in (("z_task", z_task), ("z_emb", z_emb)):
        points = plots.tsne(z, seed=seed)
        for name, labels in (("task", tasks), ("embodiment", embodiments)):
            path = out_dir / f"tsne-{space}-by-{name}.png"
            plots.scatter_png(points, labels, path, title=f"t-SNE of {space}, coloured by {name}")
            written[f"tsne_{space}_by_{name}"] = path
    _, corr = M.cross_correlation(z_task, z_emb)
    path = out_dir / "correlation-task-embodiment.png"
    plots.heatmap_png(corr, path, title="|corr| z_task (rows) x z_emb (columns)")
    written["correlation_task_embodiment"] = path
    return written
