"""The latent-space pictures of the paper's Figure 4, drawn with OpenCV (no plotting library needed):
t-SNE scatter plots coloured by label, and a correlation heatmap."""

from __future__ import annotations

import cv2
import numpy as np
import torch

PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]  # RGB


def tsne(x: torch.Tensor, *, perplexity: float = 30.0, iterations: int = 500, seed: int = 0) -> np.ndarray:
    """Exact t-SNE (van der Maaten & Hinton 2008) of [N, D] to [N, 2]; fine for the few hundred clips of an eval."""
    x = x.detach().double()
    n = x.shape[0]
    perplexity = min(perplexity, max(1.0, (n - 1) / 3))
    d2 = torch.cdist(x, x).pow(2)
    target = np.log(perplexity)
    p = torch.zeros(n, n, dtype=torch.float64)
    for i in range(n):  # binary search of each point's bandwidth to the perplexity
        lo, hi, beta = 0.0, float("inf"), 1.0
        di = torch.cat([d2[i, :i], d2[i, i + 1:]])
        for _ in range(60):
            w = torch.exp(-(di - di.min()) * beta)
            pi = w / w.sum()
            entropy = float(-(pi * torch.log(pi.clamp_min(1e-300))).sum())
            if abs(entropy - target) < 1e-5:
                break
            if entropy > target:
                lo, beta = beta, beta * 2 if hi == float("inf") else (beta + hi) / 2
            else:
                hi, beta = beta, (beta + lo) / 2
        p[i, torch.arange(n) != i] = pi
    p = (p + p.T) / (2 * n)
    g = torch.Generator().manual_seed(seed)
    y = torch.randn(n, 2, generator=g, dtype=torch.float64) * 1e-4
    velocity = torch.zeros_like(y)
    for it in range(iterations):
        exaggeration, momentum = (12.0, 0.5) if it < 100 else (1.0, 0.8)
        num = 1 / (1 + torch.cdist(y, y).pow(2))
        num.fill_diagonal_(0)
        q = (num / num.sum()).clamp_min(1e-12)
        pq = (exaggeration * p - q) * num
        grad = 4 * (pq.sum(1, keepdim=True) * y - pq @ y)
        velocity = momentum * velocity - 200.0 * grad
        y = y + velocity
        y = y - y.mean(0)
    return y.numpy()


def scatter_png(points: np.ndarray, labels: list, path, *, title: str, size: int = 480) -> None:
    names = sorted(set(labels))
    img = np.full((size + 40, size + 160, 3), 255, np.uint8)
    lo, hi = points.min(0), points.max(0)
    xy = (points - lo) / np.maximum(hi - lo, 1e-9) * (size - 40) + 20
    for (x, y), label in zip(xy, labels):
        r, g, b = PALETTE[names.index(label) % len(PALETTE)]
        cv2.circle(img, (int(x), int(y) + 30), 5, (b, g, r), -1, lineType=cv2.LINE_AA)
    cv2.putText(img, title, (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for k, name in enumerate(names):
        r, g, b = PALETTE[k % len(PALETTE)]
        cv2.circle(img, (size + 10, 50 + 20 * k), 5, (b, g, r), -1, lineType=cv2.LINE_AA)
        cv2.putText(img, str(name)[:18], (size + 20, 55 + 20 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.imwrite(str(path), img)


def heatmap_png(matrix: torch.Tensor, path, *, title: str, cell: int = 8) -> None:
    """|correlation| in [0, 1] as a viridis image (rows: task dims, columns: embodiment dims)."""
    m = matrix.detach().abs().clamp(0, 1).numpy()
    img = cv2.applyColorMap((m * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    img = cv2.resize(img, (m.shape[1] * cell, m.shape[0] * cell), interpolation=cv2.INTER_NEAREST)
    canvas = np.full((img.shape[0] + 30, img.shape[1], 3), 255, np.uint8)
    canvas[30:] = img
    cv2.putText(canvas, title, (5, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), canvas)
