"""Analytical FLOP count of a training step of the conditioned model, and MFU.

Counted: matrix multiplies (2 FLOPs per multiply-add), convolutions as the matmuls they are, and the two
products of every attention (QK^T and AV). Elementwise work, norms and softmax are not counted, as in
torch's FlopCounterMode and in the usual MFU convention. Per sample, with N video tokens (latent frames x
H/2 x W/2 after the 1x2x2 patch), L text tokens, width d, FFN width f:

- A DiT block forward: self-attention projections 8Nd^2 and products 4N^2 d; text cross-attention
  q/out 4Nd^2, k/v over the text 4Ld^2, products 4NLd; FFN 4Ndf.
- An adapter (VACE) block: the same, plus its output projection 2Nd^2 (and the first block's input
  projection 2Nd^2), plus the decoupled cross-attention to the 2K condition tokens: 4Nd^2 + 4(2K)d^2 +
  4N(2K)d.
- Around them: the patch embeddings of the latents and of the 96-channel VACE context, the output
  projection, the time and text embedders; the encoders (a [CLS] transformer layer each over the
  prompt, the motion and object trajectories and the CLIP patches) and the CLUB estimator are small.

Backward, by what needs a gradient: a linear layer costs its forward once more for the weight gradient
if it is trained, and once more for the input gradient if its input needs one; an attention product
costs twice its forward. So the 15 adapter blocks cost about 2x forward; the 29 frozen DiT blocks after
the first hint (blocks 1..29; block 0 sees no trainable input) cost about 1x (input gradients only)
plus 2x of their attention products; DiT block 0, the patch embedding and the embedders cost nothing.
The frozen blocks' text k/v projections need no gradient at all. Activation checkpointing re-runs the
forward of every block that is back-propagated, and fused attention recomputes QK^T in its backward
(2.5x its forward in all, as torch's counter has it); both are hardware FLOPs, which model FLOPs (MFU's
numerator) leave out.

At the paper's setting (81 frames at 480x832: 21x30x52 = 32,760 tokens, L = 512) this gives about
1.2 PFLOP per sample of model FLOPs, three quarters of it in the attention products (`python -m
model.flops`). tests/test_flops.py checks the count against FlopCounterMode on small shapes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from core.clip_shape import PATCH, latent_shape, shape_problem

# Dense bf16 peak (no sparsity) per device; override with train.peak_tflops.
PEAK_TFLOPS = {"H100": 989.0, "H200": 989.0, "A100": 312.0, "L40S": 362.0, "B200": 2250.0}


@dataclass
class Dims:
    tokens: int  # N, video tokens per sample
    text_tokens: int  # L
    dim: int  # d
    ffn: int  # f
    layers: int
    vace_layers: list[int]
    in_channels: int
    vace_in_channels: int
    out_channels: int
    patch: int  # p_t * p_h * p_w
    freq_dim: int
    text_dim: int
    cond_tokens: int  # 2K
    embed_dim: int  # encoder width w
    image_tokens: int
    image_dim: int
    motion_tokens: int  # frames x hands
    object_tokens: int  # frames x objects
    club_hidden: int
    club_steps: int = 1  # the estimator's learning passes per sample (club.estimator_steps)


@dataclass
class StepFlops:
    forward: dict[str, float] = field(default_factory=dict)
    backward: dict[str, float] = field(default_factory=dict)
    recompute: float = 0.0  # activation checkpointing: block forwards run again in backward
    attention_recompute: float = 0.0  # fused (flash) attention recomputes QK^T in its backward
    attention: float = 0.0  # attention products, forward + backward

    @property
    def model(self) -> float:
        """Model FLOPs per sample (forward + backward, no recompute)."""
        return sum(self.forward.values()) + sum(self.backward.values())

    @property
    def hardware(self) -> float:
        """What the device executes: model FLOPs plus both recomputes."""
        return self.model + self.recompute + self.attention_recompute


def _lin(n: float, i: float, o: float) -> float:
    return 2.0 * n * i * o


def _attn(nq: float, nk: float, d: float) -> float:
    return 4.0 * nq * nk * d


def _encoder_layer(n: int, w: int) -> tuple[float, float]:
    """(linear FLOPs, attention products) of one nn.TransformerEncoderLayer (FFN 4w) over n tokens."""
    return _lin(n, w, 3 * w) + _lin(n, w, w) + _lin(n, w, 4 * w) + _lin(n, 4 * w, w), _attn(n, n, w)


def step_flops(d: Dims, *, checkpointing: bool = False) -> StepFlops:
    """FLOPs of one sample's training step (see the module doc)."""
    n, L, c, f, k2, w = d.tokens, d.text_tokens, d.dim, d.ffn, d.cond_tokens, d.embed_dim
    out = StepFlops()
    fw, bw = out.forward, out.backward

    self_proj, self_core = 4 * _lin(n, c, c), _attn(n, n, c)
    text_q_o, text_kv, text_core = 2 * _lin(n, c, c), 2 * _lin(L, c, c), _attn(n, L, c)
    ffn = _lin(n, c, f) + _lin(n, f, c)
    dit_lin, dit_core = self_proj + text_q_o + text_kv + ffn, self_core + text_core
    cond_lin, cond_core = 2 * _lin(n, c, c) + 2 * _lin(k2, c, c), _attn(n, k2, c)
    n_vace = len(d.vace_layers)
    adapter_lin = n_vace * (dit_lin + _lin(n, c, c) + cond_lin) + _lin(n, c, c)  # + proj_out each, proj_in once
    adapter_core = n_vace * (dit_core + cond_core)

    fw["dit_blocks"] = d.layers * (dit_lin + dit_core)
    fw["adapter_blocks"] = adapter_lin + adapter_core
    fw["patch_embeddings"] = _lin(n, d.in_channels * d.patch, c) + _lin(n, d.vace_in_channels * d.patch, c)
    fw["output_projection"] = _lin(n, c, d.out_channels * d.patch)
    fw["embedders"] = (_lin(1, d.freq_dim, c) + _lin(1, c, c) + _lin(1, c, 6 * c) + _lin(L, d.text_dim, c)
                       + _lin(L, c, c))
    fw["condition_tokens"] = 2 * _lin(1, d.embed_dim, k2 // 2 * c)

    enc_in = [(L, d.text_dim), (d.motion_tokens, 10), (d.object_tokens, 9), (d.image_tokens, d.image_dim)]
    enc_proj = sum(_lin(t, i, w) for t, i in enc_in)
    enc_layers = [_encoder_layer(t + 1, w) for t, _ in enc_in]
    enc_lin, enc_core = sum(x for x, _ in enc_layers), sum(y for _, y in enc_layers)
    fuse = _lin(1, 3 * w, 2 * w) + _lin(1, 2 * w, w)
    fw["encoders"] = enc_proj + enc_lin + enc_core + fuse
    h, e = d.club_hidden, d.embed_dim
    club_head = _lin(1, e, h) + _lin(1, h, h) + _lin(1, h, e)
    fw["club"] = (d.club_steps + 1) * (2 * club_head)  # learning loss (each estimator step) and bound, two heads each

    # Backward. The frozen DiT blocks after the first hint: input gradients of their linears except the
    # text k/v (input and weights frozen), both products' gradients.
    first = min(d.vace_layers)
    n_back = d.layers - first - 1
    bw["dit_blocks"] = n_back * ((dit_lin - text_kv) + 2 * dit_core)
    # Adapter blocks: weight and input gradients, except the text k/v (weights only) and the first block's
    # input projection of the frozen latent tokens (weights and its own control input).
    bw["adapter_blocks"] = 2 * adapter_lin - n_vace * text_kv + 2 * adapter_core
    bw["patch_embeddings"] = _lin(n, d.vace_in_channels * d.patch, c)  # the VACE one: weight gradients only
    bw["output_projection"] = _lin(n, c, d.out_channels * d.patch)  # input gradients only
    bw["condition_tokens"] = 2 * fw["condition_tokens"]
    bw["encoders"] = enc_proj + 2 * (enc_lin + fuse) + 2 * enc_core  # first projections: weights only
    # learning: weight gradients only, no input gradient; bound: input gradients only
    bw["club"] = d.club_steps * (2 * (2 * club_head) - 2 * _lin(1, e, h)) + 2 * club_head
    out.attention = d.layers * dit_core + adapter_core + 2 * (n_back * dit_core + adapter_core)
    out.attention_recompute = 0.5 * (n_back * dit_core + adapter_core + enc_core)
    if checkpointing:
        out.recompute = n_back * (dit_lin + dit_core) + adapter_lin + adapter_core
    return out


def dims_from_model(model, *, latent_frames: int, latent_height: int, latent_width: int, text_tokens: int,
                    image_tokens: int, motion_tokens: int, object_tokens: int, club_hidden: int = 128,
                    club_steps: int = 1) -> Dims:
    """Dims of a ConditionedVACE (its backbone config and encoder sizes) at a latent shape."""
    cfg = model.backbone.config
    p_t, p_h, p_w = cfg.patch_size
    return Dims(
        tokens=latent_frames // p_t * (latent_height // p_h) * (latent_width // p_w),
        text_tokens=text_tokens,
        dim=cfg.num_attention_heads * cfg.attention_head_dim,
        ffn=cfg.ffn_dim,
        layers=cfg.num_layers,
        vace_layers=list(cfg.vace_layers),
        in_channels=cfg.in_channels,
        vace_in_channels=cfg.vace_in_channels,
        out_channels=cfg.out_channels,
        patch=p_t * p_h * p_w,
        freq_dim=cfg.freq_dim,
        text_dim=cfg.text_dim,
        cond_tokens=2 * model.cond_tokens.num_tokens,
        embed_dim=model.cond_tokens.task.in_features,
        image_tokens=image_tokens,
        image_dim=model.embodiment_encoder.encoder.proj.in_features,
        motion_tokens=motion_tokens,
        object_tokens=object_tokens,
        club_hidden=club_hidden,
        club_steps=club_steps,
    )


def mfu(flops_per_second: float, peak_tflops: float) -> float:
    return flops_per_second / (peak_tflops * 1e12)


def peak_tflops_of(device_name: str) -> float | None:
    """The dense bf16 peak of a device from its name (torch.cuda.get_device_name), or None."""
    for key, value in PEAK_TFLOPS.items():
        if key in device_name:
            return value
    return None


def setting(preset: str = "wan2.1-vace-1.3b", *, frames: int = 81, height: int = 480, width: int = 832,
            embed_dim: int = 64, num_cond_tokens: int = 4) -> Dims:
    """Dims of a preset at a clip shape (frames 4k+1, sides multiples of 16), read from the preset's dimensions:
    the real one with a 512-token prompt and CLIP ViT-H/14 at 224 (257 tokens), the tiny one with its own."""
    from model import presets

    c = presets.transformer_config(preset)
    if preset == presets.REAL_PRESET:
        text_tokens, image_tokens, image_dim = presets.REAL_MAX_TEXT_LEN, 257, 1280
    else:
        clip = presets.TINY_CLIP
        text_tokens, image_dim = presets.TINY_MAX_TEXT_LEN, clip["hidden_size"]
        image_tokens = (clip["image_size"] // clip["patch_size"]) ** 2 + 1
    latent_frames, latent_height, latent_width = latent_shape(frames, height, width)
    return Dims(tokens=latent_frames * (latent_height // PATCH) * (latent_width // PATCH), text_tokens=text_tokens,
                dim=c["num_attention_heads"] * c["attention_head_dim"], ffn=c["ffn_dim"], layers=c["num_layers"],
                vace_layers=list(c["vace_layers"]), in_channels=16, vace_in_channels=96, out_channels=16, patch=4,
                freq_dim=c["freq_dim"], text_dim=c["text_dim"], cond_tokens=2 * num_cond_tokens, embed_dim=embed_dim,
                image_tokens=image_tokens, image_dim=image_dim, motion_tokens=frames * 2, object_tokens=frames,
                club_hidden=128)


def paper_setting() -> Dims:
    """81 frames at 480x832 with Wan2.1-VACE-1.3B, a 512-token prompt, CLIP ViT-H/14 at 224 (257 tokens)."""
    return setting()


def main(argv: list[str] | None = None) -> None:
    """python -m model.flops [--preset P] [--frames F --height H --width W]: the FLOP count per sample of a
    training step at that preset and shape (default: the paper's setting), by part, and its floor per card."""
    from core.cli import Parser
    from core.config import PRESETS
    from core.config_io import AT_LEAST_1, Domain

    parser = Parser(prog="python -m model.flops", description=main.__doc__)
    parser.add_argument("--preset", default="wan2.1-vace-1.3b", choices=list(PRESETS))
    parser.add_argument("--frames", type=AT_LEAST_1.arg(int), default=81, help="frames per clip (4k+1)")
    parser.add_argument("--height", type=Domain(lo=16).arg(int), default=480, help="a multiple of 16")
    parser.add_argument("--width", type=Domain(lo=16).arg(int), default=832, help="a multiple of 16")
    parser.add_argument("--no-checkpointing", action="store_true", help="count without activation-checkpoint recompute")
    args = parser.parse_args(argv)
    problem = shape_problem(args.frames, args.height, args.width, names=("--frames", "--height", "--width"))
    if problem:
        parser.error(problem)
    dims = setting(args.preset, frames=args.frames, height=args.height, width=args.width)
    s = step_flops(dims, checkpointing=not args.no_checkpointing)
    shape = f"{args.preset} at {args.frames}x{args.height}x{args.width} ({dims.tokens:,} tokens)"
    print(f"{shape}, per sample: model {s.model / 1e15:.4g} PFLOP (attention products "
          f"{s.attention / s.model:.0%}), with activation-checkpoint recompute {s.hardware / 1e15:.4g} PFLOP")
    for name in s.forward:
        print(f"  {name:<18} forward {s.forward[name] / 1e12:11.4g} TFLOP  "
              f"backward {s.backward.get(name, 0) / 1e12:11.4g} TFLOP")
    for card, peak in PEAK_TFLOPS.items():
        print(f"  floor on {card:<5} ({peak:.0f} TFLOP/s dense bf16): {s.model / (peak * 1e12):.4g} s per sample "
              "at 100% MFU")


if __name__ == "__main__":
    main()
