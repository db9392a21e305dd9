"""Fidelity and latent-space metrics against independent implementations and closed forms."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from evaluation.metrics import (cross_correlation, frechet_distance, frechet_distance_of_features, linear_probe, psnr,
                                ssim)


class StandInI3D(torch.nn.Module):
    """A stand-in for the I3D weights file of the standard FVD (none can be downloaded here), scripted by the tests:
    a TorchScript module with the detector's call signature, detector(x, rescale=False, resize=True,
    return_features=True) -> features [N, D], x [N, 3, F, H, W] in [-1, 1]. The code path evaluation takes with it
    (evaluation/evaluate.py `_load_i3d`) is the real one; only the features are not I3D's."""

    def forward(self, x: torch.Tensor, rescale: bool = False, resize: bool = True,
                return_features: bool = True) -> torch.Tensor:
        layout = torch.nn.functional.adaptive_avg_pool3d(x, (1, 2, 2)).flatten(1)  # coarse colour layout, 12 values
        return torch.cat([layout, x.std(dim=(2, 3, 4))], 1)


def stand_in_i3d(path) -> str:
    torch.jit.script(StandInI3D()).save(str(path))
    return str(path)


def _videos(seed=0, frames=3, size=24):
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(2, frames, size, size, 3, generator=g, dtype=torch.float64)
    pred = (target + 0.1 * torch.randn(target.shape, generator=g, dtype=torch.float64)).clamp(0, 1)
    return pred, target


def test_psnr_matches_scikit_image():
    pred, target = _videos()
    ref = np.mean([peak_signal_noise_ratio(t.numpy(), p.numpy(), data_range=1.0)
                   for pv, tv in zip(pred, target) for p, t in zip(pv, tv)])
    assert psnr(pred, target) == pytest.approx(ref, rel=1e-9)


def test_ssim_matches_scikit_image():
    pred, target = _videos(seed=1)
    ref = np.mean([structural_similarity(t.numpy(), p.numpy(), data_range=1.0, channel_axis=-1, gaussian_weights=True,
                                         sigma=1.5, use_sample_covariance=False)
                   for pv, tv in zip(pred, target) for p, t in zip(pv, tv)])
    assert ssim(pred, target) == pytest.approx(ref, rel=1e-9)
    assert ssim(target, target) == pytest.approx(1.0)


def test_frechet_distance_closed_form_on_gaussians():
    # Diagonal covariances: FD = |mu1 - mu2|^2 + sum (s1 + s2 - 2 sqrt(s1 s2)).
    mu1, mu2 = torch.tensor([0.0, 1.0, 2.0]), torch.tensor([1.0, 1.0, 0.0])
    s1, s2 = torch.tensor([1.0, 4.0, 9.0]), torch.tensor([4.0, 1.0, 1.0])
    expected = float((mu1 - mu2).pow(2).sum() + (s1 + s2 - 2 * (s1 * s2).sqrt()).sum())
    assert frechet_distance(mu1, torch.diag(s1), mu2, torch.diag(s2)) == pytest.approx(expected, rel=1e-12)
    # A general pair: rotating both covariances by the same orthogonal matrix changes nothing.
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64))
    rotated = frechet_distance(q @ mu1.double(), q @ torch.diag(s1).double() @ q.T, q @ mu2.double(),
                               q @ torch.diag(s2).double() @ q.T)
    assert rotated == pytest.approx(expected, rel=1e-9)
    # From samples it converges to the population value.
    g = torch.Generator().manual_seed(1)
    a = torch.randn(200_000, 3, generator=g, dtype=torch.float64) * s1.sqrt() + mu1
    b = torch.randn(200_000, 3, generator=g, dtype=torch.float64) * s2.sqrt() + mu2
    assert frechet_distance_of_features(a, b) == pytest.approx(expected, rel=0.02)
    assert frechet_distance_of_features(a, a) == pytest.approx(0.0, abs=1e-6)


def test_linear_probe_reads_what_an_embedding_carries():
    g = torch.Generator().manual_seed(0)
    labels = [i % 3 for i in range(90)]
    centres = torch.randn(3, 8, generator=g) * 4
    z = centres[torch.tensor(labels)] + torch.randn(90, 8, generator=g)
    assert linear_probe(z, labels)["accuracy"] > 0.95
    noise = torch.randn(90, 8, generator=g)
    result = linear_probe(noise, labels)
    assert result["accuracy"] < 0.6 and result["classes"] == 3 and result["test_samples"] == 30
    # k-fold: every sample tested once, by a probe that did not see it.
    cv = linear_probe(z, labels, folds=5)
    assert cv["accuracy"] > 0.95 and cv["test_samples"] == 90 and cv["folds"] == 5
    assert linear_probe(noise, labels, folds=5)["accuracy"] < 0.6
    with pytest.raises(ValueError, match="folds"):
        linear_probe(z, labels, folds=1)


def test_cross_correlation_of_independent_and_dependent_spaces():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(5000, 4, generator=g)
    assert cross_correlation(a, torch.randn(5000, 4, generator=g))[0] < 0.03
    value, corr = cross_correlation(a, a)
    assert corr.shape == (4, 4) and torch.allclose(corr.diagonal(), torch.ones(4, dtype=torch.float64))
    assert 0.25 <= value < 0.28  # the 4 unit diagonal entries of 16, the rest near 0


def test_evaluate_on_an_export_writes_what_it_can_and_names_the_rest(tiny_shards, counterpart_shards, tmp_path,
                                                                     monkeypatch):
    import json

    from core.config import Config
    from core.config_io import load_config
    from evaluation.evaluate import main as evaluate_main
    from train.trainer import train

    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    cfg = load_config(Config, ["--config", str(root / "configs" / "demo.yaml"), f"data.shards={tiny_shards}",
                               "data.num_frames=5", "data.height=32", "data.width=32", "train.max_steps=2",
                               f"train.output_dir={tmp_path / 'run'}"])
    export = train(cfg).export_dir
    out = tmp_path / "eval"
    code = evaluate_main(["--export", str(export), "--shards", str(tiny_shards), "--out", str(out), "--steps", "2",
                          "--max-clips", "8", "--videos", "1", "--num-frames", "5", "--height", "32", "--width", "32"])
    assert code == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["clips"] == 8
    # Sampled as a user's inference samples: the export's settings, --steps overriding one of them; what ran is
    # recorded.
    exported = json.loads((export / "config.json").read_text())["sampler"]
    assert m["sampler"] == dict(exported, steps=2) and m["sampler"]["scheduler"] == "unipc"
    assert m["export"]["path"] == str(export) and m["export"]["hash"] and m["shards"] == str(tiny_shards)
    assert 0 < m["reconstruction"]["psnr"] < 100 and -1 <= m["reconstruction"]["ssim"] <= 1
    assert set(m["unavailable"]) >= {"lpips", "fvd"} and "--i3d" in m["unavailable"]["fvd"]
    probes = m["disentanglement"]["probes"]
    assert {"task_from_z_task", "embodiment_from_z_task", "task_from_z_emb", "embodiment_from_z_emb"} <= set(probes)
    assert 0 <= probes["embodiment_from_mask"]["accuracy"] <= 1 and "embodiment_from_mask_area" in probes
    assert 0 <= m["disentanglement"]["mean_abs_cross_correlation"] <= 1
    assert (out / "videos" / "reconstruction-000.mp4").stat().st_size > 0
    assert any(p.name.startswith("transfer-") for p in (out / "videos").iterdir())
    cond = m["conditioning"]
    assert cond["injection"] == "gate" and len(cond["cond_ratio_per_block"]) == 2 and cond["cond_ratio"] > 0
    swap = m["cross_embodiment"]
    assert swap["clips"] == 8 and swap["agent_words"] == "keep"
    assert swap["swap_change_inside_mask"] > 0 and swap["swap_change_outside_mask"] >= 0
    assert 0 < swap["background"]["psnr"] < 100 and 0 < swap["background"]["fraction"] <= 1
    assert "data.synthetic --counterparts" in m["unavailable"]["transfer_vs_counterpart"]  # none in these shards
    assert "--vace-baseline" in m["unavailable"]["vace_baseline"]
    probe = swap["transfer_probe"]  # 8 clips of 2 embodiments, every one transferred to the other
    assert probe["chance"] == 0.5 and probe["chance_rule"] == "1 / number of embodiments" and probe["transfers"] == 8
    for name in ("target_accuracy", "source_rate", "source_crop_accuracy", "reconstruction_accuracy"):
        assert 0 <= probe[name] <= 1, name
    assert probe["target_accuracy"] + probe["source_rate"] == pytest.approx(1)  # two embodiments: one or the other
    assert "transfer_probe" not in m["unavailable"] and "--i3d" in m["unavailable"]["transfer_fvd"]
    assert {p.name for p in (out / "plots").iterdir()} >= {"tsne-z_task-by-task.png", "correlation-task-embodiment.png"}

    # With LPIPS weights in the official on-disk format (random values here) LPIPS is computed.
    from tests.test_lpips import write_random_weights

    weights = write_random_weights(tmp_path / "lpips")
    code = evaluate_main(["--export", str(export), "--shards", str(tiny_shards), "--out", str(tmp_path / "eval-lpips"),
                          "--steps", "1", "--max-clips", "2", "--videos", "0", "--num-frames", "5", "--height", "32",
                          "--width", "32", "--lpips-weights", str(weights)])
    assert code == 0
    m = json.loads((tmp_path / "eval-lpips" / "metrics.json").read_text())
    assert m["reconstruction"]["lpips"] > 0 and "lpips" not in m["unavailable"]
    assert "single embodiment" in m["unavailable"]["transfer_probe"]  # 2 clips of one embodiment: no transfer
    # On shards with counterparts, with the stand-in I3D (loaded once for both FVDs): transfers against their
    # counterparts, the transfer probe and the transfer FVD per target embodiment (6 clips: 4 of one embodiment,
    # transferred to the other, and 2 of the other, transferred back).
    i3d, loads = stand_in_i3d(tmp_path / "i3d.pt"), []
    load = torch.jit.load
    monkeypatch.setattr(torch.jit, "load", lambda *a, **k: loads.append(a) or load(*a, **k))
    from bench.judge import crops_of_world
    from evaluation import judge as J

    J.save(J.train(*crops_of_world(2, seed=3, frames=5, size=32, mask="tracked"), steps=5), tmp_path / "judge.pt")
    code = evaluate_main(["--export", str(export), "--shards", str(counterpart_shards), "--out",
                          str(tmp_path / "eval-counterparts"), "--steps", "1", "--max-clips", "6", "--videos", "0",
                          "--num-frames", "5", "--height", "32", "--width", "32", "--i3d", i3d,
                          "--fvd-min-clips", "2", "--vace-baseline", "--judge", str(tmp_path / "judge.pt")])
    assert code == 0 and len(loads) == 1
    m = json.loads((tmp_path / "eval-counterparts" / "metrics.json").read_text())
    assert m["reconstruction"]["fvd"] >= 0 and "fvd" not in m["unavailable"]
    swap = m["cross_embodiment"]
    assert swap["counterpart"]["clips"] == 6 and 0 < swap["counterpart"]["agent_psnr"] < 100
    fvd = swap["transfer_fvd"]
    assert fvd["transfers"] == 6 and {e: r["transfers"] for e, r in fvd["per_embodiment"].items()} == {
        "human_hand": 2, "gripper_grey": 4}, fvd
    assert all(np.isfinite(r["fvd"]) and r["fvd"] >= 0 for r in fvd["per_embodiment"].values())
    assert fvd["fvd"] == pytest.approx((2 * fvd["per_embodiment"]["human_hand"]["fvd"]
                                        + 4 * fvd["per_embodiment"]["gripper_grey"]["fvd"]) / 6)
    assert swap["transfer_probe"]["transfers"] == 6 and "transfer_fvd" not in m["unavailable"]
    vace = swap["vace_baseline"]  # the backbone alone with the target image as reference, on the same swaps
    assert vace["clips"] == 6 and vace["counterpart"]["clips"] == 6 and 0 < vace["counterpart"]["agent_psnr"] < 100
    assert set(vace["counterpart"]["by_target"]) == {"human_hand", "gripper_grey"}
    assert 0 < vace["background"]["psnr"] < 100
    assert vace["counterpart"]["agent_psnr"] != swap["counterpart"]["agent_psnr"]
    assert "vace_baseline" not in m["unavailable"]
    # The judge: the same classifier reads the model's transfers and the baseline's, and the held-out renders (the 6
    # clips and their 12 counterparts).
    for judged in (swap["judge"], vace["judge"]):
        assert judged["transfers"] == 6 and 0 <= judged["target_share"] <= 1 and judged["held_out_renders"] == 18
        assert set(judged["target_share_by_target"]) == {"human_hand", "gripper_grey"}
    monkeypatch.undo()
    # Bad --i3d: a missing file and a file that is not TorchScript, refused before any sampling.
    (tmp_path / "not-i3d.pt").write_text("not a module")
    for bad in (tmp_path / "no-i3d.pt", tmp_path / "not-i3d.pt"):
        assert evaluate_main(["--export", str(export), "--shards", str(tiny_shards), "--out",
                              str(tmp_path / "eval-bad-i3d"), "--i3d", str(bad)]) == 2
    # --agent-words neutral: both renderings of a swap read the prompt without its agent words.
    code = evaluate_main(["--export", str(export), "--shards", str(tiny_shards),
                          "--out", str(tmp_path / "eval-neutral"),
                          "--steps", "1", "--max-clips", "8", "--swap-clips", "2", "--videos", "0", "--num-frames", "5",
                          "--height", "32", "--width", "32", "--agent-words", "neutral"])
    assert code == 0
    swap = json.loads((tmp_path / "eval-neutral" / "metrics.json").read_text())["cross_embodiment"]
    assert swap["clips"] == 2 and swap["agent_words"] == "neutral" and swap["swap_change_inside_mask"] > 0
    assert evaluate_main(["--export", str(export), "--shards", str(tiny_shards), "--out", str(tmp_path / "eval-bad"),
                          "--lpips-weights", str(tmp_path / "no-such-dir")]) == 2
    # Transfer from a target embodiment image, with background preservation against the source.
    import cv2

    robot = tmp_path / "robot.png"
    cv2.imwrite(str(robot), np.full((32, 32, 3), 200, np.uint8))
    code = evaluate_main(["--export", str(export), "--shards", str(tiny_shards), "--out", str(tmp_path / "eval-image"),
                          "--steps", "1", "--max-clips", "2", "--swap-clips", "2", "--videos", "1", "--num-frames", "5",
                          "--height", "32", "--width", "32", "--embodiment-image", str(robot), "--dilate", "1",
                          "--device", "cpu"])
    assert code == 0
    image = json.loads((tmp_path / "eval-image" / "metrics.json").read_text())["image_transfer"]
    assert image["clips"] == 2 and 0 < image["background_psnr"] < 100 and 0 < image["background_fraction"] < 1
    (tmp_path / "not.png").write_text("no image")
    assert evaluate_main(["--export", str(export), "--shards", str(tiny_shards), "--out", str(tmp_path / "eval-bad2"),
                          "--embodiment-image", str(tmp_path / "not.png")]) == 2
    # Again into the first folder, writing fewer videos: the earlier call's files go (none is left mixed in).
    code = evaluate_main(["--export", str(export), "--shards", str(tiny_shards), "--out", str(out), "--steps", "1",
                          "--max-clips", "2", "--videos", "0", "--num-frames", "5", "--height", "32", "--width", "32"])
    assert code == 0 and not list((out / "videos").glob("*.mp4"))
    # A folder holding someone else's files is refused, and they stay.
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "metrics.json").write_text("{}")
    assert evaluate_main(["--export", str(export), "--shards", str(tiny_shards), "--out", str(tmp_path / "mine")]) == 2
    assert (tmp_path / "mine" / "metrics.json").read_text() == "{}"


def test_background_preservation_counts_only_the_background():
    from evaluation.metrics import background_preservation, psnr, ssim

    g = torch.Generator().manual_seed(0)
    source = torch.rand(2, 3, 64, 64, 3, generator=g, dtype=torch.float64)
    mask = torch.zeros(2, 3, 64, 64, dtype=torch.bool)
    mask[..., 20:30, 20:30] = True
    edited = source.clone()
    edited[mask] = 0.0  # the agent redrawn, the scene untouched
    kept = background_preservation(edited, source, mask, dilate=2)
    assert kept["psnr"] >= 100 and kept["ssim"] == pytest.approx(1.0)
    assert kept["background_fraction"] == pytest.approx(1 - 14 * 14 / 64**2)
    assert psnr(edited, source) < 30 and ssim(edited, source) < 0.99  # the whole frame sees the edit
    noisy = (source + 0.05 * torch.randn(source.shape, generator=g, dtype=torch.float64)).clamp(0, 1)
    changed = background_preservation(noisy, source, mask, dilate=2)
    assert changed["psnr"] == pytest.approx(psnr(noisy, source), abs=0.2) and changed["ssim"] < 0.99


@pytest.mark.parametrize("args, words", [(["--steps", "0"], ["--steps", ">= 1"]),
                                         (["--max-clips", "-1"], ["--max-clips", ">= 1"]),
                                         (["--videos", "-2"], ["--videos", ">= 0"]),
                                         (["--fvd-min-clips", "1"], ["--fvd-min-clips", ">= 2"]),
                                         (["--num-frames", "6"], ["4k+1"])])
def test_bad_arguments_are_one_line_and_exit_2(args, words, tmp_path, capsys):
    from evaluation.evaluate import main as evaluate_main

    with pytest.raises(SystemExit) as exc:
        evaluate_main(["--export", "e", "--shards", "s", "--out", str(tmp_path / "out"), *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and all(w in err[0] for w in words), err
    assert not (tmp_path / "out").exists()


def test_sampling_is_seeded_and_decodes_to_video():
    from inference.sampler import sample_latents
    from model.frozen import build_frozen
    from model.conditioned import ConditionedVACE

    backbone, frozen = build_frozen(preset="tiny", pretrained=None, image_encoder=None, max_text_len=None, seed=0)
    model = ConditionedVACE(backbone, text_dim=32, image_dim=32).eval()
    g = torch.Generator().manual_seed(0)
    kw = dict(vace_context=torch.randn(1, 96, 2, 4, 4, generator=g),
              text_features=torch.randn(1, 16, 32, generator=g),
              z_task=torch.randn(1, 64, generator=g), z_emb=torch.randn(1, 64, generator=g), steps=3)
    a, b, c = (sample_latents(model, **kw, seed=1), sample_latents(model, **kw, seed=1),
               sample_latents(model, **kw, seed=2))
    assert a.shape == (1, 16, 2, 4, 4) and torch.equal(a, b) and not torch.equal(a, c)
    with pytest.raises(ValueError, match="negative_text_features"):
        sample_latents(model, **kw, guidance=3.0)
    guided = sample_latents(model, **kw, guidance=3.0, negative_text_features=torch.zeros(1, 16, 32))
    assert not torch.equal(guided, a)
    video = frozen.decode_video(a)
    assert video.dtype == torch.uint8 and video.shape == (1, 5, 32, 32, 3)


@pytest.mark.slow
def test_transfers_are_measured_against_counterparts_in_the_agent_region_and_over_the_frame(tmp_path):
    """`swap_transfers` on synthetic clips with counterparts, through the evaluation's stream cut, with stand-in
    renders: a perfect transfer (the counterpart itself) and one that changes nothing (the source)."""
    from types import SimpleNamespace

    from data.counterparts import counterparts_of, cut_like
    from data.synthetic.shards import write_dataset
    from evaluation.transfers import swap_transfers
    from evaluation.heldout import held_out_batches, labels

    shards = tmp_path / "shards"
    write_dataset(out=str(shards), num_clips=9, seed=0, frames=9, height=32, width=48, image_size=32,
                  counterparts=True)
    args = SimpleNamespace(shards=str(shards), swap_clips=9, videos=1, fps=15.0, dilate=1, agent_words="keep",
                           num_frames=5, height=32, width=32)
    records = []
    for batch in held_out_batches(str(shards), num_frames=5, height=32, width=32, fps=7.5):  # step 2, 48 -> 32 crop
        (task,), (embodiment,) = labels(batch)
        records.append(dict(key=batch["key"][0], task=task, embodiment=embodiment, batch=batch, z_emb=embodiment))
    assert len({r["embodiment"] for r in records}) == 3
    found, why = counterparts_of(str(shards), [r["key"] for r in records])
    assert why is None and set(found) == {r["key"] for r in records}
    from evaluation.metrics import background_preservation
    for r in records:  # cut as the stream cut the clip: away from either agent the counterpart is the clip
        for target in found[r["key"]].values():
            cut = cut_like(target, r["batch"]["meta"][0], num_frames=5, height=32, width=32)
            union = r["batch"]["mask"][0] | torch.from_numpy(cut["mask"])
            kept = background_preservation(torch.from_numpy(cut["video"]).float() / 255,
                                           r["batch"]["video"][0].float() / 255, union, dilate=1)
            assert kept["psnr"] > 30, r["key"]  # the two mp4 encodings differ by codec noise only

    def perfect(r, z_emb, neutral=False):  # the transfer to embodiment z_emb is exactly the counterpart
        if z_emb == r["embodiment"]:
            return r["batch"]["video"][0]
        return torch.from_numpy(cut_like(found[r["key"]][z_emb], r["batch"]["meta"][0], num_frames=5, height=32,
                                         width=32)["video"])

    def unchanged(r, z_emb, neutral=False):
        return r["batch"]["video"][0]

    own = [r["batch"]["video"][0] for r in records]
    unavailable = {}
    best, transfers = swap_transfers(args, records, perfect, own, unavailable, tmp_path / "a")
    c = best["counterpart"]
    assert c["clips"] == 9 and c["psnr"] > 99 and c["agent_psnr"] > 99 and c["ssim"] > 0.999
    assert sum(t["clips"] for t in c["by_target"].values()) == 9 and len(c["by_target"]) == 3
    assert all(t["agent_psnr"] > 99 for t in c["by_target"].values())
    assert "transfer_vs_counterpart" not in unavailable
    assert [t["index"] for t in transfers] == list(range(9)) and all(t["source"] != t["target"] for t in transfers)
    assert best["background"]["psnr"] is not None and 0 < best["background"]["fraction"] < 1
    unavailable = {}
    none = swap_transfers(args, records, unchanged, own, unavailable, tmp_path / "b")[0]["counterpart"]
    # A transfer that keeps the source agent is wrong only where the agents are: worse there than over the frame.
    assert none["agent_psnr"] < none["psnr"] < 99 and none["agent_ssim"] < none["ssim"]
    assert 0 < none["agent_fraction"] < 1
    # The references: the own rendering (here the source) and the unchanged source score what a no-op transfer does.
    for ref in ("own", "unchanged"):
        assert none["references"][ref]["agent_psnr"] == pytest.approx(none["agent_psnr"])
        assert c["references"][ref]["agent_psnr"] == pytest.approx(none["agent_psnr"])
    assert any(p.name.startswith("transfer-000") for p in (tmp_path / "b" / "videos").iterdir())
    # Counterparts that cannot be cut as their clip was (too short for the clip's frames): refused, naming the sample.
    from evaluation.transfers import cut_counterparts

    with pytest.raises(ValueError, match=f"{shards}: sample {records[0]['key']}: its counterparts cannot be cut"):
        cut_counterparts(str(shards), [records[0]["batch"]], num_frames=9, height=32, width=32)
    # The transfer probe names what it lacks before it encodes anything: too few clips, no agent pixels.
    from evaluation.transfers import transfer_probe

    args.probe_folds, args.seed = 4, 0
    assert transfer_probe(args, records[:5], own, transfers[:5], None, None, unavailable) is None
    assert "5 held-out clips with agent pixels in their mask (of 5), of 2 embodiment(s)" in \
        unavailable["transfer_probe"]
    blind = [dict(r, batch=dict(r["batch"], mask=torch.zeros_like(r["batch"]["mask"]))) for r in records]
    assert transfer_probe(args, blind, own, transfers, None, None, unavailable) is None
    assert unavailable["transfer_probe"].startswith("0 held-out clips with agent pixels in their mask (of 9)")


def test_transfer_fvd_per_target_embodiment_with_a_stand_in_i3d(tmp_path):
    """`transfer_fvd` with the stand-in I3D (StandInI3D): per target embodiment with --fvd-min-clips transfers and
    held-out clips or more, 0 for the held-out clips of the target against themselves, the transfer-weighted mean;
    the reason named when no embodiment has enough; a detector whose output is not [N, D] refused by name."""
    from types import SimpleNamespace

    from evaluation.evaluate import _load_i3d
    from evaluation.transfers import transfer_fvd

    i3d = _load_i3d(stand_in_i3d(tmp_path / "i3d.pt"), torch.device("cpu"))
    g = torch.Generator().manual_seed(0)
    videos = torch.randint(0, 256, (7, 5, 16, 16, 3), generator=g, dtype=torch.uint8)
    records = [dict(embodiment="a" if j < 4 else "b") for j in range(7)]
    real_features = i3d(videos)
    assert real_features.shape == (7, 15) and real_features.dtype == torch.float64
    noisy = (videos.float() + 40 * torch.randn(videos.shape, generator=g)).clamp(0, 255).to(torch.uint8)
    transfers = ([dict(index=4 + k, source="b", target="a", video=videos[k]) for k in range(4)]  # a's clips themselves
                 + [dict(index=k, source="a", target="b", video=noisy[4 + k]) for k in range(3)])
    unavailable = {}
    args = SimpleNamespace(fvd_min_clips=3)
    result = transfer_fvd(args, records, transfers, i3d, real_features, unavailable)
    rows = result["per_embodiment"]
    assert rows["a"]["fvd"] == pytest.approx(0, abs=1e-6) and rows["a"]["real_clips"] == 4
    assert np.isfinite(rows["b"]["fvd"]) and rows["b"]["fvd"] > 1e-3 and rows["b"]["transfers"] == 3
    assert result["fvd"] == pytest.approx(3 * rows["b"]["fvd"] / 7) and result["transfers"] == 7 and not unavailable
    # 4 clips of b are needed: b is left out, with its counts; 5: no embodiment, and the reason.
    result = transfer_fvd(SimpleNamespace(fvd_min_clips=4), records, transfers, i3d, real_features, unavailable)
    assert set(result["per_embodiment"]) == {"a"} and result["left_out"] == ["b: 3 transfers, 3 held-out clips"]
    assert transfer_fvd(SimpleNamespace(fvd_min_clips=5), records, transfers, i3d, real_features, unavailable) is None
    assert "--fvd-min-clips 5" in unavailable["transfer_fvd"] and "a: 4 transfers, 4 held-out clips" in \
        unavailable["transfer_fvd"]
    assert transfer_fvd(args, records, transfers, None, None, unavailable) is None
    assert "--i3d" in unavailable["transfer_fvd"]

    class Flat(torch.nn.Module):
        def forward(self, x: torch.Tensor, rescale: bool = False, resize: bool = True,
                    return_features: bool = True) -> torch.Tensor:
            return x.mean()

    torch.jit.script(Flat()).save(str(tmp_path / "flat.pt"))
    with pytest.raises(ValueError, match=r"--i3d .*flat.pt: expected features \[7, D\]"):
        _load_i3d(str(tmp_path / "flat.pt"), torch.device("cpu"))(videos)
    (tmp_path / "junk.pt").write_bytes(b"not a module")
    with pytest.raises(ValueError, match="--i3d .*junk.pt: not a TorchScript module"):
        _load_i3d(str(tmp_path / "junk.pt"), torch.device("cpu"))
    with pytest.raises(FileNotFoundError, match="--i3d .*missing.pt: no such file"):
        _load_i3d(str(tmp_path / "missing.pt"), torch.device("cpu"))


def test_linear_probe_classifies_derived_embeddings_with_a_probe_that_never_saw_their_sample():
    g = torch.Generator().manual_seed(0)
    labels = [i % 3 for i in range(24)]
    z = torch.randn(24, 6, generator=g) + 6 * torch.nn.functional.one_hot(torch.tensor(labels), 6).float()
    derived = z[:6] + 0.01 * torch.randn(6, 6, generator=g)
    flipped = z[[1, 2, 0]]  # rows that read as another sample's label
    result = linear_probe(z, labels, folds=4, seed=0,
                          apply_to=(torch.cat([derived, flipped]), [0, 1, 2, 3, 4, 5, 0, 1, 2]))
    assert result["accuracy"] == 1.0 and result["applied"] == labels[:6] + [1, 2, 0]
    one_split = linear_probe(z, labels, seed=0, apply_to=(derived, list(range(6))))["applied"]
    assert None in one_split  # samples in the training split: no probe tested them
    with pytest.raises(ValueError, match="apply_to"):
        linear_probe(z, labels, folds=4, apply_to=(derived, [0, 1, 2, 3, 4, 24]))


def test_stratified_folds_do_not_lean_against_the_origin_of_uninformative_derived_rows():
    """10 draws of 30 samples of 3 labels; derived rows that carry nothing (one vector, barely perturbed): a probe fit
    without their origin leans against the origin's label unless the folds are stratified."""
    rates = {False: [], True: []}
    for trial in range(10):
        g = torch.Generator().manual_seed(trial)
        labels = [i // 10 for i in range(30)]
        z = torch.randn(30, 16, generator=g) + torch.nn.functional.one_hot(torch.tensor(labels), 16).float()
        flat = torch.randn(1, 16, generator=g) + 0.05 * torch.randn(30, 16, generator=g)
        for stratified in rates:
            applied = linear_probe(z, labels, folds=4, seed=trial, apply_to=(flat, list(range(30))),
                                   stratified=stratified)["applied"]
            rates[stratified].append(sum(p != y for p, y in zip(applied, labels)) / 30)
    plain, stratified = (sum(rates[k]) / 10 for k in (False, True))
    assert plain > 0.69 and abs(stratified - 2 / 3) < 0.01, (plain, stratified)  # measured 0.707, 0.667


# ----------------------------------------------------------------------------- refusals leave nothing behind


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory):
    from checkpoints.export import write_export
    from core.config import ClubConfig, ModelConfig
    from model import build

    m = ModelConfig(preset="tiny")
    net, _ = build.build(m, torch.device("cpu"))
    return write_export(tmp_path_factory.mktemp("eval-export") / "export", model=net,
                        club=build.club_estimator(m, ClubConfig()), model_config=m, club_config=ClubConfig(),
                        training={})


def _evaluate(capsys, export, shards, out, *extra) -> tuple[int, list[str]]:
    from evaluation.evaluate import main as evaluate_main

    capsys.readouterr()
    code = evaluate_main(["--export", str(export), "--shards", str(shards), "--out", str(out), "--steps", "1",
                          "--max-clips", "2", "--swap-clips", "0", "--videos", "0", "--num-frames", "5", "--height",
                          "32", "--width", "32", *extra])
    return code, capsys.readouterr().err.strip().splitlines()


def test_a_refused_evaluation_leaves_nothing_and_a_running_one_says_what_it_does(tiny_export, tiny_shards, tmp_path,
                                                                               capsys, read_only_dir, monkeypatch):
    import shutil

    out = tmp_path / "eval"
    broken = tmp_path / "broken-export"
    shutil.copytree(tiny_export, broken)
    (broken / "model.safetensors").write_bytes((broken / "model.safetensors").read_bytes()[:64])
    code, err = _evaluate(capsys, broken, tiny_shards, out)
    assert code == 2 and err[-1].startswith(f"error: {broken / 'model.safetensors'}: truncated"), err
    assert not out.exists()
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "shard-000000.tar").write_text("a text file, renamed")
    code, err = _evaluate(capsys, tiny_export, damaged, out)
    assert code == 2 and err[-1].startswith("error: ") and "Traceback" not in "\n".join(err), err
    assert not out.exists()  # nothing claimed: no plots/, videos/ or marker
    code, err = _evaluate(capsys, tiny_export, tiny_shards, read_only_dir / "eval")
    assert code == 1 and err == [f"error: {read_only_dir}: {err[0].split(': ', 2)[2]}"], err
    assert list(read_only_dir.iterdir()) == []
    # A run that works says each stage as it starts (no two silent minutes).
    code, err = _evaluate(capsys, tiny_export, tiny_shards, out)
    stages = [line for line in err if line.startswith("evaluate: [")]
    assert code == 0 and len(stages) >= 5 and "loading the export" in stages[0] and "done" in stages[-1], err
    # Ctrl-C: one line and 130, no traceback.
    from evaluation import evaluate as command

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(command, "_reconstruction", interrupted)
    code, err = _evaluate(capsys, tiny_export, tiny_shards, tmp_path / "eval-stopped")
    assert code == 130 and err[-1].startswith("interrupted: the evaluation in --out is unfinished") and not any(
        "Traceback" in line for line in err), err


def test_a_bug_inside_an_evaluation_leaves_with_its_traceback_and_bad_input_is_one_line(tiny_export, tiny_shards,
                                                                                      tmp_path, capsys, monkeypatch):
    """A torch shape error inside an evaluation is a bug: it leaves with its traceback, not as one line and exit 2;
    bad input is still one line, exit 2, nothing written."""
    from evaluation import metrics

    psnr = metrics.psnr
    monkeypatch.setattr(metrics, "psnr", lambda fake, real: psnr(fake[:, :-1], real))  # a bug planted: a frame lost
    with pytest.raises(RuntimeError, match="must match the size"):
        _evaluate(capsys, tiny_export, tiny_shards, tmp_path / "eval")
    assert "error:" not in capsys.readouterr().err  # not said as bad input
    code, err = _evaluate(capsys, tiny_export, tmp_path / "no-shards", tmp_path / "eval-refused")
    assert code == 2 and len([line for line in err if not line.startswith("evaluate: [")]) == 1, err
    assert err[-1].startswith("error: ") and str(tmp_path / "no-shards") in err[-1], err
    assert not (tmp_path / "eval-refused").exists()
    code, err = _evaluate(capsys, tiny_export, tiny_shards, tmp_path / "eval-bad-size", "--fps", "7")
    assert code == 2 and err[-1].startswith("error: ") and "Traceback" not in "\n".join(err), err
