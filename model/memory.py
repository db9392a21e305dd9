"""An estimate of a training step's memory per GPU: weights, optimizer state, sharding buffers, activations.

What is counted, per GPU (bytes, what torch.cuda.max_memory_allocated reports; the CUDA context, ~0.5-1 GB,
and allocator fragmentation come on top):

- frozen backbone (the Wan DiT without its VACE branch): replicated on every GPU in `frozen_bytes` per
  parameter (bf16: 2; Wan's float32 modules, norms and modulation tables, are under 0.1% and left out);
- frozen encoders (VAE, UMT5, CLIP) when the shards are raw: replicated, same dtype; with precomputed shards
  they are not loaded. Their own transient memory while encoding (the VAE at full resolution) is not counted;
- trainable parts (adapter, decoupled cross-attentions, encoders, condition tokens): float32 master weights
  (4 B), float32 gradients (4 B) and the two AdamW moments (8 B), 16 B per parameter, divided by the world
  size under FSDP2; under DeepSpeed ZeRO-2 the bf16 module (2 B) is replicated and the rest sharded; in one
  process nothing is sharded;
- buffers: FSDP2 all-gathers each unit's bf16 compute copy (the current and the prefetched unit, 2 x 2 B per
  parameter of the largest unit) and reduce-scatters its float32 gradients (4 B); without FSDP the bf16 casts of
  the trainable weights under autocast (2 B per trainable parameter);
- activations (`activation_bytes`): what autograd saves per block, per video token, in 2-byte values of the
  model width d and FFN width f (a float32 tensor counts twice), measured with
  `torch.autograd.graph.saved_tensors_hooks` on one block at the real width (d = 1536; f = 8960 and 4480, to
  separate the two) in bf16 with PyTorch SDPA (flash kernel: q, k, v, output and log-sum-exp are kept):

      policy none:       frozen DiT block 18.2 d + 1 f (its weights need no gradient, so its linears keep
                         no inputs);  adapter block 42.2 d + 2 f (+1 d for the first block's proj_in)
      policy selective:  what is kept = outputs of the matmuls and attention kernels:
                         DiT block 9.0 d + 1 f, adapter block 13.05 d + 1 f (+1 d for the first), plus inputs
      policy full:       the block's inputs: 1 d per back-propagated block
      outside blocks:    3.25 d (patch-embedded latents shared by the adapter blocks, the output norm's
                         float32 input); 2.1 d without checkpointing
      per text token:    2 d per block kept (7 d for an adapter block without checkpointing)

  The frozen DiT block before the first hint is run without a graph (nothing it computes needs a gradient).
  With checkpointing the peak is in the backward, in one of two phases: (a) at its start, everything saved
  plus one DiT block recomputed; (b) when the adapter blocks are back-propagated (autograd runs them after
  every DiT block: they were recorded first), the adapter blocks' saved inputs, the gradients of the 15 hints
  (1 d each) and one adapter block recomputed. Both add two float32 gradient tensors of the block in flight
  (4 d). Without checkpointing the peak is at the end of the forward.

The coefficients are re-measured by tests/test_preflight.py on a few blocks of the real width. The figure is
an estimate: the GPU benchmark's measured peak (bench/device_check.sh) is the one to trust when there is one.
"""

from __future__ import annotations

from dataclasses import dataclass

DIT_SAVED = (18.2, 1.0)  # (per d, per f) per token: a DiT block without checkpointing
ADAPTER_SAVED = (42.2, 2.0)
DIT_KEPT_SELECTIVE = (9.0, 1.0)
ADAPTER_KEPT_SELECTIVE = (13.05, 1.0)
FIRST_ADAPTER_EXTRA = 1.0  # its proj_in: input kept (none), output kept (selective)
BLOCK_INPUT = 1.0
OUTSIDE = {"none": 2.1, "full": 3.25, "selective": 3.25}
TEXT_PER_BLOCK = {"dit": 2.0, "adapter_none": 7.0, "adapter_kept": 2.0}
HINT_GRAD = 1.0
GRADS_IN_FLIGHT = 4.0
VALUE_BYTES = 2


@dataclass
class ActivationShape:
    tokens: int  # video tokens per sample (after the patch)
    text_tokens: int
    batch: int  # samples per micro-batch on this GPU
    dim: int
    ffn: int
    dit_backprop: int  # DiT blocks after the first hint (back-propagated through)
    adapter_blocks: int


def _lin(coeffs: tuple[float, float], s: ActivationShape) -> float:
    return coeffs[0] * s.dim + coeffs[1] * s.ffn


def _saved_per_token(s: ActivationShape, policy: str) -> float:
    """Values per video token that autograd holds at the end of the forward."""
    blocks = s.dit_backprop + s.adapter_blocks
    if policy == "none":
        return (s.dit_backprop * _lin(DIT_SAVED, s) + s.adapter_blocks * _lin(ADAPTER_SAVED, s)
                + FIRST_ADAPTER_EXTRA * s.dim + OUTSIDE["none"] * s.dim)
    kept = blocks * BLOCK_INPUT * s.dim + OUTSIDE[policy] * s.dim
    if policy == "selective":
        kept += (s.dit_backprop * _lin(DIT_KEPT_SELECTIVE, s) + s.adapter_blocks * _lin(ADAPTER_KEPT_SELECTIVE, s)
                 + FIRST_ADAPTER_EXTRA * s.dim)
    return kept


def _text_values(s: ActivationShape, policy: str) -> float:
    """Values per sample in the text tokens (the cross-attention keys and values' inputs)."""
    if policy == "full":
        return 0.0
    adapter = TEXT_PER_BLOCK["adapter_none" if policy == "none" else "adapter_kept"]
    return s.text_tokens * s.dim * (s.dit_backprop * TEXT_PER_BLOCK["dit"] + s.adapter_blocks * adapter)


def saved_bytes(s: ActivationShape, policy: str) -> float:
    """Bytes autograd holds at the end of one micro-batch's forward (what tests/test_preflight.py measures)."""
    return VALUE_BYTES * s.batch * (s.tokens * _saved_per_token(s, policy) + _text_values(s, policy))


def activation_bytes(s: ActivationShape, policy: str) -> float:
    """Peak activation bytes of one micro-batch under `policy` (none | full | selective; see the module doc)."""
    if policy not in OUTSIDE:
        raise ValueError(f"activation checkpointing policy {policy!r} is not one of {sorted(OUTSIDE)}")
    per_token = _saved_per_token(s, policy)
    if policy != "none":
        recompute_dit, recompute_adapter = _lin(DIT_SAVED, s), _lin(ADAPTER_SAVED, s) + FIRST_ADAPTER_EXTRA * s.dim
        if policy == "selective":  # the kept matmul outputs are not computed again
            recompute_dit -= _lin(DIT_KEPT_SELECTIVE, s)
            recompute_adapter -= _lin(ADAPTER_KEPT_SELECTIVE, s) + FIRST_ADAPTER_EXTRA * s.dim
        adapters_kept = (per_token - s.dit_backprop * BLOCK_INPUT * s.dim
                         - (s.dit_backprop * _lin(DIT_KEPT_SELECTIVE, s) if policy == "selective" else 0.0))
        phase_a = per_token + recompute_dit
        phase_b = adapters_kept + s.adapter_blocks * HINT_GRAD * s.dim + recompute_adapter
        per_token = max(phase_a, phase_b) + GRADS_IN_FLIGHT * s.dim
    return VALUE_BYTES * s.batch * (s.tokens * per_token + _text_values(s, policy))


@dataclass
class MemoryEstimate:
    frozen_backbone: float
    frozen_encoders: float
    trainable_state: float
    buffers: float
    activations: float

    @property
    def total(self) -> float:
        return self.frozen_backbone + self.frozen_encoders + self.trainable_state + self.buffers + self.activations


def estimate_memory(*, frozen_params: int, encoder_params: int, trainable_params: int, largest_unit_params: int,
                    world: int, parallelism: str, frozen_bytes: int, shape: ActivationShape,
                    policy: str) -> MemoryEstimate:
    """Bytes per GPU of a training step (the module doc states what is counted and how)."""
    if parallelism == "fsdp":
        state = 16 * trainable_params / world
        buffers = (2 * 2 + 4) * largest_unit_params
    elif parallelism == "deepspeed":
        state = 2 * trainable_params + 14 * trainable_params / world
        buffers = 2 * trainable_params / world  # its bf16 gradient partition before the float32 accumulation
    else:
        state = 16 * trainable_params
        buffers = 2 * trainable_params
    return MemoryEstimate(frozen_backbone=frozen_bytes * frozen_params, frozen_encoders=frozen_bytes * encoder_params,
                          trainable_state=state, buffers=buffers, activations=activation_bytes(shape, policy))
