"""The export format: round trip, the copied VACE parts load into a plain WanVACETransformer3DModel, bad exports
refused."""

from __future__ import annotations

import copy
import json
import os
import stat

import pytest
import torch
from safetensors.torch import load_file, save_file

from checkpoints.export import file_record, load_exported, read_export_config, write_export
from core.config import ClubConfig, ModelConfig
from core.outputs import MARKER, OutputError
from model import presets
from model.club import CLUBEstimator
from model.frozen import build_frozen
from model.conditioned import ConditionedVACE

# The configs _trained_like's model and estimator are built from.
MODEL = ModelConfig(preset="tiny", embed_dim=16, encoder_heads=2, num_cond_tokens=2)
CLUB = ClubConfig(hidden_dim=8)
BUILT = dict(model_config=MODEL, club_config=CLUB)


def _trained_like(seed=0, pretrained=None, image_encoder=None):
    """A conditioned model whose trainable weights all differ from their initial values (as after training)."""
    backbone, frozen = build_frozen(
        preset="tiny", pretrained=pretrained, image_encoder=image_encoder, max_text_len=None, seed=0
    )
    model = ConditionedVACE(backbone, text_dim=32, image_dim=32, embed_dim=MODEL.embed_dim,
                            encoder_heads=MODEL.encoder_heads, num_cond_tokens=MODEL.num_cond_tokens)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _, p in model.trainable_named_parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.01)
    club = CLUBEstimator(x_dim=MODEL.embed_dim, y_dim=MODEL.embed_dim, hidden_dim=CLUB.hidden_dim)
    return model, club, frozen


def _inputs(batch=1):
    g = torch.Generator().manual_seed(0)
    return dict(
        latents=torch.randn(batch, 16, 2, 8, 8, generator=g),
        timestep=torch.tensor([500.0] * batch),
        text_features=torch.randn(batch, 16, 32, generator=g),
        text_mask=torch.ones(batch, 16, dtype=torch.bool),
        vace_context=torch.randn(batch, 96, 2, 8, 8, generator=g),
        motion=torch.randn(batch, 5, 1, 10, generator=g),
        objects=torch.randn(batch, 5, 1, 9, generator=g),
        image_features=torch.randn(batch, 17, 32, generator=g),
    )


@pytest.mark.parametrize("standardize", [True, False])
def test_club_settings_round_trip(tmp_path, standardize):
    model, _, _ = _trained_like()
    club = CLUBEstimator(x_dim=16, y_dim=16, hidden_dim=8, standardize=standardize)
    out = write_export(tmp_path / "export", model=model, club=club, model_config=MODEL,
                       club_config=ClubConfig(hidden_dim=8, standardize=standardize), training={})
    assert load_exported(out)[1].standardize is standardize


def test_round_trip_same_weights_and_predictions(tmp_path):
    model, club, _ = _trained_like()
    out = write_export(tmp_path / "export", model=model, club=club, **BUILT, training={"num_steps": 1})
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "README.md", "club.safetensors", "config.json",
                                                     "model.safetensors"]
    assert "vace_blocks.N" in (out / "README.md").read_text()
    assert not (tmp_path / "export.tmp").exists()
    loaded, loaded_club, _ = load_exported(out)
    for k, v in model.trainable_state_dict().items():
        assert torch.equal(loaded.trainable_state_dict()[k], v), k
    for k, v in club.state_dict().items():
        assert torch.equal(loaded_club.state_dict()[k], v), k
    with torch.no_grad():
        assert torch.equal(loaded.eval()(**_inputs()).pred, model.eval()(**_inputs()).pred)
    config = read_export_config(out)
    assert config["model"]["embed_dim"] == 16 and config["backbone"]["transformer_config"]["num_layers"] == 4


def test_copied_parts_load_into_plain_vace_model(tmp_path):
    model, club, _ = _trained_like(seed=1)
    out = write_export(tmp_path / "export", model=model, club=club, **BUILT, training={})
    weights = load_file(out / "model.safetensors")
    names = {k for k in weights if k.startswith(("vace_blocks.", "vace_patch_embedding."))}
    new = set(weights) - names
    assert new and all(k.startswith(("cond_attn.", "cond_tokens.", "task_encoder.", "embodiment_encoder."))
                       for k in new)

    plain = presets.tiny_components(seed=0)["transformer"]
    vace_keys = {k for k in plain.state_dict() if k.startswith(("vace_blocks.", "vace_patch_embedding."))}
    assert names == vace_keys
    result = plain.load_state_dict({k: weights[k] for k in names}, strict=False)
    assert not result.unexpected_keys and not set(result.missing_keys) & vace_keys
    # With its gates closed, the exported adapter is exactly the plain model carrying the exported VACE weights.
    gated_shut = copy.deepcopy(model)
    with torch.no_grad():
        for attn in gated_shut.cond_attn:
            attn.gate.zero_()
    x = _inputs()
    with torch.no_grad():
        ours = gated_shut.eval()(**x).pred
        reference = plain(
            hidden_states=x["latents"], timestep=x["timestep"], encoder_hidden_states=x["text_features"],
            control_hidden_states=x["vace_context"], return_dict=False,
        )[0]
    assert torch.equal(ours, reference)


def test_export_of_a_pretrained_run_reloads_from_recorded_paths(tmp_path):
    wan, clip = presets.save_tiny_pretrained(tmp_path / "weights", seed=4)
    model, club, _ = _trained_like(pretrained=str(wan), image_encoder=str(clip))
    pretrained = ModelConfig(preset="tiny", pretrained=str(wan), image_encoder=str(clip), embed_dim=16,
                             encoder_heads=2, num_cond_tokens=2)
    out = write_export(tmp_path / "export", model=model, club=club, model_config=pretrained, club_config=CLUB,
                       training={})
    loaded, _, frozen = load_exported(out, dtype=torch.bfloat16)
    assert loaded.backbone.blocks[0].attn1.to_q.weight.dtype == torch.bfloat16
    assert loaded.backbone.blocks[0].norm2.weight.dtype == torch.float32  # Wan's keep-in-fp32 modules
    assert loaded.vace_blocks[0].attn1.to_q.weight.dtype == torch.float32
    saved = load_file(wan / "transformer" / "diffusion_pytorch_model.safetensors")
    assert torch.equal(loaded.backbone.blocks[1].ffn.net[0].proj.weight.float(),
                       saved["blocks.1.ffn.net.0.proj.weight"].bfloat16().float())


def test_bad_exports_are_refused_with_their_path(tmp_path):
    model, club, _ = _trained_like()
    out = write_export(tmp_path / "export", model=model, club=club, **BUILT, training={})
    with pytest.raises(FileNotFoundError, match="not an export"):
        load_exported(tmp_path)
    config = json.loads((out / "config.json").read_text())

    other = dict(config, format="something-else")
    (out / "config.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="format"):
        load_exported(out)

    changed = copy.deepcopy(config)
    changed["backbone"]["transformer_config"]["num_layers"] = 30
    (out / "config.json").write_text(json.dumps(changed))
    with pytest.raises(ValueError, match="num_layers"):
        load_exported(out)

    (out / "config.json").write_text(json.dumps(config))
    weights = load_file(out / "model.safetensors")
    weights.pop("cond_attn.0.gate")
    save_file(weights, out / "model.safetensors")
    with pytest.raises(ValueError, match="model.safetensors: truncated"):  # not the file config.json records
        load_exported(out)
    config["files"]["model.safetensors"] = file_record(out / "model.safetensors")
    (out / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="cond_attn.0.gate"):
        load_exported(out)


def test_an_export_records_each_files_checksum_and_a_damaged_copy_is_refused_naming_the_file(tmp_path):
    """A model.safetensors cut short, or with a byte flipped, is refused in one line naming the file
    (before the backbone is built); a weights file that does not parse at all is one line naming it too."""
    model, club, _ = _trained_like()
    out = write_export(tmp_path / "export", model=model, club=club, **BUILT, training={})
    config = read_export_config(out)
    assert config["format_version"] == 4 and sorted(config["files"]) == ["club.safetensors", "model.safetensors"]
    assert config["files"]["model.safetensors"] == file_record(out / "model.safetensors")
    whole = (out / "model.safetensors").read_bytes()
    (out / "model.safetensors").write_bytes(whole[: len(whole) // 2])
    with pytest.raises(ValueError) as err:
        load_exported(out)
    assert str(err.value).startswith(f"{out / 'model.safetensors'}: truncated ({len(whole) // 2} bytes, config.json "
                                     f"files records {len(whole)})") and "\n" not in str(err.value)
    flipped = bytearray(whole)
    flipped[-10] ^= 0xFF
    (out / "model.safetensors").write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match=r"model.safetensors: damaged, its sha256:[0-9a-f]{12}\.\.\. is not the "):
        load_exported(out)
    club_bytes = (out / "club.safetensors").read_bytes()
    (out / "model.safetensors").write_bytes(whole)
    (out / "club.safetensors").write_bytes(club_bytes[:-4])
    with pytest.raises(ValueError, match="club.safetensors: truncated"):
        load_exported(out)
    (out / "club.safetensors").write_bytes(club_bytes)
    load_exported(out)  # whole again: it loads


def test_an_export_refuses_a_foreign_folder_and_replaces_its_own_saying_so(tmp_path, capsys):
    model, club, _ = _trained_like()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match=r"not empty and not written by checkpoints.export \(notes.txt\)"):
        write_export(foreign, model=model, club=club, **BUILT, training={})
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"] and not (tmp_path / "foreign.tmp").exists()
    out = write_export(tmp_path / "export", model=model, club=club, **BUILT, training={"num_steps": 1})
    capsys.readouterr()
    other, _, _ = _trained_like(seed=1)
    write_export(out, model=other, club=club, **BUILT, training={"num_steps": 2})
    said = capsys.readouterr().err.strip().splitlines()
    assert len(said) == 1
    assert said[0].startswith(f"checkpoints.export: replacing 4 files it wrote earlier in {out} (it was ")
    assert json.loads((out / "config.json").read_text())["training"]["num_steps"] == 2
    # an export written before exports carried markers is still this writer's own
    (out / MARKER).unlink()
    write_export(out, model=model, club=club, **BUILT, training={"num_steps": 3})
    # weights are as readable as the rest (safetensors writes 0600 by itself)
    mask = os.umask(0o022)
    os.umask(mask)
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in out.iterdir()}
    assert set(modes.values()) == {0o666 & ~mask}, modes


def test_the_export_command_refuses_in_one_line_and_a_read_only_out_is_the_environments(tmp_path, read_only_dir,
                                                                                        capsys):
    from checkpoints.export import main as export_main

    assert export_main([str(tmp_path / "no-run"), "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err.startswith(f"error: {tmp_path / 'no-run'}: no complete checkpoint")
    step = tmp_path / "run" / "checkpoints" / "step-00000001"
    (step / "dcp").mkdir(parents=True)
    (step / "meta.json").write_text("{}")
    assert export_main([str(step), "--out", str(read_only_dir / "export")]) == 1  # refused before anything is read
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {read_only_dir}: "), err
    assert list(read_only_dir.iterdir()) == [] and not (tmp_path / "out").exists()


def test_an_export_holds_the_configs_it_was_built_from_and_is_rebuilt_from_them(tmp_path):
    """config.json `model` and `club` are the config sections the model and the estimator were built from (not
    settings read back from the modules); the loader rebuilds both from them, as training ran them aside."""
    import dataclasses

    from model import build

    m = ModelConfig(preset="tiny", embed_dim=8, encoder_heads=2, num_cond_tokens=3, vace_scale=0.5,
                    injection="zero_proj", activation_checkpointing="full", attention_backend="flash")
    c = ClubConfig(hidden_dim=6, standardize=False, lr=3e-4)
    model, _ = build.build(dataclasses.replace(m, attention_backend=None), torch.device("cpu"))
    out = write_export(tmp_path / "export", model=model, club=build.club_estimator(m, c), model_config=m,
                       club_config=c, training={})
    config = read_export_config(out)
    assert config["model"] == dataclasses.asdict(m) and config["club"] == dataclasses.asdict(c)
    assert config["sampler"]["vace_scale"] == 0.5
    loaded, club, _ = load_exported(out)
    assert (loaded.injection, loaded.vace_scale, loaded.cond_tokens.num_tokens) == ("zero_proj", 0.5, 3)
    assert club.standardize is False and club.mu[0].out_features == 6
    for k, v in model.trainable_state_dict().items():
        assert torch.equal(loaded.trainable_state_dict()[k], v), k

    original = (out / "config.json").read_text()
    for edit, words in ((lambda c: c["model"].update(embed_dim=16), "weights differ in shape from the model "
                         "config.json `model` builds with these frozen encoders: cond_tokens."),
                        (lambda c: c["club"].pop("hidden_dim"), "format_version 4 but no club.hidden_dim"),
                        (lambda c: c["model"].update(width=3), "model.width: not a setting this package knows")):
        changed = json.loads(original)
        edit(changed)
        (out / "config.json").write_text(json.dumps(changed))
        with pytest.raises(ValueError) as err:
            load_exported(out)
        assert words in str(err.value) and "\n" not in str(err.value), err.value


def test_a_bug_inside_the_export_command_leaves_with_its_traceback(tiny_shards, tmp_path, capsys, monkeypatch):
    """A torch shape error inside the export is a bug: it leaves with its traceback, not as `error: ...`
    and exit 2; bad input to the same command is still one line and exit 2."""
    from pathlib import Path

    from checkpoints import state
    from checkpoints.export import main as export_main
    from core.config import Config
    from core.config_io import load_config
    from train.trainer import train

    configs = Path(__file__).resolve().parents[1] / "configs"
    run = tmp_path / "run"
    train(load_config(Config, ["--config", str(configs / "demo.yaml"), f"data.shards={tiny_shards}",
                               "data.num_frames=5", "data.height=32", "data.width=32", "data.batch_size=6",
                               "train.max_steps=1", f"train.output_dir={run}"]))
    load_trainable_weights = state.load_trainable_weights

    def misshapen(path, model):  # a bug planted inside the export: torch's own shape error
        load_trainable_weights(path, model)
        torch.zeros(2, 3) @ torch.zeros(4, 5)

    monkeypatch.setattr(state, "load_trainable_weights", misshapen)
    capsys.readouterr()
    with pytest.raises(RuntimeError, match="cannot be multiplied"):
        export_main([str(run), "--out", str(tmp_path / "export")])
    assert "error:" not in capsys.readouterr().err  # not said as bad input
    monkeypatch.undo()
    assert export_main([str(run / "checkpoints"), "--out", str(tmp_path / "export")]) == 2  # bad input: one line
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {run / 'checkpoints'}: no complete checkpoint (neither a step-N directory nor a run with "
                   "one)"], err
    assert export_main([str(run), "--out", str(tmp_path / "export")]) == 0  # the same command, the bug gone
