"""python -m inference.translate: 2 processes equal 1 clip for clip, a killed run resumes to the same bytes, the
output is a training set, bad input is one line and exit 2 with nothing written."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from data import inspect as data_inspect
from data.schema import decode_sample, encode_precomputed
from data.shards import list_shards
from data.stream import ShardStream
from data.tarindex import index_shard, read_sample
from inference.translate import main as translate
from model import presets

from tests.helpers import translation_inputs
from tests.run_checks import free_port

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore", PYTHONPATH=str(ROOT))
STEPS = "3"


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return translation_inputs(tmp_path_factory.mktemp("translate"))


def _args(s, out, *extra) -> list[str]:
    return ["--export", str(s["export"]), "--shards", str(s["shards"]), "--embodiment-image", str(s["image"]),
            "--embodiment", "robot_x", "--out", str(out), "--steps", STEPS, "--batch-size", "2", "--no-progress",
            *extra]


def _cli(nproc: int, args: list[str]) -> list[str]:
    if nproc == 1:
        return [sys.executable, "-m", "inference.translate", *args]
    torchrun = str(Path(sys.executable).with_name("torchrun"))
    return [torchrun, "--nproc_per_node", str(nproc), "--master_port", str(free_port()), "-m", "inference.translate",
            *args]


def _run(nproc: int, args: list[str]) -> subprocess.CompletedProcess:
    result = subprocess.run(_cli(nproc, args), cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-4000:]
    return result


def _tars(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.glob("*.tar"))}


@pytest.fixture(scope="module")
def reference(setup):
    out = setup["root"] / "one"
    result = _run(1, _args(setup, out))
    assert "translated 8 of 8 clips, 0 failed" in result.stdout
    return out


@pytest.mark.multiprocess
@pytest.mark.slow
def test_two_processes_equal_one_clip_for_clip(setup, reference):
    out = setup["root"] / "two"
    _run(2, _args(setup, out))
    assert _tars(out) == _tars(reference) and len(_tars(out)) == 3
    assert (out / "manifest.json").read_bytes() == (reference / "manifest.json").read_bytes()
    report = json.loads((out / "report.json").read_text())
    assert report["world_size"] == 2 and report["done"] == 8 and report["failed"] == []


@pytest.mark.slow
def test_killed_midway_and_rerun_gives_every_clip_once_and_the_same_bytes(setup, reference):
    out = setup["root"] / "killed"
    proc = subprocess.Popen(_cli(1, _args(setup, out)), cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while len(list((out / "parts").rglob("*.tar"))) < 3 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    written = sorted(p.name for p in (out / "parts").rglob("*.tar"))
    assert 3 <= len(written) < 8 and not (out / "manifest.json").exists() and not list(out.glob("*.tar"))
    result = _run(1, _args(setup, out))
    assert f"{len(written) + 1} files from the earlier call kept" in result.stderr  # and the job's record, job.json
    report = json.loads((out / "report.json").read_text())
    assert report["generated_this_call"] <= 8 - len(written) + 1  # a half-written batch is run again whole
    assert _tars(out) == _tars(reference)
    keys = [e.key for url in list_shards(str(out)) for e in index_shard(url).samples]
    assert sorted(keys) == sorted(set(keys)) and len(keys) == 8
    assert not (out / "parts").exists()


@pytest.mark.slow
def test_output_passes_inspect_and_trains(setup, reference, capsys):
    # Every clip holds the one target image: training's verdict names it, and takes the set with it allowed.
    assert data_inspect.main([str(reference)]) == 2
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith(
        "NOT OK: the set: robot_x: one embodiment image for all 8 clips surveyed")
    assert data_inspect.main([str(reference), "--allow-departures", "one_embodiment_image"]) == 0
    assert "8 samples (8 good, 0 bad" in capsys.readouterr().out
    stream = ShardStream(str(reference), batch_size=2, seed=0, num_frames=5, height=32, width=32, fps=15.0)
    batch = next(iter(stream))
    assert batch["video"].shape == (2, 5, 32, 32, 3) and {m["embodiment"] for m in batch["meta"]} == {"robot_x"}
    # A translated sample: the generated video, the source's mask, motion, objects and meta, and its provenance.
    out_shard, src_shard = (index_shard(str(reference / "shard-000000.tar")),
                            index_shard(str(setup["shards"] / "shard-000000.tar")))
    ours, source = decode_sample(read_sample(out_shard, 1)), decode_sample(read_sample(src_shard, 1))
    assert ours["key"] == source["key"]
    assert np.array_equal(ours["mask"], source["mask"]) and np.array_equal(ours["motion"], source["motion"])
    assert np.array_equal(ours["objects"], source["objects"]) and ours["meta"]["prompt"] == source["meta"]["prompt"]
    t = ours["meta"]["translation"]
    manifest = json.loads((reference / "manifest.json").read_text())
    assert t["export"] == manifest["run"]["export"] and t["source_key"] == source["key"]
    assert t["source_embodiment"] == source["meta"]["embodiment"] and t["settings"]["steps"] == int(STEPS)
    assert not np.array_equal(ours["video"], source["video"])


def _refused(capsys, argv, *, names: str, out: Path, before: list[str] | None = None):
    capsys.readouterr()
    try:
        code = translate(argv)
    except SystemExit as exc:  # a usage error (core.cli.Parser)
        code = exc.code
    assert code == 2
    lines = capsys.readouterr().err.strip().splitlines()  # loading the backbone may draw transformers' progress bars
    errors = [line for line in lines if "error" in line]
    assert len(errors) == 1 and lines[-1] == errors[0], lines
    err = errors[0]
    assert err.startswith("error: ") and names in err, err
    now = sorted(p.name for p in out.iterdir()) if out.exists() else None
    assert now == before, f"{out} changed: {now}"
    return err


def test_bad_input_is_one_line_exit_2_and_nothing_written(setup, capsys, tmp_path):
    out = tmp_path / "out"
    # A missing export file.
    broken = tmp_path / "broken-export"
    shutil.copytree(setup["export"], broken)
    (broken / "model.safetensors").unlink()
    _refused(capsys, _args(setup, out)[:1] + [str(broken)] + _args(setup, out)[2:], names="--export", out=out)
    # An embodiment image that is not an image.
    (tmp_path / "robot.png").write_bytes(b"GIF89a not really")
    args = _args(setup, out)
    args[args.index("--embodiment-image") + 1] = str(tmp_path / "robot.png")
    _refused(capsys, args, names="robot.png: not an image", out=out)
    # Shards of precomputed features.
    pre = tmp_path / "pre"
    pre.mkdir()
    import webdataset as wds

    features = {n: torch.zeros(2) for n in ("latents", "vace_context", "text_features", "text_mask", "image_features",
                                           "motion", "objects")}
    with wds.TarWriter(str(pre / "shard-000000.tar")) as w:
        w.write(encode_precomputed(key="ep/0", features=features, meta={"clip": {}}))
    args = _args(setup, out)
    args[args.index("--shards") + 1] = str(pre)
    _refused(capsys, args, names="precomputed features", out=out)
    # An out folder with another run's results (other settings), and one with another command's files.
    done = tmp_path / "done"
    assert translate(_args(setup, done, "--steps", "1")) == 0
    before = sorted(p.name for p in done.iterdir())
    err = _refused(capsys, _args(setup, done, "--steps", "2", "--seed", "1"), names="another translation's results",
                   out=done, before=before)
    assert "made with other settings (--steps 1 (now 2), --seed 0 (now 1)); rerun with those to resume it" in err
    assert translate(_args(setup, done, "--steps", "1")) == 0  # the same run again: complete, nothing to do
    assert "complete already (8 of 8 clips)" in capsys.readouterr().err
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    _refused(capsys, _args(setup, other), names="not written by inference.translate", out=other, before=["notes.txt"])


def test_a_backbone_whose_hash_differs_is_refused(setup, capsys, tmp_path):
    wan, clip = presets.save_tiny_pretrained(tmp_path / "seed1", seed=1)  # same config, other weights
    out = tmp_path / "out"
    err = _refused(capsys, _args(setup, out, "--pretrained", str(wan), "--image-encoder", str(clip)),
                   names="the export was trained against sha256:", out=out)
    assert err.count("sha256:") == 2


# ----------------------------------------------------------------------------- failures that tell the truth


def _outcome(capsys, argv) -> tuple[int, list[str], str]:
    """(exit status, the error lines, stderr) of one in-process call."""
    capsys.readouterr()
    code = translate(argv)
    err = capsys.readouterr().err
    return code, [line for line in err.splitlines() if line.startswith("error: ")], err


def test_a_cut_the_model_cannot_take_and_a_damaged_export_are_refused_before_anything_is_written(setup, capsys,
                                                                                                 tmp_path):
    out = tmp_path / "out"
    _refused(capsys, _args(setup, out, "--num-frames", "5", "--height", "-64", "--width", "32"),
             names="argument --height: must be >= 1, got -64", out=out)
    _refused(capsys, _args(setup, out, "--num-frames", "5", "--height", "24", "--width", "32"),
             names="--num-frames, --height, --width: clip of 5 frames at 24x32", out=out)
    broken = tmp_path / "broken-export"
    shutil.copytree(setup["export"], broken)
    whole = (broken / "model.safetensors").read_bytes()
    (broken / "model.safetensors").write_bytes(whole[:-100])
    args = _args(setup, out)
    args[args.index("--export") + 1] = str(broken)
    _refused(capsys, args, names=f"{broken / 'model.safetensors'}: truncated", out=out)


def test_an_unreadable_shard_is_reported_and_not_a_success_unless_accepted(setup, capsys, tmp_path):
    shards = tmp_path / "human"
    shutil.copytree(setup["shards"], shards)
    (shards / "shard-000003.tar").write_text("a text file, renamed")
    out = tmp_path / "out"
    args = [*_args(setup, out, "--steps", "1"), "--shards", str(shards)]
    code, errors, err = _outcome(capsys, args)
    assert code == 2 and len(errors) == 1, err
    assert errors[0].startswith(f"error: translated 8 of 8 clips: 1 shard unreadable, 11% of the input, more than "
                                f"--max-failed-fraction 0 accepts (first: {shards / 'shard-000003.tar'}: ReadError")
    assert f"unreadable shard: {shards / 'shard-000003.tar'}" in err
    report = json.loads((out / "report.json").read_text())
    assert [d["shard"] for d in report["damaged_shards"]] == [str(shards / "shard-000003.tar")]
    assert report["done"] == 8 and len(_tars(out)) == 3 and (out / "manifest.json").is_file()
    code, errors, err = _outcome(capsys, args)  # the same call again: complete, and still not a success
    assert code == 2 and "complete already (8 of 8 clips, 1 shards unreadable)" in err
    assert errors[0].startswith("error: translated 8 of 8 clips: 1 shard unreadable")
    assert _outcome(capsys, [*args, "--max-failed-fraction", "0.2"])[0] == 0  # a share accepted: 1 of 9 is 11%


def test_a_job_whose_every_clip_failed_exits_2_and_the_corrected_command_replaces_it(setup, capsys, tmp_path):
    out = tmp_path / "out"
    too_long = _args(setup, out, "--steps", "1", "--num-frames", "9", "--height", "32", "--width", "32")
    code, errors, err = _outcome(capsys, too_long)  # 5-frame clips cannot give 9 frames: every clip is a bad sample
    assert code == 2 and len(errors) == 1, err
    assert errors[0].startswith("error: translated 0 of 8 clips: 8 clips failed (bad_sample), 100% of the input")
    assert json.loads((out / "manifest.json").read_text())["clips"] == 0 and not _tars(out)
    code, errors, err = _outcome(capsys, too_long)
    assert code == 2 and "complete already (0 of 8 clips, 8 failed)" in err
    code, errors, err = _outcome(capsys, _args(setup, out, "--steps", "1"))  # corrected: whole clips
    assert code == 0 and not errors and "inference.translate: replacing" in err, err
    assert json.loads((out / "manifest.json").read_text())["clips"] == 8


def test_failed_generations_exit_1_keep_the_finished_clips_and_a_rerun_generates_only_them(setup, capsys, tmp_path,
                                                                                             monkeypatch):
    from inference.pipeline import Pipeline

    out = tmp_path / "out"
    generate, calls = Pipeline.generate, []

    def out_of_memory_once(self, batch, **kw):
        calls.append(list(batch["key"]))
        if len(calls) == 2:
            raise RuntimeError("CUDA out of memory. Tried to allocate 2.00 GiB")
        return generate(self, batch, **kw)

    monkeypatch.setattr(Pipeline, "generate", out_of_memory_once)
    code, errors, err = _outcome(capsys, _args(setup, out, "--steps", "1"))
    assert code == 1 and len(errors) == 1, err
    assert errors[0].startswith("error: translated 6 of 8 clips: 2 clips failed (generation), 25% of the input")
    assert errors[0].endswith(f"rerun the same command to generate the failed clips again (the finished ones in "
                              f"{out / 'parts'} are kept); report: {out / 'report.json'}")
    assert json.loads((out / "report.json").read_text())["complete"] is False
    assert len(list((out / "parts").rglob("*.tar"))) == 6 and not (out / "manifest.json").exists() and not _tars(out)
    # A rerun with another setting is refused, naming it, and leaves the finished clips as they were.
    code, errors, err = _outcome(capsys, _args(setup, out, "--steps", "1", "--guidance-scale", "2"))
    assert code == 2 and errors == [err.strip().splitlines()[-1]]
    assert "made with other settings (--guidance-scale 5.0 (now 2.0)); rerun with those to resume it" in errors[0]
    assert len(list((out / "parts").rglob("*.tar"))) == 6
    monkeypatch.setattr(Pipeline, "generate", generate)
    code, errors, err = _outcome(capsys, _args(setup, out, "--steps", "1"))
    assert code == 0 and not errors, err
    report = json.loads((out / "report.json").read_text())
    assert report["generated_this_call"] == 2 and report["done"] == 8 and report["failed"] == []
    assert not (out / "parts").exists() and len(_tars(out)) == 3


def test_ctrl_c_and_a_read_only_out_are_one_line_each(setup, capsys, tmp_path, read_only_dir, monkeypatch):
    code, errors, err = _outcome(capsys, _args(setup, read_only_dir / "out"))
    assert code == 1 and errors == [err.strip().splitlines()[-1]], err
    assert errors[0].startswith(f"error: {read_only_dir}: ") and "Traceback" not in err
    assert list(read_only_dir.iterdir()) == []
    from inference import translate as command

    def interrupted(self, clips):
        raise KeyboardInterrupt

    monkeypatch.setattr(command.Translator, "run_batch", interrupted)
    code, errors, err = _outcome(capsys, _args(setup, tmp_path / "out"))
    assert code == 130 and not errors and "Traceback" not in err
    assert err.strip().splitlines()[-1] == \
        "interrupted: the clips finished so far are kept; rerun the same command to go on"
