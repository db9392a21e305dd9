"""Process-group helpers and the collectives of the training step (no model, no data).

accelerate launches the processes and owns the process group (NCCL on GPUs, gloo on CPUs); the model is
sharded by model/parallelize.py. Replicated modules (the CLUB estimator) are made identical with
`broadcast_module` and their gradients averaged with `average_gradients`.

Contrastive losses and the CLUB bound see the global batch through `gather_with_grad`, whose backward
sums the gradient of every rank's (identical) loss and keeps this rank's slice, so that FSDP's
gradient averaging yields exactly the single-process gradient of the global-batch loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


def is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def world_size() -> int:
    return dist.get_world_size() if is_distributed() else 1


def rank() -> int:
    return dist.get_rank() if is_distributed() else 0


def broadcast_module(module: nn.Module, src: int = 0) -> None:
    """Make a replicated module identical on every rank (rank src's values)."""
    if not is_distributed():
        return
    with torch.no_grad():
        for tensor in list(module.parameters()) + list(module.buffers()):
            dist.broadcast(tensor.data, src)


def average_gradients(module: nn.Module) -> None:
    """All-reduce the gradients of a replicated module and divide by the world size."""
    if not is_distributed():
        return
    grads = [p.grad for p in module.parameters() if p.grad is not None]
    if not grads:
        return
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= dist.get_world_size()
    offset = 0
    for g in grads:
        g.copy_(flat[offset : offset + g.numel()].view_as(g))
        offset += g.numel()


class _GatherWithGrad(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        ctx.rank, ctx.n = dist.get_rank(), x.shape[0]
        parts = [torch.empty_like(x) for _ in range(dist.get_world_size())]
        dist.all_gather(parts, x.contiguous())
        return torch.cat(parts)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        grad = grad.contiguous()
        dist.all_reduce(grad)  # every rank computed the same global loss: sum their gradients
        return grad[ctx.rank * ctx.n : (ctx.rank + 1) * ctx.n]


def gather_with_grad(x: torch.Tensor) -> torch.Tensor:
    """[n, ...] per rank -> [world * n, ...] on every rank, differentiable (see the module doc)."""
    if not is_distributed():
        return x
    return _GatherWithGrad.apply(x)


def gather(x: torch.Tensor) -> torch.Tensor:
    """All-gather without gradient (labels, detached embeddings)."""
    if not is_distributed():
        return x
    parts = [torch.empty_like(x) for _ in range(dist.get_world_size())]
    dist.all_gather(parts, x.contiguous())
    return torch.cat(parts)


def all_true(flag: bool, device: torch.device) -> bool:
    """True on every rank only if `flag` is True on every rank (one tiny all-reduce)."""
    if not is_distributed():
        return flag
    t = torch.tensor([0 if flag else 1], device=device)
    dist.all_reduce(t)
    return int(t.item()) == 0


@dataclass
class Agreement:
    """What the ranks agreed on at one step (`agree`), on the host."""

    nonfinite_ranks: list[int]  # the ranks whose values were not all finite
    flags: dict[str, bool]  # each flag: set on any rank
    means: dict[str, float]  # each value averaged over the ranks
    maxima: dict[str, float]  # each value's largest over the ranks
    per_rank: dict[str, list[float]]  # each value of every rank, by rank

    @property
    def finite(self) -> bool:
        return not self.nonfinite_ranks


def agree(*, finite: torch.Tensor | bool, flags: dict[str, bool], means: dict, maxima: dict,
          device: torch.device, per_rank: dict | None = None) -> Agreement:
    """A step's one host synchronisation, on any number of ranks: this rank's finiteness (a 0-d tensor, not read
    here), its flags (host bools) and its scalars (0-d device tensors or floats) go into one float64 row, which is
    all-gathered into [world, K] and read once; the host then derives which ranks were not finite, which flags any
    rank set, the means and maxima, and each `per_rank` value of every rank. Every rank passes the same keys."""
    per_rank = per_rank or {}
    names = [sorted(flags), sorted(means), sorted(maxima), sorted(per_rank)]
    on_device, on_host = [], []
    for i, (group, values) in enumerate(zip(names, (flags, means, maxima, per_rank))):
        for k in group:
            v = values[k]
            (on_device if isinstance(v, torch.Tensor) else on_host).append((i, k, v))
    host = torch.tensor([1.0 if v is True else 0.0 if v is False else float(v) for _, _, v in on_host],
                        dtype=torch.float64)
    parts = [torch.as_tensor(finite, device=device).reshape(1).to(torch.float64)]
    parts += [v.detach().reshape(1).to(device, torch.float64) for _, _, v in on_device]
    parts.append(host.to(device, non_blocking=True))
    row = torch.cat(parts)
    if is_distributed():
        rows = torch.empty(dist.get_world_size() * row.numel(), dtype=row.dtype, device=device)
        # gloo takes a flat output; all_gather_single is all_gather_into_tensor's name from torch 2.13 on
        gather = getattr(dist, "all_gather_single", dist.all_gather_into_tensor)
        gather(rows, row)
        rows = rows.view(-1, row.numel())
    else:
        rows = row.reshape(1, -1)
    table = rows.tolist()  # the one read
    order = [(i, k) for i, k, _ in on_device] + [(i, k) for i, k, _ in on_host]
    column = {key: 1 + j for j, key in enumerate(order)}
    world = len(table)

    def values(i: int, k: str) -> list[float]:
        return [r[column[(i, k)]] for r in table]

    return Agreement(
        nonfinite_ranks=[r for r, row_ in enumerate(table) if row_[0] != 1.0],
        flags={k: any(v != 0.0 for v in values(0, k)) for k in names[0]},
        means={k: sum(values(1, k)) / world for k in names[1]},
        maxima={k: max(values(2, k)) for k in names[2]},
        per_rank={k: values(3, k) for k in names[3]},
    )


def any_true_each(flags: list[bool], device: torch.device) -> list[bool]:
    """For each flag, whether it is set on any rank (one all-reduce for all of them)."""
    if not is_distributed():
        return list(flags)
    t = torch.tensor([1 if f else 0 for f in flags], device=device)
    dist.all_reduce(t)
    return [bool(v) for v in t.tolist()]


def mean_across_ranks(values: dict, device: torch.device) -> dict[str, float]:
    """Floats (or 0-d tensors) averaged over the ranks, as floats; a collective when distributed."""
    return _reduce_floats(values, device, dist.ReduceOp.SUM, mean=True)


def max_across_ranks(values: dict, device: torch.device) -> dict[str, float]:
    """Floats (or 0-d tensors) maximised over the ranks, as floats; a collective when distributed."""
    return _reduce_floats(values, device, dist.ReduceOp.MAX, mean=False)


def _reduce_floats(values: dict, device: torch.device, op, *, mean: bool) -> dict[str, float]:
    values = {k: float(v) for k, v in values.items()}
    if not is_distributed() or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], device=device, dtype=torch.float64)
    dist.all_reduce(t, op=op)
    if mean:
        t /= dist.get_world_size()
    return dict(zip(keys, t.tolist()))


def barrier() -> None:
    if is_distributed():
        dist.barrier()


def shutdown() -> None:
    """Leave the process group cleanly (an abandoned gloo group can abort the interpreter at exit)."""
    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()
