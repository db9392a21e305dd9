"""One fitness rule for every command that reads clips (data/fitness.py; docs/data.md, "What each command
refuses"): the same finding refused or warned as the table says, with the same override, before anything is written
or loaded; empty masks counted; the clip size an export was trained at, and what another one costs."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import numpy as np
import pytest

from data import fitness
from data.synthetic import world as synthetic
from data.inspect import main as inspect_main
from data.provenance import stamp
from data.schema import encode_image, encode_sample
from evaluation.evaluate import main as evaluate_main
from inference.lerobot import main as lerobot_main
from inference.translate import main as translate_main
from tests.helpers import translation_inputs, write_tar
from train.main import main as train_main

ROOT = Path(__file__).resolve().parents[1]
TRAINED = dict(num_frames=5, height=32, width=32, fps=15.0)
TRAIN = ["--config", str(ROOT / "configs" / "demo.yaml"), "data.num_frames=5", "data.height=32", "data.width=32",
         "data.batch_size=2", "train.device=cpu", "eval.every_steps=0", "--dry-run"]


def write_set(folder: Path, *, clips: int = 4, mask: int | None = None, objects: bool = True,
              translated: bool = False, frames: int = 5, embodiments=("human_hand", "gripper_grey")) -> Path:
    """Synthetic clips with their masks replaced (0: empty, 1: all ones; None: as rendered), without objects, or
    stamped as inference.translate's output: the sets each check finds."""
    folder.mkdir(parents=True)
    samples = []
    for i in range(clips):
        c = synthetic.render_clip(index=i, seed=0, frames=frames, height=32, width=32, fps=15.0, image_size=32,
                                  embodiments=synthetic.embodiment_set(embodiments))
        m = c.mask if mask is None else np.full(c.mask.shape, bool(mask))
        o = c.objects if objects else np.zeros((frames, 0, 9), np.float32)
        meta = stamp(c.meta, "data.synthetic", mask_source="synthetic", mask=m,
                     objects_source="synthetic" if objects else "none", image_png=encode_image(c.embodiment_image))
        if translated:
            meta = stamp(meta, "inference.translate", image_png=encode_image(c.embodiment_image))
        samples.append(encode_sample(key=c.key, video=c.video, mask=m, motion=c.motion, objects=o,
                                     embodiment_image=c.embodiment_image, meta=meta))
    write_tar(folder / "shard-000000.tar", samples)
    return folder


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("fitness")
    s = translation_inputs(root, clip=TRAINED, sampler=dict(steps=1, guidance_scale=1.0))
    s["empty"] = write_set(root / "empty", mask=0)
    s["ingest"] = write_set(root / "ingest", clips=2, mask=1, objects=False)  # what PH2D's ingest writes
    s["long"] = write_set(root / "long", clips=2, frames=9)
    return s


def _err(capsys) -> list[str]:
    return capsys.readouterr().err.strip().splitlines()


def test_the_table_in_docs_is_the_one_in_code():
    text = (ROOT / "docs" / "data.md").read_text()
    section = text.split("## What each command refuses", 1)[1].split("\n## ", 1)[0]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in section.splitlines()
            if line.startswith("| `")]
    header = [c.strip() for c in next(line for line in section.splitlines() if line.startswith("| check")).strip(
        "|").split("|")]
    columns = {"inspect": "data.inspect", "train": "training", "translate": "translate", "evaluate": "evaluate",
               "lerobot": "lerobot"}
    assert [r[0].strip("`") for r in rows] == list(fitness.CHECKS)
    for row in rows:
        check = fitness.CHECKS[row[0].strip("`")]
        for command, title in columns.items():
            cell = row[header.index(title)]
            want = check.verdicts.get(command, "-")
            assert cell.split(" ")[0] == want, (row[0], command, cell)
            assert ("translated" in cell) == (command in check.translated_only and command in check.verdicts)


def test_empty_masks_are_counted_and_refused_by_inspect_and_training_unless_named(inputs, tmp_path, capsys):
    empty = inputs["empty"]
    assert inspect_main([str(empty), "--json", str(tmp_path / "r.json")]) == 2
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1].startswith("NOT OK: the set: 4 of 4 clips surveyed have an empty agent mask "
                              "(coverage < 0.1%): there is no agent to redraw")
    assert "--allow-departures empty_mask" in out[-1]
    report = json.loads((tmp_path / "r.json").read_text())
    assert sum(e["empty_masks"] for e in report["provenance"]["per_embodiment"].values()) == 4
    assert report["ok"] is False and report["provenance"]["departures"].keys() == {"empty_mask"}
    assert inspect_main([str(empty), "--allow-departures", "empty_mask"]) == 0
    assert inspect_main([str(empty), "--allow-departures", "clip_size"]) == 2  # not a check inspect makes
    assert _err(capsys)[-1].startswith("error: --allow-departures: 'clip_size' is not a check this command makes")

    run = [*TRAIN, f"data.shards={empty}", f"train.output_dir={tmp_path / 'run'}"]
    with pytest.raises(SystemExit) as exc:
        train_main(run)
    (line,) = _err(capsys)
    assert exc.value.code == 2 and line.startswith(f"error: data.shards: {empty}: 4 of 4 clips surveyed have an "
                                                   "empty agent mask")
    assert line.endswith("or set data.allow_departures=[empty_mask] to train on it anyway")
    assert not (tmp_path / "run").exists()
    train_main([*run, "data.allow_departures=[empty_mask]"])  # the dry run goes on, saying so
    (warning,) = [x for x in _err(capsys) if x.startswith("warning:")]
    assert warning.startswith(f"warning: data.shards: {empty}: empty_mask: 4 of 4")
    assert warning.endswith("(allowed by data.allow_departures=[empty_mask])")


def _translate(s, shards, out, *extra) -> list[str]:
    return ["--export", str(s["export"]), "--shards", str(shards), "--embodiment-image", str(s["image"]),
            "--embodiment", "robot_x", "--out", str(out), "--no-progress", *extra]


def test_translate_refuses_what_training_refuses_before_the_model_loads(inputs, tmp_path, capsys):
    out = tmp_path / "out"
    t0 = time.perf_counter()
    assert translate_main(_translate(inputs, inputs["ingest"], out)) == 2
    (line,) = _err(capsys)
    assert time.perf_counter() - t0 < 10 and not out.exists()
    assert line.startswith(f"error: --shards {inputs['ingest']}: 2 of 2 clips surveyed have an all-ones agent mask: "
                           "the VACE context is all grey")
    assert "python -m data.prepare" in line and line.endswith("or pass --allow-departures all_ones_mask to use it "
                                                              "anyway")
    # Named, it goes on: the refusal and the set's other finding (no objects: a warning for translate) are said.
    assert translate_main(_translate(inputs, inputs["ingest"], out, "--allow-departures", "all_ones_mask")) == 0
    err = capsys.readouterr().err
    assert "warning: --shards" in err and "all_ones_mask: 2 of 2" in err and "no_objects: 2 of 2" in err
    assert len(list(out.glob("*.tar"))) == 1
    assert translate_main(_translate(inputs, inputs["empty"], tmp_path / "o2")) == 2
    assert "empty agent mask" in _err(capsys)[0] and not (tmp_path / "o2").exists()


def test_the_export_records_its_clip_and_another_size_is_warned_with_its_cost_or_refused(inputs, tmp_path, capsys):
    assert json.loads((inputs["export"] / "config.json").read_text())["trained_clip"] == TRAINED
    # 6x the trained tokens (9 frames at 64x64): refused before the model loads, naming the cost and the override.
    out = tmp_path / "big"
    assert translate_main(_translate(inputs, inputs["long"], out, "--num-frames", "9", "--height", "64",
                                     "--width", "64")) == 2
    (line,) = _err(capsys)
    assert line.startswith(f"error: --shards {inputs['long']}: clips of 9 frames at 64x64 (48 tokens), the export "
                           "was trained at 5 frames at 32x32 (8 tokens): 6x the tokens, so at least 6x the time a "
                           "clip takes at the trained size (attention grows with their square); more than 4x the "
                           "trained tokens is refused")
    assert line.endswith("or pass --allow-departures clip_size to use it anyway") and not out.exists()
    # Whole clips of 9 frames (1.5x the tokens): a warning with the cost, then the translation.
    out = tmp_path / "long"
    assert translate_main(_translate(inputs, inputs["long"], out)) == 0
    warning = [x for x in _err(capsys) if x.startswith("warning:")]
    assert len(warning) == 1 and ("clip_size: clips of 9 frames at 32x32 (12 tokens), the export was trained at 5 "
                                  "frames at 32x32 (8 tokens): 1.5x the tokens, so at least 1.5x the time") in \
        warning[0]
    assert len(list(out.glob("*.tar"))) == 1


def test_evaluate_takes_the_trained_clip_by_default_and_refuses_before_loading(inputs, tmp_path, capsys):
    base = ["--export", str(inputs["export"]), "--steps", "1", "--max-clips", "2", "--swap-clips", "0",
            "--videos", "0"]
    out = tmp_path / "eval"
    assert evaluate_main([*base, "--shards", str(inputs["empty"]), "--out", str(out)]) == 2
    (line,) = _err(capsys)
    assert line.startswith(f"error: --shards {inputs['empty']}: 4 of 4 clips surveyed have an empty agent mask")
    assert not out.exists()
    assert evaluate_main([*base, "--shards", str(inputs["shards"]), "--out", str(out), "--num-frames", "9",
                          "--height", "64", "--width", "64"]) == 2
    assert "more than 4x the trained tokens is refused" in _err(capsys)[0] and not out.exists()
    assert evaluate_main([*base, "--shards", str(inputs["shards"]), "--out", str(out)]) == 0
    assert "clip_size" not in capsys.readouterr().err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["clips"] == 2


def test_lerobot_refuses_translated_clips_without_an_agent_and_takes_real_robot_clips(inputs, tmp_path, capsys):
    translated = write_set(tmp_path / "translated", clips=2, mask=0, translated=True, embodiments=("gripper_grey",))
    out = tmp_path / "robot"
    assert lerobot_main(["--shards", str(translated), "--out", str(out), "--no-progress"]) == 2
    (line,) = _err(capsys)
    assert line.startswith(f"error: --shards {translated}: 2 of 2 clips surveyed have an empty agent mask")
    assert line.endswith("or pass --allow-departures empty_mask to use it anyway") and not out.exists()
    # Clips not translated (a robot's own episodes, PH2D's all-ones masks): their video is not an edit.
    robot = write_set(tmp_path / "robot-episodes", clips=2, mask=1, objects=False, embodiments=("gripper_grey",))
    assert lerobot_main(["--shards", str(robot), "--out", str(out), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "all_ones_mask" not in err and "warning: --shards" in err and "no_objects: 2 of 2" in err
    assert json.loads((out / "meta" / "info.json").read_text())["total_episodes"] == 2


def test_the_verdicts_of_one_finding_follow_the_table():
    findings = {"no_objects": fitness.Finding("3 of 3 clips surveyed have no object trajectory")}
    for command in fitness.COMMANDS:
        v = fitness.judge(findings, command)
        assert bool(v.refused) == (command in ("inspect", "train")) and bool(v.warned) == (not v.refused)
    severe = fitness.clip_size(dict(num_frames=17, height=64, width=64), 81, 240, 320)  # the 111 s a clip
    assert severe["clip_size"].severe and "79x the tokens" in severe["clip_size"].text
    assert fitness.judge(severe, "translate").refused and fitness.judge(severe, "translate", ["clip_size"]).warned
    assert fitness.clip_size(TRAINED, 5, 32, 32) == {} and fitness.clip_size(None, 81, 240, 320) == {}
    assert re.search(r"0\.\d+x the tokens of the trained size", fitness.clip_size(TRAINED, 1, 16, 16)["clip_size"].text)
