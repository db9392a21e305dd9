"""Precomputed shards: written by data.precompute, read by the stream, and the same loss as online features."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from data.clips import cut_clip
from data.precompute import clip_rng, main
from data.collate import collate
from data.schema import decode_precomputed, decode_sample
from data.stream import DataError, ShardStream
from data.tarindex import index_shard, read_sample
from train import losses
from core.config import Config
from core.config_io import load_config
from model.build import build

ROOT = Path(__file__).resolve().parents[1]
SIZE = ["data.num_frames=5", "data.height=32", "data.width=32", "train.device=cpu"]


@pytest.fixture(scope="module")
def precomputed(tiny_shards, tmp_path_factory):
    out = tmp_path_factory.mktemp("precomputed")
    code = main(["--shards", str(tiny_shards), "--out", str(out), "--config", str(ROOT / "configs" / "demo.yaml"),
                 *SIZE])
    assert code == 0
    return out


def test_precompute_writes_every_sample_with_its_settings(tiny_shards, precomputed):
    raw = sorted(Path(tiny_shards).glob("*.tar"))
    out = sorted(precomputed.glob("*.tar"))
    assert [p.name for p in out] == [p.name for p in raw]
    assert [len(index_shard(str(p))) for p in out] == [len(index_shard(str(p))) for p in raw]
    summary = json.loads((precomputed / "precompute-rank-000.json").read_text())
    assert summary["samples"] == 12 and summary["bad"] == 0
    assert summary["clip"] == dict(num_frames=5, height=32, width=32, fps=15.0, mask="tracked")


def test_stream_reads_precomputed_and_refuses_other_settings(precomputed):
    stream = ShardStream(str(precomputed), batch_size=4, seed=0, num_frames=5, height=32, width=32)
    batch = next(iter(stream))
    f = batch["features"]
    assert f["latents"].shape == (4, 16, 2, 4, 4) and f["vace_context"].shape == (4, 96, 2, 4, 4)
    assert f["text_mask"].dtype == torch.bool and f["motion"].shape[:2] == (4, 5)
    other = ShardStream(str(precomputed), batch_size=4, seed=0, num_frames=9, height=32, width=32,
                        min_samples_for_bad_check=1000)
    it = iter(other)
    with pytest.raises(DataError, match="no usable sample"):
        next(it)
    assert other.stats.bad == 12 and "precomputed for" in other.stats.last_bad[-1][2]


def test_flow_matching_loss_equals_online_features(tiny_shards, precomputed):
    cfg = load_config(Config, ["--config", str(ROOT / "configs" / "demo.yaml"), *SIZE])
    torch.manual_seed(0)
    model, frozen = build(cfg.model, torch.device("cpu"))
    model.eval()
    shard = sorted(Path(tiny_shards).glob("*.tar"))[0]
    index = index_shard(str(shard))
    raw = decode_sample(read_sample(index, 2))
    clip = cut_clip(raw, num_frames=5, fps=15.0, height=32, width=32, rng=clip_rng(raw["key"], cfg.train.seed))
    online = frozen.inputs(collate([clip]), torch.device("cpu"))

    pre_index = index_shard(str(precomputed / shard.name))
    pre = frozen.inputs(collate([decode_precomputed(read_sample(pre_index, 2))]), torch.device("cpu"))
    assert set(pre) == set(online)

    def fm(inputs):
        inputs = dict(inputs)
        latents = inputs.pop("latents")
        g = torch.Generator().manual_seed(7)
        sigmas = losses.sample_sigmas(1, generator=g)
        noise = torch.randn(latents.shape, generator=g)
        with torch.no_grad():
            out = model(latents=losses.add_noise(latents, noise, sigmas), timestep=sigmas * 1000, **inputs)
        return losses.flow_matching_loss(out.pred, losses.flow_matching_target(latents, noise))

    torch.testing.assert_close(fm(pre), fm(online), rtol=1e-5, atol=1e-6)
    for name in online:
        torch.testing.assert_close(pre[name], online[name], rtol=1e-5, atol=1e-5, msg=name)


def test_training_runs_on_precomputed_shards(precomputed, tmp_path):
    cfg = load_config(Config, ["--config", str(ROOT / "configs" / "demo.yaml"), *SIZE, f"data.shards={precomputed}",
                               "data.batch_size=4", "train.max_steps=2", f"train.output_dir={tmp_path / 'run'}"])
    from train.trainer import Trainer

    trainer = Trainer(cfg)
    assert trainer.stream.kind == "precomputed"
    assert not trainer.frozen.loaded and trainer.frozen.modules() == {}  # UMT5, VAE, CLIP never loaded
    assert (trainer.frozen.text_dim, trainer.frozen.image_dim) == (32, 32)
    result = trainer.run()
    assert (result.export_dir / "model.safetensors").is_file()


def test_bad_arguments_exit_2(tmp_path, capsys):
    assert main(["--shards", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert main(["--shards", str(tmp_path), "--out", str(tmp_path / "o"), "model.bogus=1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert all(line.startswith("error: ") for line in err) and len(err) == 2
    with pytest.raises(SystemExit) as exc:
        main(["--shards", str(tmp_path), "--out", str(tmp_path / "o"), "--batch-size", "0"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--batch-size: must be >= 1, got 0" in err[0], err


def test_a_folder_holding_other_files_is_refused(tiny_shards, precomputed, tmp_path, capsys):
    (tmp_path / "raw.tar").write_bytes(b"not ours")
    args = ["--shards", str(tiny_shards), "--config", str(ROOT / "configs" / "demo.yaml"), *SIZE]
    assert main([*args, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not empty and not written by data.precompute (raw.tar)" in err[0], err
    assert (tmp_path / "raw.tar").read_bytes() == b"not ours"
    # the module's precomputed folder is this writer's own: refused by nobody else, e.g. not by the evaluation
    from core.outputs import OutputError, check

    with pytest.raises(OutputError, match="holds the output of data.precompute"):
        check(precomputed, writer="evaluation.evaluate")


@pytest.mark.multiprocess
@pytest.mark.slow
def test_two_processes_split_the_shards(tiny_shards, tmp_path):
    import os
    import subprocess
    import sys

    out = tmp_path / "pre2"
    torchrun = Path(sys.executable).with_name("torchrun")
    result = subprocess.run(
        [str(torchrun), "--standalone", "--nproc_per_node", "2", "-m", "data.precompute", "--shards", str(tiny_shards),
         "--out", str(out), "--config", str(ROOT / "configs" / "demo.yaml"), *SIZE],
        cwd=ROOT, capture_output=True, text=True, timeout=300, env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    assert result.returncode == 0, result.stderr[-3000:]
    summaries = [json.loads((out / f"precompute-rank-{r:03d}.json").read_text()) for r in range(2)]
    assert [s["world_size"] for s in summaries] == [2, 2]
    assert [len(s["shards"]) for s in summaries] == [1, 1]  # 2 input shards, one per rank
    assert sum(s["samples"] for s in summaries) == 12
    assert sorted(p.name for p in out.glob("*.tar")) == sorted(p.name for p in Path(tiny_shards).glob("*.tar"))
