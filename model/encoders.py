"""The trainable task and embodiment encoders (paper Sec. 3.3; docs/architecture.md, "Task and embodiment encoders").

Each branch is the paper's "[CLS] + one self-attention layer of width 64": a linear projection of
its input tokens, a learnable [CLS] token prepended, one pre-norm transformer encoder layer, and
the [CLS] output. The task encoder fuses three branches (UMT5 prompt features, hand motion,
object trajectory) with an MLP; the embodiment encoder reads CLIP patch features.
"""

from __future__ import annotations

import math

import torch
from torch import nn

MOTION_DIM = 10  # per frame and hand: position 3, 6-D rotation 6, grip 1
OBJECT_DIM = 9  # per frame and object: position 3, 6-D rotation 6
MAX_SLOTS = 8  # hands or objects per frame


def sinusoidal(positions: torch.Tensor, dim: int) -> torch.Tensor:
    """[...] integer positions -> [..., dim] sin/cos features (frame index within a clip)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=positions.device) / half)
    angles = positions.float().unsqueeze(-1) * freqs
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class CLSEncoder(nn.Module):
    """Tokens [B, N, in_dim] -> [B, width]: projection, [CLS], one self-attention layer."""

    def __init__(self, *, in_dim: int, width: int, num_heads: int):
        super().__init__()
        self.proj = nn.Linear(in_dim, width)
        self.cls = nn.Parameter(torch.randn(1, 1, width) * 0.02)
        self.layer = nn.TransformerEncoderLayer(
            width, num_heads, dim_feedforward=4 * width, dropout=0.0, batch_first=True, norm_first=True
        )
        self.norm = nn.LayerNorm(width)

    def forward(
        self, tokens: torch.Tensor, *, pad_mask: torch.Tensor | None = None, pos: torch.Tensor | None = None
    ) -> torch.Tensor:
        x = self.proj(tokens)
        if pos is not None:
            x = x + pos
        x = torch.cat([self.cls.expand(x.shape[0], -1, -1).to(x.dtype), x], dim=1)
        if pad_mask is not None:  # True = padding; the [CLS] position is never padded
            pad_mask = torch.cat([pad_mask.new_zeros(pad_mask.shape[0], 1), pad_mask], dim=1)
        return self.norm(self.layer(x, src_key_padding_mask=pad_mask)[:, 0])


class TrajectoryEncoder(nn.Module):
    """Per-frame, per-slot vectors [B, F, S, D] -> [B, width], one token per (frame, slot)."""

    def __init__(self, *, in_dim: int, width: int, num_heads: int):
        super().__init__()
        self.encoder = CLSEncoder(in_dim=in_dim, width=width, num_heads=num_heads)
        self.slot = nn.Embedding(MAX_SLOTS, width)
        self.width = width

    def forward(self, values_bfsd: torch.Tensor) -> torch.Tensor:
        b, f, s, _ = values_bfsd.shape
        if s > MAX_SLOTS:
            raise ValueError(f"{s} hands/objects per frame; the encoder supports at most {MAX_SLOTS}")
        frame = sinusoidal(torch.arange(f, device=values_bfsd.device), self.width)  # [F, W]
        pos = frame[:, None, :] + self.slot.weight[:s][None, :, :]  # [F, S, W]
        # Explicit widths: a clip without objects (s = 0: ingest output before data.trajectories) is [CLS] alone.
        tokens = values_bfsd.reshape(b, f * s, values_bfsd.shape[-1])
        return self.encoder(tokens, pos=pos.reshape(1, f * s, self.width).to(tokens.dtype))


class TaskEncoder(nn.Module):
    """z_task = MLP([text CLS, motion CLS, object CLS]) from (prompt features, hand motion, object trajectory)."""

    def __init__(self, *, text_dim: int, width: int = 64, num_heads: int = 4):
        super().__init__()
        self.text = CLSEncoder(in_dim=text_dim, width=width, num_heads=num_heads)
        self.motion = TrajectoryEncoder(in_dim=MOTION_DIM, width=width, num_heads=num_heads)
        self.objects = TrajectoryEncoder(in_dim=OBJECT_DIM, width=width, num_heads=num_heads)
        self.fuse = nn.Sequential(nn.Linear(3 * width, 2 * width), nn.GELU(), nn.Linear(2 * width, width))

    def forward(
        self,
        *,
        text_features: torch.Tensor,
        text_mask: torch.Tensor,
        motion: torch.Tensor,
        objects: torch.Tensor,
    ) -> torch.Tensor:
        parts = [
            self.text(text_features, pad_mask=~text_mask),
            self.motion(motion),
            self.objects(objects),
        ]
        return self.fuse(torch.cat(parts, dim=-1))


class EmbodimentEncoder(nn.Module):
    """z_emb from the CLIP patch features of a static end-effector image."""

    def __init__(self, *, image_dim: int, width: int = 64, num_heads: int = 4):
        super().__init__()
        self.encoder = CLSEncoder(in_dim=image_dim, width=width, num_heads=num_heads)

    def forward(self, image_features: torch.Tensor) -> torch.Tensor:
        return self.encoder(image_features)
