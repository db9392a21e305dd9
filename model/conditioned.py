"""The conditioned model: frozen Wan2.1-VACE backbone + trainable adapter, encoders and condition tokens.

Adapter = one `WanVACETransformerBlock` per VACE layer, copied from the pretrained VACE branch
(with the VACE patch embedding), which it replaces: hint_i is added to the output of DiT block
`vace_layers[i]`, scaled by `vace_scale`, exactly as in `WanVACETransformer3DModel.forward`.
z_task and z_emb become `num_cond_tokens` tokens of model width each; every adapter block reads
them through a decoupled cross-attention (IP-Adapter style; a `WanAttention` initialised from the
block's text cross-attention) whose output starts at exactly zero: times a gate initialised to zero,
or through a zero-initialised output projection (`DecoupledCrossAttention`, model.injection). Closed, the
model is pretrained VACE, bit for bit, for every kind (tests/test_model.py checks it).

State-dict names: the copied parts keep diffusers' names (`vace_blocks.N.*`,
`vace_patch_embedding.*`) so that they load into a plain `WanVACETransformer3DModel`; the new
parts sit under `cond_attn.*`, `cond_tokens.*`, `task_encoder.*`, `embodiment_encoder.*`.
The frozen backbone lives under `backbone.*` and is never part of an export.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import types
from dataclasses import dataclass

import torch
from diffusers import WanVACETransformer3DModel
from diffusers.models.transformers.transformer_wan import WanAttention, WanAttnProcessor
from diffusers.models.transformers.transformer_wan_vace import WanVACETransformerBlock
from torch import nn
from torch.utils.checkpoint import checkpoint

from model.encoders import EmbodimentEncoder, TaskEncoder

# The conditioning modules' version, recorded in an export: a change to what the trainable parts compute or
# how their weights are named bumps it, and the loader refuses an export of another version.
CONDITIONING_VERSION = 1
TRAINABLE_PREFIXES = ("vace_patch_embedding.", "vace_blocks.", "cond_attn.", "cond_tokens.", "task_encoder.",
                      "embodiment_encoder.")


INJECTIONS = ("gate", "channel_gate", "zero_proj")


class DecoupledCrossAttention(nn.Module):
    """A second cross-attention to the condition tokens whose output starts at exactly zero.

    `kind` says how it starts closed and how it opens (docs/architecture.md, "Conditioning injection"):
    - "gate": the output times a scalar gate initialised to zero. AdamW moves the gate by about the learning
      rate per step, so the injection can open no faster than lr x steps.
    - "channel_gate": a gate per channel of the output, initialised to zero (the same bound per channel).
    - "zero_proj": no gate; the attention's output projection (to_out) is initialised to zero, the ControlNet
      way. Each of its dim x dim weights moves by about the learning rate per step, so the output grows with
      the width, not with one scalar.
    The attention is otherwise a copy of the block's text cross-attention (IP-Adapter).
    """

    def __init__(self, text_attn: WanAttention, kind: str = "gate"):
        super().__init__()
        if kind not in INJECTIONS:
            raise ValueError(f"injection: {kind!r} is not one of {INJECTIONS}")
        dim = text_attn.to_out[0].out_features
        self.kind = kind
        self.attn = WanAttention(
            dim=dim,
            heads=text_attn.heads,
            dim_head=text_attn.inner_dim // text_attn.heads,
            eps=text_attn.norm_q.eps,
            processor=WanAttnProcessor(),
            is_cross_attention=True,
        )
        self.attn.load_state_dict(text_attn.state_dict())
        if kind == "zero_proj":
            nn.init.zeros_(self.attn.to_out[0].weight)
            nn.init.zeros_(self.attn.to_out[0].bias)
        else:
            self.gate = nn.Parameter(torch.zeros(1 if kind == "gate" else dim))
        # While `record` is set (recording_injection), each call appends RMS(output) / RMS(residual stream) to
        # `ratios`; the adapter block sets `stream_norm` before the call.
        self.record = False
        self.ratios: list[torch.Tensor] = []
        self.stream_norm: torch.Tensor | None = None

    def forward(self, hidden_states: torch.Tensor, cond_tokens: torch.Tensor) -> torch.Tensor:
        out = self.attn(hidden_states, cond_tokens, None, None)
        if self.kind != "zero_proj":
            out = self.gate * out
        if self.record:
            self.ratios.append(_rms(out) / self.stream_norm.clamp_min(1e-12))
        return out


class ConditionTokens(nn.Module):
    """(z_task [B, E], z_emb [B, E]) -> [B, 2K, dim]: K tokens from each embedding."""

    def __init__(self, *, embed_dim: int, dim: int, num_tokens: int):
        super().__init__()
        self.task = nn.Linear(embed_dim, num_tokens * dim)
        self.emb = nn.Linear(embed_dim, num_tokens * dim)
        self.norm = nn.LayerNorm(dim)
        self.num_tokens, self.dim = num_tokens, dim

    def forward(self, z_task: torch.Tensor, z_emb: torch.Tensor) -> torch.Tensor:
        b = z_task.shape[0]
        tokens = torch.cat(
            [self.task(z_task).view(b, self.num_tokens, self.dim), self.emb(z_emb).view(b, self.num_tokens, self.dim)],
            dim=1,
        )
        return self.norm(tokens)


def rms_norm_at_input_dtype(norm: nn.RMSNorm, x: torch.Tensor) -> torch.Tensor:
    """`nn.RMSNorm.forward` with its weight cast to the input's dtype, as autocast casts a Linear's weight and
    FSDP2's MixedPrecisionPolicy casts every parameter. Installed on the adapter's trainable (float32) norms: a
    bf16 activation beside a float32 weight leaves the fused kernel for the unfused composite (PyTorch warns
    "Mismatch dtype between input and weight"), and a single process would compute what 8 FSDP2 ranks do not."""
    weight = norm.weight
    if weight is not None and weight.dtype != x.dtype:
        weight = weight.to(x.dtype)
    return torch.nn.functional.rms_norm(x, norm.normalized_shape, weight, norm.eps)


def adapter_block_forward(
    block: WanVACETransformerBlock,
    hidden_states: torch.Tensor,
    encoder_hidden_states: torch.Tensor,
    control_hidden_states: torch.Tensor,
    temb: torch.Tensor,
    rotary_emb: torch.Tensor,
    cond_tokens: torch.Tensor,
    cond_attn: DecoupledCrossAttention,
) -> tuple[torch.Tensor, torch.Tensor]:
    """`WanVACETransformerBlock.forward`, op for op, plus the gated decoupled cross-attention.

    Installed as each adapter block's own `forward` (see ConditionedVACE), so that the block is run
    through `block(...)`: module hooks (FSDP2's all-gather and reshard, activation checkpointing) see
    it as one call, and the decoupled cross-attention, a module of its own, is called inside it.
    """
    if block.proj_in is not None:
        control_hidden_states = block.proj_in(control_hidden_states)
        control_hidden_states = control_hidden_states + hidden_states

    shift_msa, scale_msa, gate_msa, c_shift_msa, c_scale_msa, c_gate_msa = (
        block.scale_shift_table.to(temb.device) + temb.float()
    ).chunk(6, dim=1)

    norm_hidden_states = (block.norm1(control_hidden_states.float()) * (1 + scale_msa) + shift_msa).type_as(
        control_hidden_states
    )
    attn_output = block.attn1(norm_hidden_states, None, None, rotary_emb)
    control_hidden_states = (control_hidden_states.float() + attn_output * gate_msa).type_as(control_hidden_states)

    norm_hidden_states = block.norm2(control_hidden_states.float()).type_as(control_hidden_states)
    attn_output = block.attn2(norm_hidden_states, encoder_hidden_states, None, None)
    control_hidden_states = control_hidden_states + attn_output
    # The only addition to the VACE block: exactly zero while the injection is closed.
    if cond_attn.record:  # the residual stream the injection is added to, for cond_ratio
        cond_attn.stream_norm = _rms(control_hidden_states)
    control_hidden_states = control_hidden_states + cond_attn(norm_hidden_states, cond_tokens).type_as(
        control_hidden_states
    )

    norm_hidden_states = (block.norm3(control_hidden_states.float()) * (1 + c_scale_msa) + c_shift_msa).type_as(
        control_hidden_states
    )
    ff_output = block.ffn(norm_hidden_states)
    control_hidden_states = (control_hidden_states.float() + ff_output.float() * c_gate_msa).type_as(
        control_hidden_states
    )
    # proj_out of a [B, L, D] input is a view of its 2-D matmul; FSDP2 warns of a view returned by a unit (an
    # in-place op on it would skip the all-gather), so the hint leaves the block as a tensor of its own. The copy
    # is one [B, L, D] tensor per block; nothing here changes a hint in place.
    return block.proj_out(control_hidden_states).clone(), control_hidden_states


@dataclass
class ModelOutput:
    pred: torch.Tensor  # [B, 16, T', H', W'] flow-matching velocity (noise - latents)
    z_task: torch.Tensor  # [B, E]
    z_emb: torch.Tensor  # [B, E]


class ConditionedVACE(nn.Module):
    def __init__(
        self,
        backbone: WanVACETransformer3DModel,
        *,
        text_dim: int,
        image_dim: int,
        embed_dim: int = 64,
        encoder_heads: int = 4,
        num_cond_tokens: int = 4,
        vace_scale: float = 1.0,
        injection: str = "gate",
    ):
        super().__init__()
        dim = backbone.config.num_attention_heads * backbone.config.attention_head_dim
        self.vace_layers = list(backbone.config.vace_layers)
        self.vace_scale = vace_scale
        self.activation_checkpointing = "none"  # "none", "full" or "selective" (see `_run`)

        # Copy the VACE branch out of the backbone, then drop it there: the adapter replaces it.
        self.vace_patch_embedding = copy.deepcopy(backbone.vace_patch_embedding).float()
        self.vace_blocks = copy.deepcopy(backbone.vace_blocks).float()
        del backbone.vace_blocks, backbone.vace_patch_embedding
        self.backbone = backbone.requires_grad_(False).eval()

        self.injection = injection
        self.cond_attn = nn.ModuleList(DecoupledCrossAttention(block.attn2, injection)
                                       for block in self.vace_blocks).float()
        for block in self.vace_blocks:
            block.forward = types.MethodType(adapter_block_forward, block)
        for module in (*self.vace_blocks.modules(), *self.cond_attn.modules()):
            if isinstance(module, nn.RMSNorm):
                module.forward = types.MethodType(rms_norm_at_input_dtype, module)
        self.cond_tokens = ConditionTokens(embed_dim=embed_dim, dim=dim, num_tokens=num_cond_tokens)
        self.task_encoder = TaskEncoder(text_dim=text_dim, width=embed_dim, num_heads=encoder_heads)
        self.embodiment_encoder = EmbodimentEncoder(image_dim=image_dim, width=embed_dim, num_heads=encoder_heads)

    def train(self, mode: bool = True) -> "ConditionedVACE":
        super().train(mode)
        self.backbone.eval()  # frozen: never in training mode
        return self

    def trainable_named_parameters(self) -> list[tuple[str, nn.Parameter]]:
        return [(n, p) for n, p in self.named_parameters() if not n.startswith("backbone.")]

    def trainable_state_dict(self) -> dict[str, torch.Tensor]:
        return {k: v for k, v in self.state_dict().items() if k.startswith(TRAINABLE_PREFIXES)}

    def encode(self, *, text_features, text_mask, motion, objects, image_features) -> tuple[torch.Tensor, torch.Tensor]:
        z_task = self.task_encoder(
            text_features=text_features.float(), text_mask=text_mask, motion=motion.float(), objects=objects.float()
        )
        return z_task, self.embodiment_encoder(image_features.float())

    def _run(self, fn, *args):
        policy = self.activation_checkpointing
        if policy == "none" or not torch.is_grad_enabled():
            return fn(*args)
        if policy == "full":
            return checkpoint(fn, *args, use_reentrant=False)
        if policy == "selective":
            return checkpoint(fn, *args, use_reentrant=False, context_fn=_selective_contexts)
        raise ValueError(f"activation_checkpointing: {policy!r} is not none, full or selective")

    def set_attention_backend(self, name: str) -> None:
        """One diffusers attention backend (attention_dispatch.AttentionBackendName) for the backbone, the
        adapter and the decoupled cross-attentions; raises ValueError naming what is unknown or missing."""
        from diffusers.models.modeling_utils import ModelMixin

        try:  # ModelMixin's method only walks self.modules(), which a plain nn.Module has too
            ModelMixin.set_attention_backend(self, name)
        except (ValueError, RuntimeError, ImportError) as e:
            raise ValueError(f"attention backend {name!r}: {' '.join(str(e).split())}") from None

    def compile_blocks(self, **options) -> None:
        """torch.compile in place: each frozen DiT block whole, and the attention and MLP modules of each adapter
        block (the adapter block itself is an FSDP2 unit whose hooks stay outside the compiled code)."""
        for block in self.backbone.blocks:
            block.compile(**options)
        for block, cond_attn in zip(self.vace_blocks, self.cond_attn):
            for module in (block.attn1, block.attn2, block.ffn, cond_attn):
                module.compile(**options)

    def denoise(
        self,
        *,
        latents: torch.Tensor,
        timestep: torch.Tensor,
        text_features: torch.Tensor,
        vace_context: torch.Tensor,
        cond_tokens: torch.Tensor,
        vace_scale: float | None = None,
    ) -> torch.Tensor:
        """`WanVACETransformer3DModel.forward` with the adapter in place of the VACE branch."""
        bb = self.backbone
        dtype = bb.patch_embedding.weight.dtype
        scale = self.vace_scale if vace_scale is None else vace_scale
        batch_size, _, num_frames, height, width = latents.shape
        p_t, p_h, p_w = bb.config.patch_size

        rotary_emb = bb.rope(latents)
        hidden_states = bb.patch_embedding(latents.to(dtype)).flatten(2).transpose(1, 2)

        control = self.vace_patch_embedding(vace_context.to(self.vace_patch_embedding.weight.dtype))
        control = control.flatten(2).transpose(1, 2)
        padding = control.new_zeros(batch_size, hidden_states.size(1) - control.size(1), control.size(2))
        control = torch.cat([control, padding], dim=1)

        temb, timestep_proj, encoder_hidden_states, _ = bb.condition_embedder(timestep, text_features.to(dtype), None)
        timestep_proj = timestep_proj.unflatten(1, (6, -1))

        hints = []
        for block, cond_attn in zip(self.vace_blocks, self.cond_attn):
            hint, control = self._run(
                block, hidden_states, encoder_hidden_states, control, timestep_proj, rotary_emb, cond_tokens, cond_attn
            )
            hints.append(hint)

        hints = iter(hints)
        for i, block in enumerate(bb.blocks):
            hidden_states = self._run(block, hidden_states, encoder_hidden_states, timestep_proj, rotary_emb)
            if i in self.vace_layers:
                hidden_states = hidden_states + (next(hints) * scale).to(hidden_states.dtype)

        shift, shift_scale = (bb.scale_shift_table.to(temb.device) + temb.unsqueeze(1)).chunk(2, dim=1)
        hidden_states = (bb.norm_out(hidden_states.float()) * (1 + shift_scale) + shift).type_as(hidden_states)
        hidden_states = bb.proj_out(hidden_states)
        hidden_states = hidden_states.reshape(
            batch_size, num_frames // p_t, height // p_h, width // p_w, p_t, p_h, p_w, -1
        )
        # diffusers flattens three times, which leaves a view of the permuted copy; one reshape makes the same
        # copy and returns it as a tensor of its own (FSDP2 warns of a view returned by the model).
        return hidden_states.permute(0, 7, 1, 4, 2, 5, 3, 6).reshape(
            batch_size, -1, num_frames // p_t * p_t, height // p_h * p_h, width // p_w * p_w)

    def forward(
        self,
        *,
        latents: torch.Tensor,
        timestep: torch.Tensor,
        text_features: torch.Tensor,
        text_mask: torch.Tensor,
        vace_context: torch.Tensor,
        motion: torch.Tensor,
        objects: torch.Tensor,
        image_features: torch.Tensor,
        vace_scale: float | None = None,
    ) -> ModelOutput:
        z_task, z_emb = self.encode(
            text_features=text_features,
            text_mask=text_mask,
            motion=motion,
            objects=objects,
            image_features=image_features,
        )
        pred = self.denoise(
            latents=latents,
            timestep=timestep,
            text_features=text_features,
            vace_context=vace_context,
            cond_tokens=self.cond_tokens(z_task, z_emb),
            vace_scale=vace_scale,
        )
        return ModelOutput(pred=pred, z_task=z_task, z_emb=z_emb)


@functools.cache
def _saved_ops() -> frozenset:
    """The ops whose outputs selective checkpointing keeps: the matmuls and fused attention kernels (the
    FLOPs); everything else in a block is cheap to recompute and expensive to keep."""
    aten = torch.ops.aten
    names = ["mm", "addmm", "bmm", "baddbmm", "_scaled_dot_product_flash_attention",
             "_scaled_dot_product_efficient_attention", "_scaled_dot_product_cudnn_attention",
             "_scaled_dot_product_flash_attention_for_cpu", "_flash_attention_forward", "_efficient_attention_forward"]
    return frozenset(getattr(aten, n).default for n in names if hasattr(aten, n))


def _selective_policy(ctx, op, *args, **kwargs):
    from torch.utils.checkpoint import CheckpointPolicy

    return CheckpointPolicy.MUST_SAVE if op in _saved_ops() else CheckpointPolicy.PREFER_RECOMPUTE


def _selective_contexts():
    from torch.utils.checkpoint import create_selective_checkpoint_contexts

    return create_selective_checkpoint_contexts(_selective_policy)


# The trainable parameters' groups (optim.groups.<name>; the names are core.config.PARAM_GROUP_NAMES): each
# trainable parameter is in exactly one.
PARAM_GROUPS = {
    "gate": "the injection gates (cond_attn.N.gate; none with model.injection=zero_proj)",
    "cond_attn": "the decoupled cross-attentions (cond_attn.N.attn.*), their zero-initialised to_out included",
    "cond_tokens": "the projection of z_task and z_emb to condition tokens (cond_tokens.*)",
    "encoders": "the task and embodiment encoders (task_encoder.*, embodiment_encoder.*)",
    "vace": "the adapter blocks copied from VACE (vace_blocks.*, vace_patch_embedding.*)",
}


def param_group(name: str) -> str:
    """The PARAM_GROUPS entry of a trainable parameter's name (FSDP/compile wrappers' prefixes ignored)."""
    name = name.replace("_orig_mod.", "").replace("_checkpoint_wrapped_module.", "")
    if name.startswith("cond_attn."):
        return "gate" if name.endswith(".gate") else "cond_attn"
    for prefix, group in (("cond_tokens.", "cond_tokens"), ("task_encoder.", "encoders"),
                          ("embodiment_encoder.", "encoders"), ("vace_blocks.", "vace"),
                          ("vace_patch_embedding.", "vace")):
        if name.startswith(prefix):
            return group
    raise ValueError(f"{name}: not a trainable parameter of the conditioned model")


def _rms(x: torch.Tensor) -> torch.Tensor:
    return x.detach().float().pow(2).mean().sqrt()


@contextlib.contextmanager
def recording_injection(model: "ConditionedVACE"):
    """Within the block, every call of the model records, per adapter block, cond_ratio: the RMS of the decoupled
    cross-attention's output over the RMS of the residual stream it is added to (device tensors, no host sync);
    `injection_ratios(model)` averages the calls recorded since the block began."""
    for a in model.cond_attn:
        a.record, a.ratios = True, []
    try:
        yield
    finally:
        for a in model.cond_attn:
            a.record = False


def injection_ratios(model: "ConditionedVACE") -> torch.Tensor:
    """cond_ratio per adapter block [blocks], averaged over the calls of the last `recording_injection`."""
    return torch.stack([torch.stack(a.ratios).mean() for a in model.cond_attn])


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
