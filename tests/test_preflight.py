"""Real weights as users have them, and the preflight (`train/main.py --dry-run`).

The models are tiny twins laid out exactly as the published repositories are (Wan2.1-VACE-1.3B-diffusers:
model_index.json, transformer/, vae/, text_encoder/, tokenizer/, scheduler/; Wan2.1-I2V-14B-480P-Diffusers:
image_encoder/ + image_processor/), used as local directories and as hub ids in an offline hub cache written
as `snapshot_download` writes it (HF_HUB_OFFLINE=1, no network), loaded through model.build and train();
and the same two repositories at the real dimensions with placeholder weights, which a dry run plans from
without reading a weight. Each wrong input is one line and exit status 2.
"""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import pytest
import torch
import webdataset as wds
from diffusers import WanVACETransformer3DModel

from core.config import Config, ModelConfig
from core.config_io import ConfigError, load_config
from model import build, hub, memory, presets, sources
from model.conditioned import ConditionedVACE
from model.image_input import letterbox
from train import plan, setup
from train.main import main
from tests import layouts

ROOT = Path(__file__).resolve().parents[1]
PH2D = str(ROOT / "configs" / "ph2d.yaml")
VACE_ID, I2V_ID = f"Wan-AI/{presets.VACE_REPO}", f"Wan-AI/{presets.I2V_REPO}"
PAPER_SAMPLES = 40  # one global batch of the paper's run (5 per GPU on 8 GPUs)


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    return presets.save_tiny_published(tmp_path_factory.mktemp("published"), seed=5)


@pytest.fixture(scope="module")
def real_layout(tmp_path_factory):
    return layouts.real_config_layout(tmp_path_factory.mktemp("real-configs"))


@pytest.fixture(scope="module")
def paper_shards(tmp_path_factory):
    """One 81-frame clip at 480x832 (the paper's shape), stored 40 times under different keys (a dry run reads
    one sample and counts the rest from the tar headers)."""
    from data.synthetic import world as synthetic
    from data.schema import encode_sample

    clip = synthetic.render_clip(index=0, seed=0, frames=82, height=480, width=832, fps=15.0, image_size=224)
    sample = encode_sample(key=clip.key, video=clip.video, mask=clip.mask, motion=clip.motion, objects=clip.objects,
                           embodiment_image=clip.embodiment_image, meta=clip.meta)
    out = tmp_path_factory.mktemp("paper-shards")
    with wds.TarWriter(str(out / "shard-000000.tar")) as w:
        for i in range(PAPER_SAMPLES):
            w.write(dict(sample, __key__=f"episode{i:03d}/000000"))
    return out


@pytest.fixture
def offline_cache(tmp_path, monkeypatch, published):
    """HF_HOME with both tiny repositories fetched into it, HF_HUB_OFFLINE=1, and no socket may connect."""
    hf_home = tmp_path / "hf-home"
    vace, i2v = published
    commits = {VACE_ID: layouts.into_hub_cache(vace, hf_home, VACE_ID).name,
               I2V_ID: layouts.into_hub_cache(i2v, hf_home, I2V_ID).name}
    monkeypatch.setenv("HF_HOME", str(hf_home))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")

    def no_network(*args, **kwargs):
        raise AssertionError("a network connection was attempted")

    monkeypatch.setattr(socket, "create_connection", no_network)
    monkeypatch.setattr(socket.socket, "connect", no_network)
    return hf_home, commits


def _exit_2_line(capsys, argv: list[str]) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


# --------------------------------------------------------------------------- loading as users have the weights


@pytest.mark.parametrize("encoder", ["root", "image_encoder"])
def test_published_layouts_load_from_local_directories(published, encoder):
    vace, i2v = published
    m = ModelConfig(preset="tiny", pretrained=str(vace),
                    image_encoder=str(i2v if encoder == "root" else i2v / "image_encoder"))
    backbone, frozen = build.frozen_models(m, torch.device("cpu"))
    mem = presets.tiny_components(seed=5)
    torch.testing.assert_close(backbone.state_dict(), mem["transformer"].state_dict(), rtol=0, atol=0)
    images = torch.randint(0, 256, (2, 40, 48, 3), dtype=torch.uint8)
    with torch.no_grad():
        crop = mem["image_processor"].crop_size["height"]
        boxed = [letterbox(image, crop) for image in images.numpy()]  # as encode_image does (model/image_input.py)
        pixels = mem["image_processor"](images=boxed, return_tensors="pt").pixel_values
        expected = mem["image_encoder"](pixel_values=pixels, output_hidden_states=True).hidden_states[-2]
    torch.testing.assert_close(frozen.encode_image(images), expected)  # the processor came from image_processor/


def test_published_layouts_load_as_hub_ids_offline(published, offline_cache):
    hf_home, commits = offline_cache
    for image_encoder in (I2V_ID, f"{I2V_ID}/image_encoder"):
        m = ModelConfig(preset="tiny", pretrained=VACE_ID, image_encoder=image_encoder,
                        pretrained_revision=commits[VACE_ID])
        backbone, frozen = build.frozen_models(m, torch.device("cpu"))
        assert frozen.tokenizer(["pick up the red cube"]).input_ids[0][-1] == 1  # from the snapshot's tokenizer/
    src = sources.checked_sources(preset="tiny", pretrained=VACE_ID, image_encoder=f"{I2V_ID}@main")
    snapshots = hf_home / "hub" / f"models--{I2V_ID.replace('/', '--')}" / "snapshots"
    assert src.image_encoder.parent.parent == snapshots and src.image_processor.name == "image_processor"
    local = build.frozen_models(ModelConfig(preset="tiny", pretrained=str(published[0]),
                                            image_encoder=str(published[1])), torch.device("cpu"))[0]
    torch.testing.assert_close(backbone.state_dict(), local.state_dict(), rtol=0, atol=0)


def test_a_partial_download_serves_what_it_holds(published, tmp_path, monkeypatch):
    """`hf download I2V --include "image_encoder/*.safetensors" ...` leaves the 14B transformer and the .bin twin
    of the CLIP weights out; huggingface_hub >= 2 knows it from its cached tree listing and calls the snapshot
    incomplete (IncompleteSnapshotError): the run goes on when the files it reads are there."""
    pytest.importorskip("huggingface_hub._tree_cache")
    _, i2v = published
    layouts.into_hub_cache(i2v, tmp_path, I2V_ID,
                           not_fetched={"transformer/diffusion_pytorch_model.safetensors": 10**10,
                                        "image_encoder/pytorch_model.bin": 10**9})
    monkeypatch.setenv("HF_HOME", str(tmp_path))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    encoder, processor = sources.image_encoder_sources(I2V_ID)
    assert (encoder.name, processor.name) == ("image_encoder", "image_processor")
    (encoder / "model.safetensors").unlink()  # what the run reads must be there: named in one line
    with pytest.raises(ConfigError, match=r"model.image_encoder: .*image_encoder holds no weights"):
        sources.image_encoder_sources(f"{I2V_ID}@main")


def test_train_runs_from_hub_ids_offline(offline_cache, tiny_shards, tmp_path):
    from train.trainer import train

    cfg = load_config(Config, ["--config", str(ROOT / "configs" / "demo.yaml"), f"data.shards={tiny_shards}",
                               "data.num_frames=5", "data.height=32", "data.width=32", "data.batch_size=6",
                               f"model.pretrained={VACE_ID}", f"model.image_encoder={I2V_ID}", "train.max_steps=1",
                               f"train.output_dir={tmp_path / 'run'}", "logging.progress=false"])
    result = train(cfg)
    assert result.num_steps == 1 and (result.export_dir / "config.json").is_file()


def test_image_encoder_forms_and_processor_override(published, tmp_path):
    _, i2v = published
    clip_dir = presets.save_tiny_pretrained(tmp_path / "plain")[1]  # a CLIPVisionModel dir with its own processor
    assert sources.image_encoder_sources(str(clip_dir)) == (clip_dir, clip_dir)
    for ref in (i2v, i2v / "image_encoder"):
        assert sources.image_encoder_sources(str(ref)) == (i2v / "image_encoder", i2v / "image_processor")
    alone = layouts.copy_tree(i2v / "image_encoder", tmp_path / "alone")
    assert sources.image_encoder_sources(str(alone), processor=str(i2v)) == (alone, i2v / "image_processor")
    assert sources.image_encoder_sources(str(alone), processor=str(clip_dir)) == (alone, clip_dir)


def test_backbone_dims_are_checked_before_any_weight(real_layout):
    vace, _ = real_layout  # placeholder weights: reading one would fail differently
    config = sources.read_json(vace / "transformer" / "config.json", "test")
    sources.check_backbone_dims(config, presets.REAL_PRESET, "x")
    with pytest.raises(ConfigError) as e:
        sources.check_backbone_dims(dict(config, ffn_dim=4096), presets.REAL_PRESET, "x")
    assert str(e.value).endswith("ffn_dim 4096 (preset 8960)")
    broken = layouts.copy_tree(vace, vace.parent / "narrow")
    (broken / "transformer" / "config.json").write_text(
        (vace / "transformer" / "config.json").read_text().replace('"num_layers": 30', '"num_layers": 28'))
    with pytest.raises(ConfigError, match=r"num_layers 28 \(preset 30\)$"):
        build.frozen_models(ModelConfig(preset=presets.REAL_PRESET, pretrained=str(broken),
                                        image_encoder=str(real_layout[1])), torch.device("cpu"))


# --------------------------------------------------------------------------- the dry run


def _ph2d(vace, image_encoder, shards, *extra) -> list[str]:
    return ["--config", PH2D, f"model.pretrained={vace}", f"model.image_encoder={image_encoder}",
            f"data.shards={shards}", "--dry-run", *extra]


def test_dry_run_on_ph2d_at_the_real_dimensions(real_layout, paper_shards, capsys):
    """docs/training.md's command with --dry-run: the real preset on the meta device, placeholder weights never read."""
    vace, i2v = real_layout
    started = time.perf_counter()
    main(_ph2d(vace, i2v / "image_encoder", paper_shards, "--world-size", "8"))
    seconds = time.perf_counter() - started
    out = capsys.readouterr().out
    for text in ("trainable 0.878 B", "frozen backbone 1.419 B", "text_encoder 5.681 B", "5 per process x 8 processes",
                 "= 40 per step (fsdp)", "1 steps per epoch", "32760 latent tokens per sample (21x60x104 latents)",
                 "1.2 PFLOP per sample", "full checkpointing", "at 40% MFU of H100 (assumed)"):
        assert text in out, (text, out)
    assert seconds < 15, seconds  # the imports are paid already; configs, meta model, one decoded 81-frame clip


def test_dry_run_on_ph2d_with_tiny_twins_as_hub_ids_offline(offline_cache, paper_shards, capsys):
    main(_ph2d(VACE_ID, I2V_ID, paper_shards, "model.preset=tiny"))
    out = capsys.readouterr().out
    assert "dry run: the run would start" in out and f"models--{VACE_ID.replace('/', '--')}" in out
    assert "5 per process x 1 processes x 1 accumulation = 5 per step (single); 8 steps per epoch" in out


def test_dry_run_under_a_launcher_plans_its_world_and_prints_on_rank_0(real_layout, paper_shards, capsys, monkeypatch):
    vace, i2v = real_layout
    monkeypatch.setattr(plan, "visible_gpus", lambda: (8, "NVIDIA H100 80GB HBM3"))  # an 8-GPU node
    for rank in (1, 0):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "8")
        monkeypatch.setenv("LOCAL_WORLD_SIZE", "8")
        main(_ph2d(vace, i2v, paper_shards))
        out = capsys.readouterr().out
        assert (out == "") == (rank == 1)
    assert "of NVIDIA H100 80GB HBM3 (989 TFLOP/s" in out and "40 per step (fsdp)" in out


@pytest.mark.multiprocess
@pytest.mark.slow
def test_dry_run_under_accelerate_launch(real_layout, paper_shards):
    """Two processes started by accelerate (torchrun underneath, launch/accelerate/cpu.yaml): both check, rank 0
    prints the plan of the 2-process run, both exit 0 (about 25 s on 2 cores: two interpreters import torch)."""
    import subprocess
    import sys

    vace, i2v = real_layout
    env = dict(os.environ, PYTHONWARNINGS="ignore",
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    accelerate = Path(sys.executable).with_name("accelerate")
    result = subprocess.run([str(accelerate), "launch", "--config_file", str(ROOT / "launch/accelerate/cpu.yaml"),
                             "train/main.py", *_ph2d(vace, i2v, paper_shards)], cwd=ROOT, env=env, capture_output=True,
                            text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.count("dry run: the run would start") == 1
    assert "5 per process x 2 processes x 1 accumulation = 10 per step (fsdp)" in result.stdout


def test_wrong_inputs_are_one_line_and_exit_2(real_layout, published, paper_shards, tmp_path, monkeypatch, capsys):
    vace, i2v = real_layout
    monkeypatch.setenv("HF_HOME", str(tmp_path / "empty-home"))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    line = _exit_2_line(capsys, _ph2d(VACE_ID, i2v, paper_shards))
    assert VACE_ID in line and str(tmp_path / "empty-home" / "hub") in line and f"hf download {VACE_ID}" in line
    alone = layouts.copy_tree(i2v / "image_encoder", tmp_path / "clip-alone")
    line = _exit_2_line(capsys, _ph2d(vace, alone, paper_shards))
    assert "model.image_encoder: no image processor config near" in line and str(alone) in line
    line = _exit_2_line(capsys, _ph2d(published[0], published[1], paper_shards))  # tiny weights, real preset
    assert "model.pretrained:" in line and "num_layers 4 (preset 30)" in line
    line = _exit_2_line(capsys, _ph2d(vace, i2v, paper_shards, "--world-size", "9"))
    assert f"holds {PAPER_SAMPLES} samples, fewer than one global batch of 45" in line
    line = _exit_2_line(capsys, _ph2d(vace, i2v, paper_shards, "data.global_batch_size=40", "--world-size", "4"))
    assert "data.global_batch_size: 40 != data.batch_size 5 x 4 processes" in line


def test_more_processes_than_gpus(real_layout, paper_shards, monkeypatch, capsys):
    cfg = Config()
    cfg.train.device = "cuda"
    with pytest.raises(ConfigError, match="4 processes were launched on this node and it has 2 visible GPUs"):
        setup.check_devices(cfg, local_processes=4, visible_gpus=2)
    setup.check_devices(cfg, local_processes=2, visible_gpus=2)
    setup.check_devices(cfg, local_processes=4, visible_gpus=0)  # a login node: checked where the run starts
    cfg.train.device = "cpu"
    setup.check_devices(cfg, local_processes=4, visible_gpus=2)
    # The CLI path: 4 processes launched on a node whose CUDA_VISIBLE_DEVICES shows 2 GPUs.
    vace, i2v = real_layout
    monkeypatch.setattr(plan, "visible_gpus", lambda: (2, "NVIDIA H100 80GB HBM3"))
    for key, value in dict(RANK="0", WORLD_SIZE="4", LOCAL_WORLD_SIZE="4", CUDA_VISIBLE_DEVICES="0,1").items():
        monkeypatch.setenv(key, value)
    line = _exit_2_line(capsys, _ph2d(vace, i2v, paper_shards))
    assert "train.device: cuda" in line and "2 visible GPUs (CUDA_VISIBLE_DEVICES=0,1)" in line


def test_trajectory_models_resolve_as_hub_ids_offline(tmp_path, monkeypatch, capsys):
    from data.trajectories import main as trajectories
    from data.trajectory.config import TrajectoryConfig
    from data.trajectory.pipeline import model_dirs
    from data.trajectory.tiny import save_tiny_models

    ids = {"detection": "IDEA-Research/grounding-dino-tiny", "tracking": "facebook/sam2.1-hiera-tiny",
           "depth": "depth-anything/Depth-Anything-V2-Small-hf"}
    paths = save_tiny_models(tmp_path / "models")
    for section, path in paths.items():
        layouts.into_hub_cache(Path(path), tmp_path / "hf", ids[section])
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    cfg = load_config(TrajectoryConfig, [f"{s}.model={i}" for s, i in ids.items()])
    dirs = model_dirs(cfg)
    assert all(Path(d, "config.json").is_file() and "snapshots" in d for d in dirs.values())
    shards = tmp_path / "in"
    shards.mkdir()
    (shards / "a.tar").write_bytes(b"")
    argv = ["--input", str(shards), "--out", str(tmp_path / "out"), *(f"{s}.model={i}" for s, i in ids.items())]
    capsys.readouterr()
    assert trajectories([*argv, "depth.model=depth-anything/not-fetched"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "depth.model: depth-anything/not-fetched" in err[0] and "hf download" in err[0]


# --------------------------------------------------------------------------- the memory estimate


def _saved_tensor_bytes(model: ConditionedVACE, inputs: dict, policy: str) -> int:
    """Bytes autograd saves in one forward (parameters excluded, each storage once)."""
    model.activation_checkpointing = policy
    params = {p.untyped_storage()._cdata for p in model.parameters()}
    seen: dict[int, int] = {}

    def pack(t):
        storage = t.untyped_storage()
        if storage._cdata not in params:
            seen[storage._cdata] = storage.nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        model.denoise(**inputs)
    return sum(seen.values())


def _fake(module: torch.nn.Module, dtype: torch.dtype) -> torch.nn.Module:
    """Replace every parameter and buffer of a meta-device module by a fake CPU tensor (under a FakeTensorMode)."""
    for sub in module.modules():
        for name, p in list(sub._parameters.items()):
            if p is not None:
                sub._parameters[name] = torch.nn.Parameter(torch.zeros(p.shape, dtype=dtype),
                                                           requires_grad=p.requires_grad)
        for name, b in list(sub._buffers.items()):
            if b is not None:
                sub._buffers[name] = torch.zeros(b.shape, dtype=dtype if b.is_floating_point() else b.dtype)
    return module


def test_activation_coefficients_match_what_autograd_saves():
    """model/memory.py's per-block coefficients (measured on single blocks) against a 4-layer model at the real
    width in bf16, run on fake CPU tensors (the CPU kernels' choices, e.g. SDPA's flash kernel, and the tensors
    they save, without computing anything; the same bytes as a real CPU forward, checked by hand)."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    config = dict(presets.WAN_VACE_1_3B, num_layers=4, vace_layers=[0, 2])
    with torch.device("meta"):
        model = ConditionedVACE(WanVACETransformer3DModel(**config), text_dim=4096, image_dim=32)
    d, text_len, side = 1536, 16, 32
    shape = memory.ActivationShape(tokens=2 * (side // 2) ** 2, text_tokens=text_len, batch=1, dim=d,
                                   ffn=config["ffn_dim"], dit_backprop=3, adapter_blocks=2)
    with FakeTensorMode(allow_non_fake_inputs=True):
        model = _fake(model, torch.bfloat16)
        x = dict(latents=torch.randn(1, 16, 2, side, side), timestep=torch.tensor([500.0]),
                 text_features=torch.randn(1, text_len, 4096), vace_context=torch.randn(1, 96, 2, side, side),
                 cond_tokens=torch.randn(1, 8, d))
        x = {k: v.to(torch.bfloat16) for k, v in x.items()}
        for policy in ("none", "full"):
            measured, estimated = _saved_tensor_bytes(model, x, policy), memory.saved_bytes(shape, policy)
            assert abs(estimated / measured - 1) < 0.03, (policy, measured, estimated)


def test_memory_estimate_of_the_paper_run():
    """Batch 5 per GPU, 8 GPUs, FSDP2, full checkpointing, bf16 backbone, raw shards (the encoders loaded)."""
    shape = memory.ActivationShape(tokens=32760, text_tokens=512, batch=5, dim=1536, ffn=8960, dit_backprop=29,
                                   adapter_blocks=15)
    e = memory.estimate_memory(frozen_params=1_418_996_800, encoder_params=6_439_000_000, trainable_params=878_053_263,
                               largest_unit_params=49_000_000, world=8, parallelism="fsdp", frozen_bytes=2,
                               shape=shape, policy="full")
    assert e.frozen_backbone == 2 * 1_418_996_800 and e.trainable_state == 16 * 878_053_263 / 8
    assert 40 < e.activations / 2**30 < 50 and 55 < e.total / 2**30 < 65
    one = memory.activation_bytes(memory.ActivationShape(**{**vars(shape), "batch": 1}), "full")
    assert e.activations == pytest.approx(5 * one)
    assert memory.activation_bytes(shape, "none") > memory.activation_bytes(shape, "selective") > e.activations


def test_hub_references_parse():
    assert hub.parse_hub_ref("Wan-AI/Wan2.1-VACE-1.3B-diffusers") == hub.HubRef("Wan-AI/Wan2.1-VACE-1.3B-diffusers")
    assert hub.parse_hub_ref(f"{I2V_ID}/image_encoder@abc123") == hub.HubRef(I2V_ID, "image_encoder", "abc123")
    assert hub.parse_hub_ref("org/name", revision="v1") == hub.HubRef("org/name", "", "v1")
    for path in ("/models/wan", "./wan", "~/wan", "wan"):
        assert hub.parse_hub_ref(path) is None
    with pytest.raises(ConfigError, match="differs"):
        hub.parse_hub_ref("org/name@v1", revision="v2")
    with pytest.raises(ConfigError, match="applies to hub ids only"):
        hub.resolve(str(ROOT), what="model.pretrained", revision="main")
    assert os.fspath(hub.resolve(str(ROOT), what="x")) == str(ROOT)
