"""The conditioned model against the real Wan2.1-VACE classes.

- with fresh (zero) gates it is the pretrained VACE model, bit for bit, in float32;
- after one training step the frozen parts are bit-identical and every trainable parameter has a
  finite gradient (the gates included);
- the real loading path (a diffusers directory written by save_pretrained) gives an adapter whose
  copied blocks equal the saved `vace_blocks`;
- at the real dimensions (on the meta device) the backbone is 2.15B parameters with a 0.73B VACE branch.
"""

from __future__ import annotations

import copy
import shutil

import pytest
import torch
from safetensors.torch import load_file

from model import presets
from core.config import Config
from model.frozen import build_frozen
from model.conditioned import (INJECTIONS, PARAM_GROUPS, ConditionedVACE, count_parameters, injection_ratios,
                               param_group, recording_injection)
from core.config_io import ConfigError, load_config
from model.build import build
from train.trainer import Trainer


def _model_inputs(backbone, *, batch=2, frames=2, size=8, text_len=presets.TINY_MAX_TEXT_LEN, seed=0):
    g = torch.Generator().manual_seed(seed)
    c = backbone.config
    return dict(
        latents=torch.randn(batch, c.in_channels, frames, size, size, generator=g),
        timestep=torch.tensor([999.0, 250.0][:batch]),
        text_features=torch.randn(batch, text_len, c.text_dim, generator=g),
        vace_context=torch.randn(batch, c.vace_in_channels, frames, size, size, generator=g),
    )


def _plain_forward(plain, x: dict, *, scale: float) -> torch.Tensor:
    """The unmodified WanVACETransformer3DModel forward on the same inputs (the reference)."""
    return plain(
        hidden_states=x["latents"],
        timestep=x["timestep"],
        encoder_hidden_states=x["text_features"],
        control_hidden_states=x["vace_context"],
        control_hidden_states_scale=torch.full((len(plain.config.vace_layers),), scale),
        return_dict=False,
    )[0]


def _conditioned(backbone, frozen, **kw) -> ConditionedVACE:
    return ConditionedVACE(
        backbone,
        text_dim=frozen.text_encoder.config.d_model,
        image_dim=frozen.image_encoder.config.hidden_size,
        **kw,
    )


def _encoder_inputs(frozen, *, batch=2, frames=5, seed=1):
    g = torch.Generator().manual_seed(seed)
    text, mask = frozen.encode_text(["pick up the red cube", "push the blue box left"][:batch])
    image = frozen.encode_image(torch.randint(0, 256, (batch, 40, 40, 3), generator=g, dtype=torch.uint8))
    return dict(
        text_mask=mask,
        motion=torch.randn(batch, frames, 1, 10, generator=g),
        objects=torch.randn(batch, frames, 1, 9, generator=g),
        image_features=image,
    ), text


@pytest.fixture(scope="module")
def tiny():
    backbone, frozen = build_frozen(preset="tiny", pretrained=None, image_encoder=None, max_text_len=None, seed=0)
    return backbone, frozen


@pytest.mark.parametrize("injection", INJECTIONS)
def test_fresh_adapter_is_plain_vace_bit_for_bit(tiny, injection):
    plain, frozen = tiny
    model = _conditioned(copy.deepcopy(plain), frozen, injection=injection).eval()
    x = _model_inputs(plain)
    enc, text = _encoder_inputs(frozen, batch=2)
    x["text_features"] = text  # real UMT5 features: zero beyond each prompt, as in training
    with torch.no_grad():
        reference = _plain_forward(plain, x, scale=1.0)
        ours = model(**x, **enc).pred
    assert ours.shape == reference.shape == x["latents"].shape
    assert torch.equal(ours, reference)


def test_vace_scale_matches_plain_model(tiny):
    plain, frozen = tiny
    model = _conditioned(copy.deepcopy(plain), frozen, vace_scale=0.5).eval()
    x = _model_inputs(plain, batch=1)
    with torch.no_grad():
        reference = _plain_forward(plain, x, scale=0.5)
        ours = model.denoise(**x, cond_tokens=torch.randn(1, 8, 32))
    assert torch.equal(ours, reference)


def _open(model: ConditionedVACE, value: float = 0.5) -> None:
    for attn in model.cond_attn:
        if attn.kind == "zero_proj":
            torch.nn.init.normal_(attn.attn.to_out[0].weight, std=value / 4, generator=torch.Generator().manual_seed(5))
        else:
            attn.gate.fill_(value)


@pytest.mark.parametrize("injection", INJECTIONS)
def test_open_injection_changes_prediction_and_depends_on_condition(tiny, injection):
    plain, frozen = tiny
    model = _conditioned(copy.deepcopy(plain), frozen, injection=injection).eval()
    x = _model_inputs(plain, batch=1)
    tokens = torch.randn(1, 8, 32, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        with recording_injection(model):
            closed = model.denoise(**x, cond_tokens=tokens)
        assert torch.count_nonzero(injection_ratios(model)) == 0
        _open(model)
        with recording_injection(model):
            opened = model.denoise(**x, cond_tokens=tokens)
        ratios = injection_ratios(model)
        other = model.denoise(**x, cond_tokens=tokens.flip(1) * 2)
    assert not torch.allclose(closed, opened)
    assert not torch.allclose(opened, other)
    assert ratios.shape == (len(model.cond_attn),) and bool((ratios > 0).all())
    assert all(not a.record for a in model.cond_attn)


@pytest.mark.parametrize("injection", INJECTIONS)
def test_every_trainable_parameter_is_in_one_group(tiny, injection):
    plain, frozen = tiny
    model = _conditioned(copy.deepcopy(plain), frozen, injection=injection)
    groups = {param_group(n) for n, _ in model.trainable_named_parameters()}
    assert groups == set(PARAM_GROUPS) - ({"gate"} if injection == "zero_proj" else set())
    with pytest.raises(ValueError, match="backbone.blocks.0.attn1.to_q.weight: not a trainable parameter"):
        param_group("backbone.blocks.0.attn1.to_q.weight")


def test_adapter_layout_and_names(tiny):
    plain, frozen = tiny
    model = _conditioned(copy.deepcopy(plain), frozen)
    assert not hasattr(model.backbone, "vace_blocks")  # replaced by the adapter, not run twice
    assert len(model.vace_blocks) == len(model.cond_attn) == len(plain.config.vace_layers)
    names = set(model.trainable_state_dict())
    plain_vace = {k for k in plain.state_dict() if k.startswith(("vace_blocks.", "vace_patch_embedding."))}
    assert plain_vace <= names
    assert all(n.startswith(("vace_", "cond_attn.", "cond_tokens.", "task_encoder.", "embodiment_encoder."))
               for n in names)
    assert all(not p.requires_grad for p in model.backbone.parameters())
    assert all(p.requires_grad for _, p in model.trainable_named_parameters())
    assert all(a.gate.item() == 0.0 for a in model.cond_attn)
    model.train()
    assert not model.backbone.training and model.vace_blocks.training


def _batch(*, batch=4, frames=5, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    tasks = ["lift", "push", "lift", "push"][:batch]
    embodiments = ["hand", "hand", "gripper", "gripper"][:batch]
    mask = torch.zeros(batch, frames, size, size, dtype=torch.bool)
    mask[..., 8:20, 6:22] = True
    return dict(
        key=[f"k{i}" for i in range(batch)],
        video=torch.randint(0, 256, (batch, frames, size, size, 3), generator=g, dtype=torch.uint8),
        mask=mask,
        motion=torch.randn(batch, frames, 1, 10, generator=g),
        objects=torch.randn(batch, frames, 1, 9, generator=g),
        embodiment_image=torch.randint(0, 256, (batch, 32, 32, 3), generator=g, dtype=torch.uint8),
        prompt=[f"{t} the red cube" for t in tasks],
        task_label=torch.tensor([hash(t) % 1000 for t in tasks]),
        embodiment_label=torch.tensor([hash(e) % 1000 for e in embodiments]),
    )


def _snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def test_one_step_frozen_bit_identical_trainable_finite_grads(tiny_shards, tmp_path):
    cfg = load_config(Config, [f"data.shards={tiny_shards}", "data.num_frames=5", "data.height=32", "data.width=32",
                               "optim.lr=1e-3", f"train.output_dir={tmp_path}", "train.device=cpu"])
    trainer = Trainer(cfg)
    model, frozen, club = trainer.model, trainer.frozen, trainer.club
    before_backbone = _snapshot(model.backbone)
    before_frozen = {name: _snapshot(m) for name, m in frozen.modules().items()}
    before_trainable = {n: p.detach().clone() for n, p in model.trainable_named_parameters()}
    before_club = _snapshot(club)
    model.train()
    metrics = trainer.train_step(iter([_batch()]))
    assert metrics["applied"] == 1.0 and metrics["disentangle_applied"] == 1.0
    for k, v in _snapshot(model.backbone).items():
        assert torch.equal(v, before_backbone[k]), f"frozen backbone changed: {k}"
    for name, module in frozen.modules().items():
        for k, v in _snapshot(module).items():
            assert torch.equal(v, before_frozen[name][k]), f"frozen {name} changed: {k}"
    assert all(p.grad is None for p in model.backbone.parameters())
    for n, p in model.trainable_named_parameters():
        assert p.grad is not None, f"{n} has no gradient"
        assert torch.isfinite(p.grad).all(), f"{n} has a non-finite gradient"
    for i, attn in enumerate(model.cond_attn):
        assert attn.gate.grad.abs().item() > 0, f"cond_attn.{i}.gate got a zero gradient"
        assert attn.gate.item() != 0.0
    changed = [n for n, p in model.trainable_named_parameters() if not torch.equal(p, before_trainable[n])]
    assert any(n.startswith("vace_blocks.") for n in changed)
    assert any(n.startswith("task_encoder.") for n in changed)
    assert any(n.startswith("embodiment_encoder.") for n in changed)
    assert any(not torch.equal(v, before_club[k]) for k, v in _snapshot(club).items())


@pytest.mark.parametrize("policy", ["full", "selective"])
def test_activation_checkpointing_gives_same_gradients(tiny, policy):
    plain, frozen = tiny
    x = _model_inputs(plain, batch=1)
    grads = []
    for ckpt in ("none", policy):
        model = _conditioned(copy.deepcopy(plain), frozen)
        for attn in model.cond_attn:
            attn.gate.data.fill_(0.1)
        model.activation_checkpointing = ckpt
        tokens = torch.randn(1, 8, 32, generator=torch.Generator().manual_seed(5))
        model.denoise(**x, cond_tokens=tokens).square().mean().backward()
        grads.append({n: p.grad.clone() for n, p in model.trainable_named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and grads[0]
    for n in grads[0]:
        torch.testing.assert_close(grads[0][n], grads[1][n], rtol=1e-5, atol=1e-7)


def test_selective_checkpointing_keeps_matmuls_and_recomputes_the_rest(tiny, monkeypatch):
    from model import conditioned as model_module

    decisions = []
    policy = model_module._selective_policy

    def recording(ctx, op, *args, **kwargs):
        decision = policy(ctx, op, *args, **kwargs)
        decisions.append((op, decision.name))
        return decision

    monkeypatch.setattr(model_module, "_selective_policy", recording)
    plain, frozen = tiny
    model = _conditioned(copy.deepcopy(plain), frozen)
    model.activation_checkpointing = "selective"
    x = _model_inputs(plain, batch=1)
    model.denoise(**x, cond_tokens=torch.zeros(1, 8, 32)).square().mean().backward()
    saved = {str(op) for op, d in decisions if d == "MUST_SAVE"}
    recomputed = {str(op) for op, d in decisions if d == "PREFER_RECOMPUTE"}
    assert any("mm" in op for op in saved) and any("scaled_dot_product" in op for op in saved), saved
    assert recomputed and not any("mm" in op.split(".")[-2] for op in recomputed if "." in op), recomputed


@pytest.mark.slow
def test_compiled_blocks_match_eager(tiny):
    plain, frozen = tiny
    x = _model_inputs(plain, batch=1)
    results = []
    for compiled in (False, True):
        model = _conditioned(copy.deepcopy(plain), frozen)
        for attn in model.cond_attn:
            attn.gate.data.fill_(0.1)
        if compiled:
            model.compile_blocks()
        tokens = torch.randn(1, 8, 32, generator=torch.Generator().manual_seed(5))
        out = model.denoise(**x, cond_tokens=tokens)
        out.square().mean().backward()
        results.append((out.detach(),
                        {n: p.grad.clone() for n, p in model.trainable_named_parameters() if p.grad is not None}))
    torch.testing.assert_close(results[1][0], results[0][0], rtol=1e-4, atol=1e-5)
    for n, g in results[0][1].items():
        torch.testing.assert_close(results[1][1][n], g, rtol=1e-3, atol=1e-6)


def test_real_loading_path_adapter_equals_saved_vace_blocks(tmp_path):
    wan, clip = presets.save_tiny_pretrained(tmp_path, seed=7)
    backbone, frozen = build_frozen(
        preset="tiny", pretrained=str(wan), image_encoder=str(clip), max_text_len=None, seed=0
    )
    model = _conditioned(backbone, frozen)
    saved = load_file(wan / "transformer" / "diffusion_pytorch_model.safetensors")
    ours = model.trainable_state_dict()
    copied = [k for k in saved if k.startswith(("vace_blocks.", "vace_patch_embedding."))]
    assert copied
    for k in copied:
        assert torch.equal(ours[k], saved[k]), k
    for k, v in model.backbone.state_dict().items():
        assert torch.equal(v, saved[k]), k
    # The tokenizer and encoders round-trip through their on-disk formats.
    mem = presets.tiny_components(seed=7)
    prompt = ["pick up the red cube"]
    assert frozen.tokenizer(prompt).input_ids == mem["tokenizer"](prompt).input_ids
    assert frozen.tokenizer(prompt).input_ids[0][-1] == 1  # </s>, like UMT5
    text, _ = frozen.encode_text(prompt)
    with torch.no_grad():
        ids = mem["tokenizer"](prompt, return_tensors="pt").input_ids
        ref = mem["text_encoder"](ids).last_hidden_state
    torch.testing.assert_close(text[0, : ids.shape[1]], ref[0])


def test_backbone_only_load_reads_the_encoder_widths_from_their_configs(tmp_path):
    wan, clip = presets.save_tiny_pretrained(tmp_path, seed=3)
    _, frozen = build_frozen(preset="tiny", pretrained=str(wan), image_encoder=str(clip), max_text_len=None, seed=0,
                             encoders=False)
    assert not frozen.loaded and (frozen.text_dim, frozen.image_dim) == (32, 32)
    with pytest.raises(RuntimeError, match="all raw or all precomputed"):
        frozen.features({}, device=torch.device("cpu"))


def test_trainer_loads_pretrained_directories(tmp_path):
    wan, clip = presets.save_tiny_pretrained(tmp_path, seed=3)
    cfg = Config()
    cfg.model.pretrained, cfg.model.image_encoder = str(wan), str(clip)
    model, _ = build(cfg.model, torch.device("cpu"))
    saved = load_file(wan / "transformer" / "diffusion_pytorch_model.safetensors")
    assert torch.equal(model.vace_blocks[0].attn1.to_q.weight, saved["vace_blocks.0.attn1.to_q.weight"])


def test_missing_pretrained_subdirectory_is_named(tmp_path):
    wan, clip = presets.save_tiny_pretrained(tmp_path)
    with pytest.raises(ConfigError, match="model.image_encoder"):
        build_frozen(preset="tiny", pretrained=str(wan), image_encoder=str(tmp_path / "nope"), max_text_len=None,
                     seed=0)
    shutil.rmtree(wan / "vae")
    with pytest.raises(ConfigError, match="vae"):
        build_frozen(preset="tiny", pretrained=str(wan), image_encoder=str(clip), max_text_len=None, seed=0)


def test_real_preset_parameter_counts_on_meta():
    backbone = presets.random_backbone()  # on meta: nothing allocated
    total = count_parameters(backbone)
    vace = count_parameters(backbone.vace_blocks) + count_parameters(backbone.vace_patch_embedding)
    assert len(backbone.vace_blocks) == 15 and len(backbone.blocks) == 30
    assert total == pytest.approx(2.15e9, rel=0.005)
    assert vace == pytest.approx(0.73e9, rel=0.01)
    with torch.device("meta"):
        model = ConditionedVACE(backbone, text_dim=4096, image_dim=1280)
    trainable = sum(p.numel() for _, p in model.trainable_named_parameters())
    cond_attn = count_parameters(model.cond_attn)
    attn2 = count_parameters(backbone.blocks[0].attn2)
    assert cond_attn == 15 * (attn2 + 1)  # one gate per block
    assert trainable == vace + cond_attn + sum(
        count_parameters(m) for m in (model.cond_tokens, model.task_encoder, model.embodiment_encoder)
    )
    assert trainable == pytest.approx(0.878e9, rel=0.01)
    assert count_parameters(model.backbone) == total - vace


def test_attention_backend_applies_to_every_attention_and_keeps_the_output(tiny):
    plain, frozen = tiny
    x = _model_inputs(plain, batch=1)
    tokens = torch.randn(1, 8, 32, generator=torch.Generator().manual_seed(5))
    outputs = []
    for backend in (None, "_native_math"):
        model = _conditioned(copy.deepcopy(plain), frozen)
        for attn in model.cond_attn:
            attn.gate.data.fill_(0.1)
        if backend:
            model.set_attention_backend(backend)
            backends = {str(m.processor._attention_backend) for m in model.modules()
                        if hasattr(getattr(m, "processor", None), "_attention_backend")}
            assert backends == {"AttentionBackendName._NATIVE_MATH"}
        with torch.no_grad():
            outputs.append(model.denoise(**x, cond_tokens=tokens))
    torch.testing.assert_close(outputs[1], outputs[0], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="attention backend 'nonesuch'"):
        model.set_attention_backend("nonesuch")


def test_a_bf16_step_gives_every_rms_norm_its_input_dtype(tiny, monkeypatch):
    """The backbone in bf16, the trainable adapter in float32, under autocast as train/step.py runs it: every
    RMSNorm (the backbone's and the adapter's trainable ones) meets a weight of its input's dtype, so none falls
    back from the fused kernel ("Mismatch dtype between input and weight"); the trainable weights stay float32
    and get gradients through the cast."""
    plain, frozen = tiny
    model = _conditioned(copy.deepcopy(plain), frozen)
    model.backbone.to(torch.bfloat16)
    with torch.no_grad():
        _open(model)
    calls = []
    rms_norm = torch.nn.functional.rms_norm

    def recording(x, shape, weight=None, eps=None):
        calls.append((x.dtype, None if weight is None else weight.dtype))
        return rms_norm(x, shape, weight, eps)

    monkeypatch.setattr(torch.nn.functional, "rms_norm", recording)
    x = _model_inputs(plain, batch=1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        pred = model.denoise(**x, cond_tokens=torch.randn(1, 8, 32))
    pred.float().square().mean().backward()
    assert len(calls) >= 2 * 2 * len(model.vace_blocks)  # norm_q and norm_k of attn1 and attn2 at least
    assert all(w is None or w == x for x, w in calls), sorted(set(calls))
    norm = model.vace_blocks[0].attn1.norm_q
    assert norm.weight.dtype == torch.float32 and norm.weight.grad is not None and bool(norm.weight.grad.any())
