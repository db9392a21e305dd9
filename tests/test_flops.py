"""The analytical FLOP model against torch's FlopCounterMode on small shapes, and the paper-setting figure."""

from __future__ import annotations

import copy

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop_count, sdpa_flop_count

from model.flops import dims_from_model, paper_setting, step_flops
from model.frozen import build_frozen
from model.conditioned import ConditionedVACE


def _cpu_sdpa(query, key, value, *args, out_shape=None, **kwargs) -> int:
    return sdpa_flop_count(query, key, value)


def _cpu_sdpa_backward(grad_out, query, key, value, *args, out_shape=None, **kwargs) -> int:
    return sdpa_backward_flop_count(grad_out, query, key, value)


# FlopCounterMode knows the CUDA attention kernels; on CPU SDPA dispatches to a kernel it does not
# register, so its standard formulas are mapped onto that kernel here.
CPU_SDPA = {
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_sdpa,
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward: _cpu_sdpa_backward,
}


def _counted(fn) -> int:
    counter = FlopCounterMode(display=False, custom_mapping=CPU_SDPA)
    with counter:
        fn()
    return counter.get_total_flops()


@pytest.fixture(scope="module")
def tiny():
    backbone, frozen = build_frozen(preset="tiny", pretrained=None, image_encoder=None, max_text_len=None, seed=0)
    return backbone, frozen


@pytest.mark.parametrize("frames, size, checkpointing", [(3, 8, False), (2, 12, False), (3, 8, True)])
def test_analytical_count_matches_flop_counter(tiny, frames, size, checkpointing):
    backbone, _ = tiny
    model = ConditionedVACE(copy.deepcopy(backbone), text_dim=32, image_dim=32, embed_dim=64, num_cond_tokens=4)
    model.activation_checkpointing = "full" if checkpointing else "none"
    g = torch.Generator().manual_seed(0)
    inputs = dict(
        latents=torch.randn(1, 16, frames, size, size, generator=g),
        timestep=torch.tensor([500.0]),
        text_features=torch.randn(1, 16, 32, generator=g),
        text_mask=torch.ones(1, 16, dtype=torch.bool),
        vace_context=torch.randn(1, 96, frames, size, size, generator=g),
        motion=torch.randn(1, 5, 1, 10, generator=g),
        objects=torch.randn(1, 5, 1, 9, generator=g),
        image_features=torch.randn(1, 17, 32, generator=g),
    )
    out = {}
    forward = _counted(lambda: out.setdefault("o", model(**inputs)))
    o = out["o"]
    loss = o.pred.square().mean() + o.z_task.square().sum() + o.z_emb.square().sum()
    backward = _counted(loss.backward)
    dims = dims_from_model(model, latent_frames=frames, latent_height=size, latent_width=size, text_tokens=16,
                           image_tokens=17, motion_tokens=5, object_tokens=5)
    s = step_flops(dims, checkpointing=checkpointing)
    ours_forward = sum(v for k, v in s.forward.items() if k != "club")
    ours_backward = sum(v for k, v in s.backward.items() if k != "club") + s.recompute + s.attention_recompute
    assert ours_forward == pytest.approx(forward, rel=1e-9)
    # Exact without checkpointing. With it, torch stops a block's recompute once the tensors its backward
    # needs are back (early stop): a frozen block's last FFN projection, which needs no saved input, may be
    # skipped. The model counts the whole recompute, an upper bound within 2% of the backward here.
    assert ours_backward == pytest.approx(backward, rel=0.02 if checkpointing else 1e-9)
    assert ours_backward >= backward


def test_paper_setting_is_about_1_2_pflop_three_quarters_attention():
    s = step_flops(paper_setting())
    assert s.model == pytest.approx(1.2e15, rel=0.03)
    assert 0.70 < s.attention / s.model < 0.80
    assert step_flops(paper_setting(), checkpointing=True).hardware > s.model * 1.3


def test_the_command_takes_the_preset_and_shape_it_is_given(capsys):
    """`python -m model.flops --preset tiny ...` counts the preset and shape it is given, not the paper's setting."""
    from model.flops import main, setting

    backbone, frozen = build_frozen(preset="tiny", pretrained=None, image_encoder=None, max_text_len=None, seed=0)
    model = ConditionedVACE(backbone, text_dim=frozen.text_dim, image_dim=frozen.image_dim, embed_dim=64,
                            encoder_heads=4, num_cond_tokens=4)
    built = dims_from_model(model, latent_frames=5, latent_height=8, latent_width=8, text_tokens=16, image_tokens=17,
                            motion_tokens=17 * 2, object_tokens=17)
    assert setting("tiny", frames=17, height=64, width=64) == built
    assert setting() == paper_setting()
    main(["--preset", "tiny", "--frames", "17", "--height", "64", "--width", "64"])
    tiny = capsys.readouterr().out.splitlines()[0]
    assert tiny.startswith("tiny at 17x64x64 (80 tokens), per sample: model ")
    main([])
    assert capsys.readouterr().out.splitlines()[0].startswith("wan2.1-vace-1.3b at 81x480x832 (32,760 tokens)")
    for bad in (["--preset", "huge"], ["--frames", "0"], ["--height", "100"]):
        with pytest.raises(SystemExit) as exc:
            main(bad)
        assert exc.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1
