"""Video fidelity and latent-space metrics, in torch, with nothing downloaded.

- `psnr`, `ssim`: per frame on [0, 1] RGB, averaged over frames and clips. SSIM is Wang et al.'s with
  an 11x11 Gaussian window (sigma 1.5), K1 = 0.01, K2 = 0.03 and population covariances, per channel
  then averaged: scikit-image's `structural_similarity(gaussian_weights=True, sigma=1.5,
  use_sample_covariance=False, data_range=1, channel_axis=-1)` (tests/test_evaluation.py checks it).
- `frechet_distance`: ||mu1 - mu2||^2 + Tr(S1 + S2 - 2 (S1^1/2 S2 S1^1/2)^1/2), the FVD/FID formula,
  computed in float64 with symmetric eigendecompositions (no scipy).
- `linear_probe`: a multinomial logistic regression (L-BFGS, L2) fit on a training split of embeddings
  and scored on the held-out rest (or k-fold cross-validated): how much of a label an embedding carries; with
  `apply_to` it also classifies embeddings derived from the samples (renderings of a clip) by the fold's probe
  that never saw their sample.
- `cross_correlation`: the mean absolute Pearson correlation between the dimensions of two spaces.
- `background_preservation`: PSNR and SSIM outside the dilated agent mask, against the source clip (what an
  edit must leave as it was).
- `agent_region`: PSNR over the pixels of an agent region (e.g. the union of two agents' dilated masks) and
  SSIM over its bounding box (all frames): a transfer against its counterpart where the agents are.
- `masked_change`: the mean absolute pixel change between two renderings inside a mask and outside it (the
  embodiment-swap effect: large inside the agent mask, near zero outside, where VACE keeps the scene).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _frames(video: torch.Tensor) -> torch.Tensor:
    """[B, F, H, W, 3] or [F, H, W, 3] in [0, 1] -> [B*F, 3, H, W] float64."""
    if video.ndim == 4:
        video = video[None]
    return video.reshape(-1, *video.shape[2:]).permute(0, 3, 1, 2).double()


def masked_change(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> tuple[float | None, float | None]:
    """(inside, outside): mean |a - b| over the pixels where `mask` is true / false, in 8-bit levels (0-255);
    a, b uint8 [F, H, W, 3], mask bool [F, H, W]. None for a region without pixels."""
    diff = (a.double() - b.double()).abs().mean(-1)
    mask = mask.bool()
    inside, outside = diff[mask], diff[~mask]
    return (float(inside.mean()) if inside.numel() else None, float(outside.mean()) if outside.numel() else None)


def psnr(pred: torch.Tensor, target: torch.Tensor, data_range: float = 1.0) -> float:
    """Mean over frames of 10 log10(range^2 / MSE); frames [.., H, W, 3] in [0, data_range]."""
    p, t = _frames(pred), _frames(target)
    mse = (p - t).pow(2).mean(dim=(1, 2, 3))
    return float((10 * torch.log10(data_range**2 / mse.clamp_min(1e-20))).mean())


def _gaussian_window(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return (g[:, None] * g[None, :])[None, None]


def ssim(pred: torch.Tensor, target: torch.Tensor, data_range: float = 1.0) -> float:
    """Mean SSIM over frames and channels (valid window positions only, as scikit-image crops)."""
    return float(_ssim_map(pred, target, data_range).mean())


def _ssim_map(pred: torch.Tensor, target: torch.Tensor, data_range: float = 1.0) -> torch.Tensor:
    """SSIM per frame, channel and valid window position: [B*F, 3, H - 10, W - 10]."""
    p, t = _frames(pred), _frames(target)
    n, c, h, w = p.shape
    win = _gaussian_window()
    if min(h, w) < win.shape[-1]:
        raise ValueError(f"frames of {h}x{w} are smaller than the 11x11 SSIM window")
    x, y = p.reshape(n * c, 1, h, w), t.reshape(n * c, 1, h, w)

    def blur(z):
        return F.conv2d(z, win)

    mx, my = blur(x), blur(y)
    vx, vy, cxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return s.reshape(n, c, *s.shape[-2:])


def background_preservation(pred: torch.Tensor, source: torch.Tensor, mask: torch.Tensor, *, dilate: int = 8,
                            data_range: float = 1.0) -> dict:
    """PSNR and SSIM of `pred` against `source` outside the agent mask dilated by `dilate` pixels (a square of
    side 2 * dilate + 1): frames [.., H, W, 3] in [0, data_range], mask bool [.., H, W]. PSNR from the MSE over
    the background pixels of all frames; SSIM averaged over the window positions wholly in the background.
    `background_fraction` is the share of pixels counted; None values when there is no background."""
    m = mask.reshape(-1, 1, *mask.shape[-2:]).double()
    if dilate > 0:
        m = F.max_pool2d(m, 2 * dilate + 1, stride=1, padding=dilate)
    keep = (m[:, 0] < 0.5)  # [B*F, H, W]
    p, t = _frames(pred), _frames(source)
    result = dict(dilate_px=dilate, background_fraction=float(keep.double().mean()), psnr=None, ssim=None)
    if not keep.any():
        return result
    mse = ((p - t).pow(2).mean(1))[keep].mean()
    result["psnr"] = float(10 * torch.log10(data_range**2 / mse.clamp_min(1e-20)))
    s = _ssim_map(pred, source, data_range).mean(1)  # [B*F, H - 10, W - 10]
    win = _gaussian_window().shape[-1]
    centre = F.max_pool2d(m, win, stride=1)[:, 0] < 0.5  # windows wholly in the background
    if centre.any():
        result["ssim"] = float(s[centre].mean())
    return result


def region_box(region: torch.Tensor) -> tuple[int, int, int, int] | None:
    """bool [F, H, W] -> the bbox (y0, y1, x0, x1; ends exclusive) of its pixels over all frames, None if empty."""
    ys = torch.nonzero(region.any(0).any(1)).flatten()
    xs = torch.nonzero(region.any(0).any(0)).flatten()
    if not len(ys):
        return None
    return int(ys[0]), int(ys[-1]) + 1, int(xs[0]), int(xs[-1]) + 1


def agent_region(pred: torch.Tensor, target: torch.Tensor, region: torch.Tensor, *, data_range: float = 1.0) -> dict:
    """Frames [F, H, W, 3] in [0, data_range], region bool [F, H, W]: `psnr` from the MSE over the region's pixels,
    `ssim` over its bbox across all frames (None when the bbox is under the 11-pixel window), `box` (y0, y1, x0,
    x1), `fraction` of pixels in the region; None values for an empty region."""
    box = region_box(region.bool())
    result = dict(psnr=None, ssim=None, box=box, fraction=float(region.double().mean()))
    if box is None:
        return result
    p, t = _frames(pred), _frames(target)  # [F, 3, H, W]
    inside = region.bool().reshape(-1, *region.shape[-2:])
    mse = ((p - t).pow(2).mean(1))[inside].mean()
    result["psnr"] = float(10 * torch.log10(data_range**2 / mse.clamp_min(1e-20)))
    y0, y1, x0, x1 = box
    if min(y1 - y0, x1 - x0) >= _gaussian_window().shape[-1]:
        result["ssim"] = ssim(pred[..., y0:y1, x0:x1, :], target[..., y0:y1, x0:x1, :], data_range)
    return result


def _sqrtm_psd(m: torch.Tensor) -> torch.Tensor:
    vals, vecs = torch.linalg.eigh((m + m.T) / 2)
    return (vecs * vals.clamp_min(0).sqrt()) @ vecs.T


def frechet_distance(mu1, sigma1, mu2, sigma2) -> float:
    """Fréchet distance between N(mu1, sigma1) and N(mu2, sigma2)."""
    mu1, mu2 = torch.as_tensor(mu1, dtype=torch.float64), torch.as_tensor(mu2, dtype=torch.float64)
    s1, s2 = torch.as_tensor(sigma1, dtype=torch.float64), torch.as_tensor(sigma2, dtype=torch.float64)
    root1 = _sqrtm_psd(s1)
    cross = _sqrtm_psd(root1 @ s2 @ root1)
    return float((mu1 - mu2).pow(2).sum() + torch.trace(s1) + torch.trace(s2) - 2 * torch.trace(cross))


def frechet_distance_of_features(a: torch.Tensor, b: torch.Tensor) -> float:
    """Fréchet distance of two feature sets [N, D] (their means and sample covariances)."""
    a, b = a.double(), b.double()
    return frechet_distance(a.mean(0), torch.cov(a.T), b.mean(0), torch.cov(b.T))


def _fit(z: torch.Tensor, y: torch.Tensor, train: torch.Tensor, num_classes: int, weight_decay: float):
    """A logistic regression fit on the `train` rows of `z` (standardised by their mean and std): a function from
    embeddings [M, D] to predicted class indices [M]."""
    mean, std = z[train].mean(0), z[train].std(0).clamp_min(1e-6)
    x = (z[train] - mean) / std
    w = torch.zeros(z.shape[1], num_classes, dtype=torch.float64, requires_grad=True)
    b = torch.zeros(num_classes, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=300, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = F.cross_entropy(x @ w + b, y[train]) + weight_decay * w.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)

    def predict(rows: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return (((rows.double() - mean) / std) @ w + b).argmax(1)

    return predict


def linear_probe(z: torch.Tensor, labels: list, *, train_fraction: float = 2 / 3, folds: int | None = None,
                 seed: int = 0, weight_decay: float = 1e-2, apply_to: tuple[torch.Tensor, list[int]] | None = None,
                 stratified: bool = False) -> dict:
    """Held-out accuracy of a linear classifier of `labels` from embeddings `z` [N, D].

    One split (a `train_fraction` of a seeded permutation to fit, the rest to test), or with `folds`
    k-fold cross-validation over the permutation: every sample is tested once, by a probe fit on the
    other folds, which gives the accuracy over all N samples (less noise from a small held-out set).

    `apply_to` = (embeddings [M, D], origin: for each row the index in `z` of the sample it derives from, e.g.
    a rendering of that clip): each row is classified by the probe that tested its origin, one that never saw
    it; `applied` lists the predicted labels (None for a row whose origin no probe tested: one split only).
    `stratified`: folds dealt class by class, so that every fold holds each label's share (to one sample) and
    the probe that tests a sample was not fit on fewer of its label than the others were. Without it, the probe
    fit without a sample leans against that sample's label, and so favours every other label for the rows derived
    from it that carry little of their own: with `apply_to` the difference is a bias (measured over 10 draws of 30
    samples of 3 labels with near-constant derived rows: 0.71 of them classified as another label than their
    origin's, 0.67 with stratified folds, 0.67 by chance; tests/test_evaluation.py).
    """
    names = sorted(set(labels))
    y = torch.tensor([names.index(v) for v in labels])
    n = len(y)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    if folds is None:
        cut = max(1, min(n - 1, int(round(n * train_fraction))))
        splits = [(perm[:cut], perm[cut:])]
    else:
        if not 2 <= folds <= n:
            raise ValueError(f"folds must be in [2, {n}], got {folds}")
        if stratified:  # each label's samples in permutation order, one label after the other, dealt in turn
            perm = torch.cat([perm[y[perm] == c] for c in range(len(names))])
        parts = [perm[k::folds] for k in range(folds)]
        splits = [(torch.cat(parts[:k] + parts[k + 1:]), parts[k]) for k in range(folds)]
    z = z.detach().double()
    if apply_to is not None:
        extra, origin = apply_to[0].detach().double(), torch.as_tensor(apply_to[1], dtype=torch.long)
        if len(extra) != len(origin) or (len(origin) and not 0 <= int(origin.min()) <= int(origin.max()) < n):
            raise ValueError(f"apply_to: {len(extra)} rows and {len(origin)} origins, each in [0, {n})")
        predicted = torch.full((len(extra),), -1, dtype=torch.long)
    correct = 0
    for train, test in splits:
        predict = _fit(z, y, train, len(names), weight_decay)
        correct += int((predict(z[test]) == y[test]).sum())
        if apply_to is not None:
            rows = torch.isin(origin, test)
            if rows.any():
                predicted[rows] = predict(extra[rows])
    tested = torch.cat([test for _, test in splits])
    counts = torch.bincount(y[tested], minlength=len(names))
    result = dict(accuracy=correct / len(tested), chance=float(counts.max()) / len(tested), classes=len(names),
                  test_samples=len(tested), folds=folds or 1)
    if apply_to is not None:
        result["applied"] = [names[int(k)] if k >= 0 else None for k in predicted]
    return result


def cross_correlation(a: torch.Tensor, b: torch.Tensor) -> tuple[float, torch.Tensor]:
    """(mean |corr|, the [Da, Db] correlation matrix) between the dimensions of two embedding sets."""
    a, b = a.detach().double(), b.detach().double()
    a = (a - a.mean(0)) / a.std(0).clamp_min(1e-12)
    b = (b - b.mean(0)) / b.std(0).clamp_min(1e-12)
    corr = a.T @ b / (a.shape[0] - 1)
    return float(corr.abs().mean()), corr

