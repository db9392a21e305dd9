"""Op-level audit of one training step: FLOPs by op and dtype, what runs in float32, what upcasts, host syncs.

    python -m bench.audit [--preset wan2.1-vace-1.3b] [--frames 5 --height 64 --width 64] [--batch 2]
                          [--checkpointing none|full|selective] [--dtype bf16|fp32] [--loop] [key=value ...]
    torchrun --nproc_per_node 2 -m bench.audit --loop --frames 5 --height 32 --width 32   # the loop, 2 ranks

Runs the trainer's own step (train/step.py, built as bench.train builds it: the conditioned model at the preset's
dimensions with random weights, the frozen backbone cast as training casts it, random precomputed-kind batches)
once to warm up, then once under a TorchDispatchMode that sees every aten op below autograd and autocast, i.e.
with the dtypes the kernels get. It prints

- FLOPs by op and dtype (matmuls, convolutions and attention, forward and backward, with torch.utils.flop_counter's
  formulas; the CPU's flash attention counted as SDPA) and the share of those FLOPs in bf16;
- every matmul, convolution or attention that does not run in bf16, with its FLOPs and where it is called from
  (the first frame in this package or diffusers);
- the upcasts: casts from bf16 to float32, with their elements and call sites;
- the calls that would make the host wait for the GPU on CUDA (`.item()`, `bool(tensor)`, boolean indexing,
  `nonzero`, `masked_select`, `unique`, a copy to the CPU, `.tolist()`: data-dependent results), with their call
  sites.

`--loop` audits one iteration of the trainer's own loop instead (train/trainer.py `Trainer.iteration`: the step, its
agreement with the other ranks, the logged metrics, the flags; a logging step, no checkpoint due) of a run on the
synthetic world written for it and precomputed (data/precompute.py: as for the step, the frozen encoders' work is
not the step's), on as many processes as it is launched on (torchrun): what a run does each step. Its report is
rank 0's.

On CPU the step runs in bf16 as it would on a GPU (autocast, `--dtype bf16`, the default); the GPU check
(bench/device_check.sh) prints the same table on the device. At the real preset (1.3B parameters, 5x64x64, batch 2)
the audit took 25 min and 19 GB of memory on one thread of the 2-core machine (bf16 matmuls are slow on a CPU).
"""

from __future__ import annotations

import collections
import itertools
import os
import traceback
import warnings

import torch
from torch.utils import flop_counter
from torch.utils._python_dispatch import TorchDispatchMode

from bench.train import bench_config, build_step, check_shape, random_batches, step_arguments
from core.cli import Parser
from core.config_io import ConfigError

aten = torch.ops.aten
# aten ops below autograd on CPU that the flop counter's registry lacks, with the formula that counts them
_SDPA_CPU = getattr(aten, "_scaled_dot_product_flash_attention_for_cpu", None)
_SDPA_CPU_BACKWARD = getattr(aten, "_scaled_dot_product_flash_attention_for_cpu_backward", None)
# Calls whose result the host must read back on CUDA (a synchronisation inside the step).
SYNCS = {"_local_scalar_dense": ".item() / bool() / float() of a tensor", "nonzero": "nonzero (data-dependent shape)",
         "masked_select": "masked_select (data-dependent shape)", "unique": "unique", "_unique2": "unique",
         "unique_dim": "unique", "unique_consecutive": "unique", "equal": "torch.equal", "is_nonzero": "bool()"}
_OWN = ("core/", "model/", "data/", "train/", "checkpoints/", "inference/", "evaluation/", "diffusers/")


def _call_site(stack: list | None = None) -> str:
    """The innermost frame of this package or diffusers that led to the op (file:line function)."""
    for frame in reversed(stack if stack is not None else traceback.extract_stack()):
        name = frame.filename.replace(os.sep, "/")
        if any(part in name for part in _OWN) and "bench/audit.py" not in name:
            short = name.split("site-packages/")[-1] if "site-packages/" in name else os.path.relpath(name)
            return f"{short}:{frame.lineno} {frame.name}"
    return "?"


def _in_optimizer(stack: list) -> bool:
    """Called from torch.optim: AdamW (neither fused nor capturable, as here) keeps its step counters on the host
    on CUDA too, so reading them makes no wait."""
    return any("torch/optim/" in f.filename.replace(os.sep, "/") for f in stack)


def _dtype(args) -> str:
    """The floating dtype of an op's tensor inputs ('bf16', 'fp32', 'bf16+fp32', ...)."""
    names = {"torch.bfloat16": "bf16", "torch.float32": "fp32", "torch.float16": "fp16", "torch.float64": "fp64"}
    seen = sorted({names.get(str(a.dtype), str(a.dtype)) for a in args
                   if isinstance(a, torch.Tensor) and a.is_floating_point()})
    return "+".join(seen) or "-"


class Audit(TorchDispatchMode):
    """Records FLOPs per (op, dtype), the non-bf16 heavy ops and the upcasts by call site, and the host syncs."""

    def __init__(self):
        super().__init__()
        self.flops: collections.Counter = collections.Counter()  # (op, dtype) -> FLOPs
        self.calls: collections.Counter = collections.Counter()  # (op, dtype) -> calls
        self.exceptions: collections.Counter = collections.Counter()  # (op, dtype, site) -> FLOPs
        self.upcasts: collections.Counter = collections.Counter()  # site -> elements cast bf16 -> fp32
        self.syncs: collections.Counter = collections.Counter()  # (what, site) -> calls
        self.host_only: collections.Counter = collections.Counter()  # what -> calls inside torch.optim

    def _flops(self, func, args, kwargs, out) -> int:
        packet = func.overloadpacket
        if packet in flop_counter.flop_registry:
            return int(flop_counter.flop_registry[packet](*args, **kwargs, out_val=out))
        if packet is _SDPA_CPU:  # q, k, v [B, H, L, E]
            return int(flop_counter.sdpa_flop_count(args[0].shape, args[1].shape, args[2].shape))
        if packet is _SDPA_CPU_BACKWARD:  # grad_out, q, k, v
            return int(flop_counter.sdpa_backward_flop_count(args[0].shape, args[1].shape, args[2].shape,
                                                             args[3].shape))
        return 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        name = func.overloadpacket.__name__
        flops = self._flops(func, args, kwargs, out)
        if flops:
            # attention by its query (its backward also takes the float32 log-sum-exp it saved), the rest by every
            # input
            query = {_SDPA_CPU: 0, _SDPA_CPU_BACKWARD: 1}.get(func.overloadpacket)
            dtype = _dtype([*args, *kwargs.values()] if query is None else [args[query]])
            self.flops[(name, dtype)] += flops
            self.calls[(name, dtype)] += 1
            if dtype != "bf16":
                self.exceptions[(name, dtype, _call_site())] += flops
        if name == "_to_copy" and isinstance(args[0], torch.Tensor) and args[0].dtype == torch.bfloat16 and (
                kwargs.get("dtype") == torch.float32):
            self.upcasts[_call_site()] += args[0].numel()
        if name in SYNCS or (name == "index" and any(isinstance(i, torch.Tensor) and i.dtype == torch.bool
                                                     for i in (args[1] if len(args) > 1 else ()))):
            what, stack = (SYNCS.get(name, "indexing by a boolean mask (data-dependent shape)"),
                           traceback.extract_stack())
            if _in_optimizer(stack):
                self.host_only[what] += 1
            else:
                self.syncs[(what, _call_site(stack))] += 1
        elif name in ("_to_copy", "copy_") and _device_to_host(func, args, kwargs, out):
            self.syncs[("copy to the CPU", _call_site())] += 1
        return out

    def __enter__(self):
        # `.tolist()` and `.numpy()` read a tensor without an aten op: on CUDA they copy to the host (counted above as
        # such), on a CPU-only run they are counted here, as the same wait they would be on a GPU.
        self._patched = {}
        if not torch.cuda.is_available():
            for name in ("tolist", "numpy"):
                real = getattr(torch.Tensor, name)
                self._patched[name] = real

                def reading(tensor, *args, _real=real, _name=name, **kwargs):
                    self.syncs[(f".{_name}() of a tensor (a copy to the host on CUDA)", _call_site())] += 1
                    return _real(tensor, *args, **kwargs)

                setattr(torch.Tensor, name, reading)
        return super().__enter__()

    def __exit__(self, *exc):
        for name, real in self._patched.items():
            setattr(torch.Tensor, name, real)
        return super().__exit__(*exc)

    def heavy_share(self, dtype: str = "bf16") -> float:
        total = sum(self.flops.values())
        return sum(f for (_, d), f in self.flops.items() if d == dtype) / total if total else float("nan")


def _device_to_host(func, args, kwargs, out) -> bool:
    """A copy from an accelerator to the CPU (never true on a CPU-only run)."""
    src = args[1] if func.overloadpacket.__name__ == "copy_" else args[0]
    dst = args[0] if func.overloadpacket.__name__ == "copy_" else out
    return (isinstance(src, torch.Tensor) and isinstance(dst, torch.Tensor) and src.device.type != "cpu"
            and dst.device.type == "cpu")


def audit_step(cfg, device: torch.device, dtype: torch.dtype) -> tuple[Audit, list[str]]:
    """One warm-up step, then one audited step; returns the audit and the warnings the audited step raised."""
    stepper = build_step(cfg, device)
    batches = random_batches(cfg, device, dtype)
    counter = itertools.count()
    stepper(batches, next(counter))
    audit = Audit()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with audit:
            stepper(batches, next(counter))
    return audit, sorted({str(w.message).split("(Triggered")[0].strip() for w in caught})


def audit_loop(cfg, out: str) -> tuple[Audit, list[str], int]:
    """One warm-up iteration of the trainer's loop, then one audited one (a logging step), on this launch's ranks;
    returns the audit, the warnings and the number of processes. `out`: where the run and its shards go."""
    from data.synthetic.shards import write_dataset
    from train.metrics_log import MetricsLog
    from train.preemption import PreemptionFlag
    from train.progress import Progress
    from train.trainer import Trainer

    from pathlib import Path

    from data.precompute import precompute_shard
    from data.shards import list_shards
    from model import build

    rank = int(os.environ.get("RANK", 0))
    raw, shards = os.path.join(out, f"raw-rank-{rank}"), Path(out) / f"shards-rank-{rank}"  # each rank its own copy
    d = cfg.data
    write_dataset(out=raw, num_clips=16, seed=0, frames=d.num_frames, height=d.height, width=d.width,
                  image_size=32, clips_per_shard=8)
    # Precomputed, as the step's audit: the frozen encoders' work (and its host reads) happens before training.
    _, frozen = build.frozen_models(cfg.model, torch.device("cpu"))
    shards.mkdir(parents=True, exist_ok=True)
    for url in list_shards(raw):
        precompute_shard(url, shards / Path(url).name, cfg, frozen, torch.device("cpu"))
    del frozen
    cfg.data.shards, cfg.train.output_dir, cfg.train.resume = str(shards), os.path.join(out, "run"), "never"
    cfg.train.max_steps, cfg.logging.every, cfg.logging.progress = 3, 1, False
    trainer = Trainer(cfg)
    log = MetricsLog(trainer.run_dir, cfg, enabled=trainer.rank == 0, echo=lambda line: None)
    flag = PreemptionFlag()
    loop = trainer.loop(flag, Progress(total=3, initial=0, enabled=False), log)
    batches = iter(trainer.stream)
    trainer.iteration(loop, batches)
    audit = Audit()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with audit:
            trainer.iteration(loop, batches)
    trainer.stepper.loop = None
    trainer.close()
    return audit, sorted({str(w.message).split("(Triggered")[0].strip() for w in caught}), trainer.world


def _gflop(flops: float) -> str:
    return f"{flops / 1e9:.3f}"


def report(audit: Audit, warned: list[str], *, title: str) -> str:
    total = sum(audit.flops.values())
    lines = [title, "", f"matmul / convolution / attention FLOPs in the step: {_gflop(total)} GFLOP; in bf16: "
             f"{audit.heavy_share():.2%}", "", f"{'op':<52} {'dtype':<10} {'calls':>6} {'GFLOP':>10} {'share':>7}"]
    for (name, dtype), flops in sorted(audit.flops.items(), key=lambda kv: -kv[1]):
        lines.append(f"{name:<52} {dtype:<10} {audit.calls[(name, dtype)]:>6} {_gflop(flops):>10} "
                     f"{flops / total:>7.2%}")
    lines += ["", "not in bf16 (op, dtype, call site: GFLOP, share):"]
    for (name, dtype, site), flops in sorted(audit.exceptions.items(), key=lambda kv: -kv[1]):
        lines.append(f"  {name} {dtype} at {site}: {_gflop(flops)} ({flops / total:.3%})")
    if not audit.exceptions:
        lines.append("  none")
    lines += ["", "upcasts bf16 -> float32 (call site: elements):"]
    for site, elements in audit.upcasts.most_common():
        lines.append(f"  {site}: {elements:,}")
    if not audit.upcasts:
        lines.append("  none")
    syncs = sum(audit.syncs.values())
    lines += ["", f"host synchronisations the step would make on CUDA: {syncs}"]
    for (what, site), n in audit.syncs.most_common():
        lines.append(f"  {n} x {what} at {site}")
    for what, n in audit.host_only.most_common():
        lines.append(f"  (not counted: {n} x {what} in torch.optim, of AdamW's step counters, host tensors on CUDA)")
    lines += ["", f"warnings in the audited step: {len(warned)}", *(f"  {w[:200]}" for w in warned)]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = Parser(prog="python -m bench.audit", description=__doc__.split("\n\n")[0])
    step_arguments(parser, batch="2", steps=1, checkpointing="none")
    parser.add_argument("--loop", action="store_true", help="audit one iteration of the trainer's loop (the step, "
                        "its agreement, metrics and flags) on this launch's ranks, on a synthetic shard set")
    parser.add_argument("--out", default=None, help="with --loop: where its run and shards go (default: a folder "
                        "under /tmp named by the launch's port)")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="run-config overrides (core/config.py)")
    args = parser.parse_args(argv)
    check_shape(parser, args)
    if len(args.batch) != 1:
        parser.error(f"--batch: one batch size, got {','.join(map(str, args.batch))}")
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    args.bf16 = (args.dtype or "bf16") == "bf16"
    args.attention_backend = None
    dtype = torch.bfloat16 if args.bf16 else torch.float32
    try:
        cfg = bench_config(args, args.batch[0])
    except ConfigError as exc:
        parser.error(str(exc))
    name = torch.cuda.get_device_name() if device.type == "cuda" else f"CPU ({os.cpu_count()} cores)"
    if args.loop:
        import tempfile

        from core import distributed as dist_utils

        out = args.out or os.path.join(tempfile.gettempdir(), f"xembody-audit-{os.environ.get('MASTER_PORT', 'one')}")
        audit, warned, world = audit_loop(cfg, out)
        if dist_utils.rank() == 0:
            print(report(audit, warned, title=(
                f"audit of one iteration of the training loop on rank 0 of {world} processes: {name}, torch "
                f"{torch.__version__}, preset {args.preset}, {args.frames}x{args.height}x{args.width}, batch "
                f"{args.batch[0]} per process, a logging step")))
        dist_utils.shutdown()
        return 0
    audit, warned = audit_step(cfg, device, dtype)
    print(report(audit, warned, title=(
        f"audit of one training step: {name}, torch {torch.__version__}, preset {args.preset}, "
        f"{args.frames}x{args.height}x{args.width}, batch {args.batch[0]}, backbone {dtype}, checkpointing "
        f"{args.checkpointing}, estimator steps {cfg.club.estimator_steps}")))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
