"""The README's Python example runs as written, on a tiny export and a synthetic shard set laid out as the demo
leaves them (runs/demo/export, runs/demo-heldout), and the reader of clips it starts from gives what `edit` takes."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from data.clips import read_clips
from data.tarindex import index_shard, read_sample
from tests.helpers import translation_inputs, write_tar

ROOT = Path(__file__).resolve().parents[1]


def readme_python() -> str:
    """The first indented code block under "## Using a trained model", dedented."""
    section = (ROOT / "README.md").read_text().split("## Using a trained model", 1)[1].splitlines()[1:]
    start = next(i for i, line in enumerate(section) if line.startswith("    "))
    block = []
    for line in section[start:]:
        if not line.startswith("    "):
            break
        block.append(line[4:])
    return "\n".join(block)


@pytest.fixture(scope="module")
def demo_layout(tmp_path_factory):
    root = tmp_path_factory.mktemp("readme")
    s = translation_inputs(root / "made", sampler=dict(steps=1, guidance_scale=1.0))
    (root / "runs" / "demo").mkdir(parents=True)
    shutil.move(str(s["export"]), root / "runs" / "demo" / "export")
    shutil.move(str(s["shards"]), root / "runs" / "demo-heldout")
    shutil.copy(s["image"], root / "franka_gripper.png")
    return root


def test_the_readme_python_example_runs_as_written(demo_layout, monkeypatch):
    code = readme_python()
    assert "inference.read_clips(" in code and "pipe.edit(**clip.inputs" in code
    monkeypatch.chdir(demo_layout)
    scope: dict = {}
    exec(compile(code, str(ROOT / "README.md"), "exec"), scope)  # noqa: S102 - the documented example itself
    frames, clip = scope["frames"], scope["clip"]
    assert frames.dtype == np.uint8 and frames.shape == clip.video.shape == (5, 32, 32, 3)
    assert clip.key.startswith("synthetic-s0-000001/") and clip.prompt == clip.meta["prompt"]


def test_the_reader_gives_edits_inputs_cut_as_translate_cuts_and_skips_a_bad_sample(demo_layout, tmp_path, capsys):
    heldout = str(demo_layout / "runs" / "demo-heldout")
    clips = list(read_clips(heldout))
    assert len(clips) == 8 and [c.key for c in clips] == sorted(c.key for c in clips)  # shard order
    first = clips[0]
    assert set(first.inputs) == {"video", "mask", "motion", "objects", "prompt"}
    assert first.mask.dtype == bool and first.motion.shape[0] == first.objects.shape[0] == first.video.shape[0] == 5
    cut = next(read_clips(heldout, num_frames=1, height=16, width=16, seed=3))
    assert cut.video.shape == (1, 16, 16, 3) and cut.meta["clip_start"] == next(
        read_clips(heldout, num_frames=1, height=16, width=16, seed=3)).meta["clip_start"]
    with pytest.raises(ValueError, match="num_frames, height and width together"):
        next(read_clips(heldout, num_frames=5))
    # A sample that does not decode is skipped, said on stderr.
    broken = tmp_path / "broken"
    broken.mkdir()
    shard = sorted(str(p) for p in Path(heldout).glob("*.tar"))[0]
    raw = {k: v for k, v in read_sample(index_shard(shard), 0).items() if k != "__url__"}
    write_tar(broken / "shard-000000.tar", [dict(raw, **{"video.mp4": b"not a video"}), dict(raw, __key__="ok/0")])
    got = list(read_clips(str(broken)))
    assert [c.key for c in got] == ["ok/0"] and "skipped: shard " in capsys.readouterr().err
    assert os.path.isdir(demo_layout / "runs" / "demo" / "export")
