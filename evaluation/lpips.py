"""LPIPS (Zhang et al. 2018, v0.1, AlexNet trunk) in plain torch, from the official weight files.

torchvision is not needed: the trunk is torchvision's `alexnet().features` layer for layer (the same
indices, so its state_dict keys `features.N.weight` load unchanged), the linear heads are the `lpips`
package's `NetLinLayer`s (`linK.model.1.weight`, [1, C, 1, 1], after a dropout that is off in eval).

    d(x, y) = sum_k mean_{h,w} sum_c w_kc (f_k(x) - f_k(y))_chw^2

with f_k the ReLU outputs after AlexNet conv k (k = 1..5; 64, 192, 384, 256, 256 channels) of the
input scaled by the lpips package's ScalingLayer ((x - shift) / scale on [-1, 1] RGB), each
normalised to unit length over channels (eps 1e-10 added to the norm, as `lpips.normalize_tensor`).

`--lpips-weights PATH` (`load_lpips`) takes either

- a directory holding `alex.pth` (the linear heads: `lpips/weights/v0.1/alex.pth` of the lpips
  package, in its wheel or at github.com/richzhang/PerceptualSimilarity) and
  `alexnet-owt-7be5be79.pth` (torchvision's ImageNet AlexNet, the file
  https://download.pytorch.org/models/alexnet-owt-7be5be79.pth that `alexnet(weights="IMAGENET1K_V1")`
  fetches into ~/.cache/torch/hub/checkpoints/); or
- one file with both key sets: the trunk as torchvision names it (`features.N.*`) or as an
  `lpips.LPIPS(net="alex")` module's state_dict names it (`net.sliceK.N.*`), plus `linK.model.1.weight`.

Files are torch pickles of tensors (read with weights_only=True) or .safetensors.
"""

from __future__ import annotations

import pickle
import re
from pathlib import Path

import torch
from safetensors import SafetensorError
from torch import nn

from core.cli import UserError

LIN_FILE = "alex.pth"
TRUNK_FILE = "alexnet-owt-7be5be79.pth"
CHANNELS = (64, 192, 384, 256, 256)
# lpips.pretrained_networks.alexnet: slice k ends after torchvision features[TAPS[k]] (a ReLU).
TAPS = (1, 4, 7, 9, 11)
CONVS = (0, 3, 6, 8, 10)  # the Conv2d indices of torchvision's alexnet().features
# lpips.lpips.ScalingLayer: ImageNet mean / std expressed on [-1, 1] inputs.
SHIFT = (-0.030, -0.088, -0.188)
SCALE = (0.458, 0.448, 0.450)


def alexnet_features() -> nn.Sequential:
    """torchvision.models.alexnet().features, same layers and indices (0..12)."""
    return nn.Sequential(
        nn.Conv2d(3, 64, kernel_size=11, stride=4, padding=2), nn.ReLU(inplace=True),
        nn.MaxPool2d(kernel_size=3, stride=2),
        nn.Conv2d(64, 192, kernel_size=5, padding=2), nn.ReLU(inplace=True), nn.MaxPool2d(kernel_size=3, stride=2),
        nn.Conv2d(192, 384, kernel_size=3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(384, 256, kernel_size=3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(256, 256, kernel_size=3, padding=1), nn.ReLU(inplace=True), nn.MaxPool2d(kernel_size=3, stride=2),
    )


class NetLinLayer(nn.Module):
    """The lpips package's 1x1 conv head (dropout first, so its weight is `model.1.weight`)."""

    def __init__(self, channels: int):
        super().__init__()
        self.model = nn.Sequential(nn.Dropout(), nn.Conv2d(channels, 1, 1, stride=1, padding=0, bias=False))


class LPIPS(nn.Module):
    """LPIPS v0.1 with the AlexNet trunk; `forward(x, y)` on [N, 3, H, W] in [-1, 1] -> [N] distances."""

    def __init__(self):
        super().__init__()
        self.net = alexnet_features()
        for k, c in enumerate(CHANNELS):
            self.add_module(f"lin{k}", NetLinLayer(c))
        self.register_buffer("shift", torch.tensor(SHIFT)[None, :, None, None], persistent=False)
        self.register_buffer("scale", torch.tensor(SCALE)[None, :, None, None], persistent=False)
        self.eval()
        for p in self.parameters():
            p.requires_grad_(False)

    def taps(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats, h = [], (x - self.shift) / self.scale
        for i, layer in enumerate(self.net):
            h = layer(h)
            if i in TAPS:
                feats.append(h)
            if i == TAPS[-1]:
                break
        return feats

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        total = 0.0
        for k, (fx, fy) in enumerate(zip(self.taps(x), self.taps(y))):
            fx = fx / (fx.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            fy = fy / (fy.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            total = total + getattr(self, f"lin{k}").model((fx - fy) ** 2).mean(dim=(2, 3))
        return total[:, 0]


def _read(path: Path) -> dict[str, torch.Tensor]:
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(str(path))
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError, SafetensorError) as exc:
        raise UserError(f"{path}: not a readable weights file ({type(exc).__name__})") from None
    if not isinstance(state, dict):
        raise UserError(f"{path}: expected a state_dict (a dict of tensors), got {type(state).__name__}")
    return state


def _trunk_key(key: str) -> str | None:
    """torchvision `features.N.p` or lpips `net.sliceK.N.p` -> our `net.N.p`; anything else -> None."""
    m = re.fullmatch(r"(?:features|net\.slice[1-5])\.(\d+)\.(weight|bias)", key)
    return f"net.{m.group(1)}.{m.group(2)}" if m else None


def load_lpips(path: str | Path) -> LPIPS:
    """LPIPS from a directory (alex.pth + alexnet-owt-7be5be79.pth) or one combined file (module docstring)."""
    path = Path(path)
    if path.is_dir():
        missing = [name for name in (LIN_FILE, TRUNK_FILE) if not (path / name).is_file()]
        if missing:
            raise FileNotFoundError(
                f"{path} lacks {' and '.join(missing)} (the LPIPS linear heads and the AlexNet trunk)")
        state = {**_read(path / TRUNK_FILE), **_read(path / LIN_FILE)}
    elif path.is_file():
        state = _read(path)
    else:
        raise FileNotFoundError(f"no LPIPS weights at {path}")
    model = LPIPS()
    wanted = model.state_dict()
    loaded = {}
    for key, value in state.items():
        name = key if re.fullmatch(r"lin[0-4]\.model\.1\.weight", key) else _trunk_key(key)
        if name is not None:
            loaded[name] = value
    missing = sorted(set(wanted) - set(loaded))
    if missing:
        raise UserError(f"{path}: LPIPS weights lack {', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''}")
    for name, value in loaded.items():
        if tuple(value.shape) != tuple(wanted[name].shape):
            raise UserError(f"{path}: {name} has shape {tuple(value.shape)}, expected {tuple(wanted[name].shape)}")
    model.load_state_dict({k: v.float() for k, v in loaded.items()})
    return model


@torch.no_grad()
def lpips_video(model: LPIPS, pred: torch.Tensor, target: torch.Tensor, *, batch_frames: int = 64) -> float:
    """Mean LPIPS over frames of uint8 (or [0, 1] float) videos [B, F, H, W, 3]."""
    def frames(v):
        v = v.reshape(-1, *v.shape[-3:]).permute(0, 3, 1, 2)
        v = v.float() / 255 if not v.is_floating_point() else v.float()
        return v * 2 - 1

    p, t = frames(pred), frames(target)
    if min(p.shape[-2:]) < 31:  # conv1 (11/4) and three 3/2 poolings need at least 31 pixels
        raise ValueError(f"frames of {p.shape[-2]}x{p.shape[-1]} are too small for the AlexNet trunk (31x31 at least)")
    values = [model(p[i:i + batch_frames], t[i:i + batch_frames]) for i in range(0, len(p), batch_frames)]
    return float(torch.cat(values).double().mean())
