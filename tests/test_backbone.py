"""bench.backbone at a size of seconds: the published layout it writes loads as users load the real weights, a
stopped pretraining resumes to the same weights, a finished one is reused, the held-out embodiment never reaches
the transformer; and the committed backbone (bench/synthetic-backbone) draws, through the users' loading path."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from bench.backbone import __main__ as B, clips, dit, report, stage
from bench.backbone import vae as vae_stages
from data.masks import MASK_KINDS, coarse_mask, random_box_mask
from model import build

TINY = ["--clips", "12", "--frames", "5", "--size", "32", "--crop", "16", "--vae-crop-steps", "2",
        "--vae-frame-steps", "2", "--vae-clip-steps", "2", "--vae-agent-steps", "2", "--vae-decoder-steps", "2",
        "--dit-steps", "4", "--dit-batch", "4", "--report-clips", "3", "--report-steps", "2", "--save-every", "2",
        "--quiet", "--threads", "1"]
COMMITTED = Path(B.__file__).resolve().parents[1] / "synthetic-backbone"


def _weights(out: Path) -> dict[str, torch.Tensor]:
    return {f"{part}/{k}": v for part in ("transformer", "vae")
            for k, v in load_file(out / part / "diffusion_pytorch_model.safetensors").items()}


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("backbone") / "bb"
    assert B.main(["--out", str(out), *TINY]) == 0
    return out


def test_the_layout_is_the_published_one_and_loads_through_model_build(pretrained):
    for part in ("transformer", "vae", "text_encoder", "tokenizer", "scheduler", "image_encoder", "image_processor"):
        assert (pretrained / part).is_dir(), part
    index = json.loads((pretrained / "model_index.json").read_text())
    assert index["_class_name"] == "WanVACEPipeline"
    assert index["transformer"] == ["diffusers", "WanVACETransformer3DModel"]
    vae_config = json.loads((pretrained / "vae" / "config.json").read_text())
    assert len(vae_config["latents_mean"]) == len(vae_config["latents_std"]) == 16  # measured, not Wan's defaults
    from diffusers import AutoencoderKLWan

    assert vae_config["latents_mean"] != list(AutoencoderKLWan().config.latents_mean)
    model, frozen = build.build(report.model_config(pretrained), torch.device("cpu"))
    assert model.backbone.config.num_layers == 6 and frozen.vae.config.base_dim == 24
    written = json.loads((pretrained / "report.json").read_text())
    assert written["figures"]["held_out_embodiment"] == "gripper_black"
    assert set(written["keys"]) == {"vae", "dit", "report"}
    assert written["weights"] == B.weights_digest(pretrained)
    assert "model.preset=synthetic model.pretrained=" in (pretrained / "README.md").read_text()
    assert not (pretrained / "work").exists()


def test_a_finished_backbone_is_reused_and_other_settings_retrain(pretrained, tmp_path, capsys):
    before = (pretrained / "report.json").stat().st_mtime_ns
    assert B.main(["--out", str(pretrained), *TINY]) == 0
    assert "holds this backbone already" in capsys.readouterr().out
    assert (pretrained / "report.json").stat().st_mtime_ns == before
    keys, fewer = B.part_keys(dict(B.DEFAULTS)), B.part_keys(dict(B.DEFAULTS, dit_steps=1))
    assert keys["vae"] == fewer["vae"] and keys["dit"] != fewer["dit"] and keys["report"] != fewer["report"]
    assert B.part_keys(dict(B.DEFAULTS, report_clips=3))["dit"] == keys["dit"]


def test_a_changed_report_retrains_nothing_and_a_changed_transformer_keeps_the_vae(pretrained, tmp_path, capsys):
    import shutil

    out = tmp_path / "bb"
    shutil.copytree(pretrained, out)
    before = _weights(out)
    assert B.main(["--out", str(out), *TINY, "--report-clips", "2"]) == 0
    said = capsys.readouterr().out
    assert "the VAE in" in said and "the transformer in" in said and "reused" in said
    assert json.loads((out / "report.json").read_text())["figures"]["held_out_clips"] == 2
    after = _weights(out)
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert B.main(["--out", str(out), *TINY, "--dit-steps", "2"]) == 0
    said = capsys.readouterr().out
    assert "the VAE in" in said and "the transformer in" not in said
    retrained = _weights(out)
    assert all(torch.equal(before[k], retrained[k]) for k in before if k.startswith("vae/"))
    assert any(not torch.equal(before[k], retrained[k]) for k in before if k.startswith("transformer/"))


def test_a_stopped_pretraining_resumes_to_the_same_weights(pretrained, tmp_path, monkeypatch):
    out = tmp_path / "bb"
    real_run = stage.Stage.run

    def stop_in_the_transformer_stage(self, loss_of, **kw):
        if self.name == "dit":
            steps, self.steps = self.steps, 2  # saved at step 2 (--save-every 2), then "killed"
            real_run(self, loss_of, **kw)
            self.steps = steps
            raise KeyboardInterrupt
        return real_run(self, loss_of, **kw)

    monkeypatch.setattr(stage.Stage, "run", stop_in_the_transformer_stage)
    assert B.main(["--out", str(out), *TINY]) == 130  # Ctrl-C: one line, exit 130, the state kept
    assert (out / "work" / "dit.pt").is_file() and not (out / "report.json").exists()
    monkeypatch.setattr(stage.Stage, "run", real_run)
    assert B.main(["--out", str(out), *TINY]) == 0
    a, b = _weights(pretrained), _weights(out)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_the_held_out_embodiment_is_never_a_training_clip_of_the_transformer():
    data = clips.render(12, seed=0, frames=5, size=32)
    seen = dit.transformer_clips(data, "gripper_black")
    assert "gripper_black" in data.embodiments and "gripper_black" not in seen.embodiments
    assert len(seen.video) == sum(e != "gripper_black" for e in data.embodiments)


def test_coarse_masks_cover_the_agent_and_hide_its_shape():
    mask = np.zeros((3, 16, 16), bool)
    mask[0, 2:5, 3:6] = mask[2, 8:10, 9:14] = True
    box = coarse_mask(mask, "box")
    assert box.all(0).sum() == (10 - 2) * (14 - 3) and (box[0] == box[2]).all() and (box >= mask).all()
    frame_box = coarse_mask(mask, "frame_box")
    assert frame_box[0].sum() == 9 and not frame_box[1].any() and (frame_box >= mask).all()
    fixed = coarse_mask(mask, "fixed_box")  # 8x8 (half of 16x16) on each frame's box centre, inside the frame
    assert [int(f.sum()) for f in fixed] == [64, 0, 64] and (fixed >= mask).all()
    assert fixed[0, :8, :8].all() and fixed[2, 5:13, 7:15].all()  # centred on (3, 4) pushed inside; on (9, 11)
    other = np.zeros_like(mask)
    other[:, 6:8, 6:8] = True  # a smaller agent: the same box size
    assert coarse_mask(other, "fixed_box").sum(axis=(1, 2)).tolist() == [64, 64, 64]
    assert (coarse_mask(mask, "tracked") == mask).all()
    assert set(MASK_KINDS) == {"tracked", "box", "frame_box", "fixed_box"}
    with pytest.raises(ValueError, match="not one of"):
        coarse_mask(mask, "hull")
    r = random_box_mask((2, 20, 30), np.random.default_rng(0))
    assert (r[0] == r[1]).all() and 0.1 * 600 < 0 + r[0].sum() < 0.6 * 600


def test_bad_arguments_are_refused_in_one_line(tmp_path, capsys):
    for argv, what in ((["--held-out-embodiment", "robot"], "--held-out-embodiment"), (["--frames", "6"], "--frames"),
                       (["--size", "40"], "--size"), (["--dit-steps", "0"], "--dit-steps"),
                       (["--crop", "24"], "--crop")):
        with pytest.raises(SystemExit) as exc:
            B.main(["--out", str(tmp_path / "x"), *argv])
        err = capsys.readouterr().err.strip().splitlines()
        assert exc.value.code == 2 and len(err) == 1 and what in err[0]
    assert not (tmp_path / "x").exists()


@pytest.mark.skipif(not (COMMITTED / "report.json").is_file(), reason="the committed backbone is not in this checkout")
def test_the_committed_backbone_draws_through_the_users_loading_path():
    """The committed weights (bench/synthetic-backbone) loaded with model.build as a run loads them: the VAE round
    trip and the masked reconstruction outside the mask on a few held-out clips of another data seed."""
    committed = json.loads((COMMITTED / "report.json").read_text())
    s = committed["settings"]
    figures = report.measure(COMMITTED, clips=3, seed=s["seed"] + 1, frames=s["frames"], size=s["size"],
                        held_out_embodiment=s["held_out_embodiment"], steps=10, shift=s["shift"])
    # The report's figures (its report clips, its sampling steps) within what 3 clips and 10 steps vary by, and far
    # above what a random backbone scores (a constant mean-colour video: 13.65 dB; the tiny preset's VAE: 11.84).
    claimed = committed["figures"]
    assert figures["vae_psnr"] >= max(20.0, claimed["vae_psnr"] - 2.5), (figures, claimed)
    assert figures["masked_psnr_outside"] >= max(18.0, claimed["masked_psnr_outside"] - 3.0), (figures, claimed)
    assert figures["masked_psnr_outside"] > figures["masked_psnr_inside"], figures


@pytest.mark.slow
def test_the_benchmark_runs_on_a_pretrained_backbone_and_other_weights_retrain_it(pretrained, tmp_path, capsys):
    """bench.ablations --backbone DIR (about 60 s here): training from features precomputed with the backbone, the
    transfers to the embodiment it never drew in their own cells, and the figure; a rerun reuses the features and
    every cell, and the same folder with other weights computes every cell and the features again."""
    import shutil

    from bench import ablations as A

    backbone = tmp_path / "bb"
    shutil.copytree(pretrained, backbone)
    out = tmp_path / "ablations"
    argv = ["--out", str(out), "--backbone", str(backbone), "--clips", "12", "--held-out", "12", "--frames", "5",
            "--batch-size", "4", "--steps", "1", "--variants", "full", "--sample-steps", "2", "--swap-clips", "6"]
    assert A.main([*argv, "--figure"]) == 0
    assert any((out / "train-features").glob("*.tar"))  # the training features, precomputed once
    cells = json.loads((out / "results.json").read_text())["results"]["0"]["full"]["1"]
    assert cells["novel_agent_psnr"] is not None and cells["embodiment_from_mask"] is not None
    exported = json.loads((out / "runs" / "seed-0" / "full" / "export" / "config.json").read_text())
    assert exported["model"]["preset"] == "synthetic" and exported["sampler"]["guidance_scale"] == 1.0
    assert (out / "figure.png").stat().st_size > 0
    capsys.readouterr()
    assert A.main(argv) == 0
    said = capsys.readouterr().out
    assert f"reused: {out / 'train-features'}" in said and "cells: 1 reused, 0 computed" in said
    weights = backbone / "transformer" / "diffusion_pytorch_model.safetensors"
    tensors = load_file(weights)
    name = sorted(tensors)[0]
    tensors[name] = tensors[name] + 0.01
    from safetensors.torch import save_file

    save_file(tensors, weights)
    assert A.main(argv) == 0
    said = capsys.readouterr().out
    assert f"computed: {out / 'train-features'}" in said and "cells: 0 reused, 1 computed" in said
    assert "training.backbone" in said


def test_the_agent_weighted_vae_loss_weighs_the_masked_pixels():
    from diffusers import AutoencoderKLWan

    torch.manual_seed(0)
    vae = AutoencoderKLWan(base_dim=8, z_dim=4, dim_mult=[1, 1], num_res_blocks=1, temperal_downsample=[False])
    x = torch.rand(1, 3, 1, 16, 16) * 2 - 1
    plain = vae_stages.vae_loss(vae, x, 0.0)
    assert vae_stages.vae_loss(vae, x, 0.0, torch.full((1, 1, 1, 16, 16), 3.0)).item() == pytest.approx(plain.item(),
                                                                                                      rel=1e-6)
    mask = torch.zeros(1, 1, 1, 16, 16)
    mask[..., :4, :4] = 1.0
    err = (vae_stages.decode_for_training(vae, vae.encode(x).latent_dist.mode()) - x).square()
    expected = ((1 + 4 * mask) * err).mean() / (1 + 4 * mask).mean()
    assert vae_stages.vae_loss(vae, x, 0.0, 1 + 4 * mask).item() == pytest.approx(expected.item(), rel=1e-5)


def test_the_decoder_stage_leaves_the_encoder_and_its_latents_alone():
    """vae_loss(encoder=False): the decoder's parameters get a gradient, the encoder's none, and no KL term (it
    would be a constant): so the latents the transformer learns from stay what the earlier stages made them."""
    from diffusers import AutoencoderKLWan

    torch.manual_seed(0)
    vae = AutoencoderKLWan(base_dim=8, z_dim=4, dim_mult=[1, 1], num_res_blocks=1, temperal_downsample=[False])
    x = torch.rand(1, 3, 1, 16, 16) * 2 - 1
    weight = torch.ones(1, 1, 1, 16, 16)
    weight[..., :4, :4] = 5.0
    loss = vae_stages.vae_loss(vae, x, 1.0, weight, encoder=False)
    loss.backward()
    assert all(p.grad is None for p in [*vae.encoder.parameters(), *vae.quant_conv.parameters()])
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in vae.post_quant_conv.parameters())
    # no KL, whatever its weight
    assert loss.item() == pytest.approx(vae_stages.vae_loss(vae, x, 0.0, weight).item(), rel=1e-6)
