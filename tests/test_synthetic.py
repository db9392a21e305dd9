"""Synthetic benchmark: the CLI, reproducible tars, balanced labels, decodable samples, honest arrays."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import webdataset as wds

from core.outputs import MARKER
from data import provenance
from data.synthetic import __main__ as synthetic_cli, shards as synthetic_shards, world as synthetic
from data.rotation import rotation_6d_to_matrix
from data.schema import _encode_mp4, decode_counterparts, decode_sample

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIZE = dict(frames=5, height=32, width=32, image_size=32)
NUM_CLIPS = 12  # len(TASKS) * len(EMBODIMENTS): every pair exactly once
CLIPS_PER_SHARD = 5


def _cli(out, *, seed, num_clips=NUM_CLIPS, extra=()):
    args = [sys.executable, "-m", "data.synthetic", "--out", str(out), "--num-clips", str(num_clips),
            "--seed", str(seed), "--frames", str(SIZE["frames"]), "--height", str(SIZE["height"]),
            "--width", str(SIZE["width"]), "--image-size", str(SIZE["image_size"]),
            "--clips-per-shard", str(CLIPS_PER_SHARD), *extra]
    done = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """Three CLI runs: seed 0 twice (a, b) and seed 1 (c)."""
    root = tmp_path_factory.mktemp("synthetic")
    dirs = {name: root / name for name in ("a", "b", "c")}
    logs = {name: _cli(path, seed=1 if name == "c" else 0) for name, path in dirs.items()}
    return dirs, logs


def _samples(directory):
    manifest = json.loads((directory / "manifest.json").read_text())
    urls = [str(directory / shard) for shard in manifest["shards"]]
    return [decode_sample(raw) for raw in wds.DataPipeline(wds.SimpleShardList(urls), wds.tarfile_to_samples())]


@pytest.fixture(scope="module")
def samples(datasets):
    return _samples(datasets[0]["a"])


def test_cli_writes_shards_and_manifest(datasets):
    dirs, logs = datasets
    names = sorted(os.listdir(dirs["a"]))
    assert names == [MARKER, "manifest.json", "shard-000000.tar", "shard-000001.tar", "shard-000002.tar"]
    names.remove(MARKER)
    assert "wrote 12 clips in 3 shards" in logs["a"].stderr
    manifest = json.loads((dirs["a"] / "manifest.json").read_text())
    assert manifest["shards"] == names[1:]
    assert manifest["counts"]["clips"] == NUM_CLIPS and manifest["counts"]["shards"] == 3
    assert manifest["source"] == "synthetic"
    assert manifest["embodiments"] == [e.name for e in synthetic.EMBODIMENTS]
    assert [t["name"] for t in manifest["tasks"]] == [t.name for t in synthetic.TASKS]
    assert manifest["args"] == {"num_clips": NUM_CLIPS, "seed": 0, "fps": 15.0,
                                "clips_per_shard": CLIPS_PER_SHARD, "prompts": "named", **SIZE,
                                "embodiments": list(synthetic.EMBODIMENT_NAMES), "counterparts": False}
    np.testing.assert_allclose(manifest["intrinsics"], synthetic.intrinsics(height=32, width=32))


def test_same_seed_gives_byte_identical_tars(datasets):
    dirs, _ = datasets
    for name in sorted(os.listdir(dirs["a"])):
        if name != MARKER:  # it records when the call ran
            assert (dirs["a"] / name).read_bytes() == (dirs["b"] / name).read_bytes(), name


def test_different_seed_gives_different_tars(datasets):
    dirs, _ = datasets
    manifest = json.loads((dirs["c"] / "manifest.json").read_text())
    assert manifest["counts"]["clips"] == NUM_CLIPS
    for name in manifest["shards"]:
        assert (dirs["a"] / name).read_bytes() != (dirs["c"] / name).read_bytes(), name
    a, c = _samples(dirs["a"]), _samples(dirs["c"])
    assert [s["meta"]["task"] for s in a] == [s["meta"]["task"] for s in c]  # the assignment is not random
    assert all(not np.array_equal(x["motion"], y["motion"]) for x, y in zip(a, c))
    assert all(x["key"] != y["key"] for x, y in zip(a, c))  # the seed is in the episode name


def test_all_samples_decode(samples):
    assert len(samples) == NUM_CLIPS
    keys = [s["key"] for s in samples]
    assert len(set(keys)) == NUM_CLIPS
    for s in samples:
        f, h, w = SIZE["frames"], SIZE["height"], SIZE["width"]
        assert s["video"].shape == (f, h, w, 3) and s["mask"].shape == (f, h, w)
        assert s["motion"].shape == (f, 1, 10) and s["objects"].shape == (f, 1, 9)
        assert s["embodiment_image"].shape == (SIZE["image_size"], SIZE["image_size"], 3)
        meta = s["meta"]
        assert meta["source"] == "synthetic" and meta["fps"] == 15.0
        assert s["key"] == f"{meta['episode']}/{meta['clip_start']:06d}"
        assert meta["frame_indices"] == list(range(meta["clip_start"], meta["clip_start"] + f))
        assert 0 <= meta["clip_start"] <= synthetic.MAX_CLIP_START


def test_labels_cover_every_pair(datasets, samples):
    manifest = json.loads((datasets[0]["a"] / "manifest.json").read_text())
    counts = manifest["counts"]
    pairs = {f"{t.name}/{e.name}" for t in synthetic.TASKS for e in synthetic.EMBODIMENTS}
    assert counts["per_pair"] == {p: 1 for p in pairs}
    assert counts["per_task"] == {t.name: len(synthetic.EMBODIMENTS) for t in synthetic.TASKS}
    assert counts["per_embodiment"] == {e.name: len(synthetic.TASKS) for e in synthetic.EMBODIMENTS}
    assert {f"{s['meta']['task']}/{s['meta']['embodiment']}" for s in samples} == pairs
    prompts = {t.name: t.prompt for t in synthetic.TASKS}
    assert all(s["meta"]["prompt"] == prompts[s["meta"]["task"]] for s in samples)


def test_clip_assignment_is_balanced():
    n = len(synthetic.TASKS) * len(synthetic.EMBODIMENTS)
    for start in (0, n, 5 * n):
        pairs = {(t.name, e.name) for t, e in map(synthetic.clip_assignment, range(start, start + n))}
        assert len(pairs) == n


def test_samples_match_render_clip(samples):
    """What is stored is what was rendered: arrays exact (video within mp4 loss) for the same (seed, index)."""
    for s in samples[:4]:
        clip = synthetic.render_clip(index=s["meta"]["clip_index"], seed=0, fps=15.0, **SIZE)
        assert clip.key == s["key"] and clip.meta == {k: v for k, v in s["meta"].items() if k not in provenance.FIELDS}
        assert s["meta"]["provenance"] == [{"stage": "data.synthetic"}] and s["meta"]["mask_source"] == "synthetic"
        assert s["meta"]["mask_coverage"] == provenance.mask_coverage(clip.mask)
        np.testing.assert_array_equal(clip.motion, s["motion"])
        np.testing.assert_array_equal(clip.objects, s["objects"])
        np.testing.assert_array_equal(clip.embodiment_image, s["embodiment_image"])
        assert np.abs(clip.video.astype(int) - s["video"]).mean() < 8
        assert (clip.mask == s["mask"]).mean() > 0.98


def test_motion_and_objects_are_valid_poses(samples):
    for s in samples:
        for d6 in (s["motion"][..., 3:9], s["objects"][..., 3:9]):
            rot = d6.reshape(-1, 2, 3).astype(np.float64)
            np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(2), (len(rot), 2, 2)),
                                       atol=1e-5)  # two orthonormal rows: already a rotation's
            np.testing.assert_allclose(rotation_6d_to_matrix(d6.astype(np.float64))[..., :2, :],
                                       rot.reshape(*d6.shape[:-1], 2, 3), atol=1e-5)
        grip = s["motion"][..., 9]
        assert ((grip >= 0) & (grip <= 1)).all()
        assert (s["objects"][..., 1] < synthetic.TABLE_Y).all()  # the object centre is above the table top


def test_motion_carries_embodiment(samples):
    """Wrist roll about the camera axis: the hand tilts one way, the black gripper the other, grey ~ 0.

    R = rot_y(yaw) @ rot_z(tilt), so motion's 6-D r10 (index 3 + 3) is sin(tilt) in every frame.
    """
    tilt = {}
    for s in samples:
        tilt.setdefault(s["meta"]["embodiment"], []).append(np.degrees(np.arcsin(s["motion"][:, 0, 6])).mean())
    assert min(tilt["human_hand"]) > 10
    assert max(abs(t) for t in tilt["gripper_grey"]) < 4.5
    assert max(tilt["gripper_black"]) < -3.5
    # And grip: a hand never closes fully, a gripper does.
    grip = {}
    for s in samples:
        grip.setdefault(s["meta"]["embodiment"], []).append(s["motion"][:, 0, 9].max())
    assert max(grip["human_hand"]) <= 0.75 + 1e-6


def test_masks_cover_the_agent():
    for index in range(NUM_CLIPS):
        clip = synthetic.render_clip(index=index, seed=0, fps=15.0, **SIZE)
        assert clip.agent_pixels.any(axis=(1, 2)).all(), clip.key  # the agent is in every frame
        assert not (clip.agent_pixels & ~clip.mask).any(), clip.key  # mask is a dilation of it
        assert clip.mask.sum() > clip.agent_pixels.sum()
        assert clip.mask.mean() < 0.6  # ... but not the whole frame


def test_render_clip_is_deterministic_and_index_local():
    a = synthetic.render_clip(index=7, seed=3, fps=15.0, **SIZE)
    b = synthetic.render_clip(index=7, seed=3, fps=15.0, **SIZE)
    c = synthetic.render_clip(index=8, seed=3, fps=15.0, **SIZE)
    for name in ("video", "mask", "motion", "objects", "embodiment_image"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.meta == b.meta and a.key != c.key


def test_generic_prompts_name_no_task_and_change_nothing_else(tmp_path):
    """--prompts generic: task-free phrasings drawn per clip; every other value as with named prompts."""
    words = {w for t in synthetic.TASKS for w in t.prompt.split()} - {"the", "to", "in", "along", "an", "a"}
    prompts = set()
    for index in range(NUM_CLIPS):
        named = synthetic.render_clip(index=index, seed=0, fps=15.0, **SIZE)
        generic = synthetic.render_clip(index=index, seed=0, fps=15.0, prompts="generic", **SIZE)
        assert generic.meta["prompt"] in synthetic.GENERIC_PROMPTS
        assert not words & set(generic.meta["prompt"].split()), generic.meta["prompt"]
        assert {k: v for k, v in generic.meta.items() if k != "prompt"} == \
            {k: v for k, v in named.meta.items() if k != "prompt"}
        for name in ("video", "mask", "motion", "objects", "embodiment_image"):
            np.testing.assert_array_equal(getattr(named, name), getattr(generic, name))
        prompts.add(generic.meta["prompt"])
    assert len(prompts) > 1
    _cli(tmp_path / "g", seed=0, extra=["--prompts", "generic"])
    manifest = json.loads((tmp_path / "g" / "manifest.json").read_text())
    assert manifest["args"]["prompts"] == "generic" and manifest["prompts"] == list(synthetic.GENERIC_PROMPTS)
    assert all(s["meta"]["prompt"] in synthetic.GENERIC_PROMPTS for s in _samples(tmp_path / "g"))
    with pytest.raises(ValueError, match="prompts"):
        synthetic.render_clip(index=0, seed=0, fps=15.0, prompts="task", **SIZE)


def test_write_dataset_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="even"):
        synthetic_shards.write_dataset(out=str(tmp_path), num_clips=1, seed=0, frames=2, height=31, width=32)
    with pytest.raises(ValueError, match="positive"):
        synthetic_shards.write_dataset(out=str(tmp_path), num_clips=0, seed=0)
    with pytest.raises(ValueError, match="positive"):
        synthetic_shards.write_dataset(out=str(tmp_path), num_clips=1, seed=0, clips_per_shard=0)


def test_write_dataset_single_partial_shard(tmp_path):
    manifest = synthetic_shards.write_dataset(out=str(tmp_path), num_clips=2, seed=0, clips_per_shard=16, **SIZE)
    assert manifest["shards"] == ["shard-000000.tar"]
    assert json.loads((tmp_path / "manifest.json").read_text()) == manifest
    assert len(_samples(tmp_path)) == 2


def test_agent_prompts_name_the_agent_and_neutralise_to_the_generic_phrasing():
    """--prompts agent: the generic phrasing said of the clip's agent; neutral_prompt takes the agent out again."""
    from data.prompts import agent_words, neutral_prompt

    for index in range(NUM_CLIPS):
        generic = synthetic.render_clip(index=index, seed=0, fps=15.0, prompts="generic", **SIZE)
        agent = synthetic.render_clip(index=index, seed=0, fps=15.0, prompts="agent", **SIZE)
        name = synthetic.AGENT_NAMES[agent.meta["embodiment"]]
        assert agent.meta["prompt"].startswith(name + " "), agent.meta["prompt"]
        assert agent_words(agent.meta["prompt"]) == [name]
        assert agent_words(generic.meta["prompt"]) == []
        assert neutral_prompt(agent.meta["prompt"]).startswith("the agent ")
        np.testing.assert_array_equal(agent.video, generic.video)
        phrasing = synthetic.GENERIC_PROMPTS.index(generic.meta["prompt"])
        assert agent.meta["prompt"] == synthetic.AGENT_PROMPTS[phrasing].format(agent=name)


@pytest.mark.parametrize("prompt, neutral", [
    ("a human hand lifts the red box", "the agent lifts the red box"),
    ("The grey robot gripper pushes the block", "the agent pushes the block"),
    ("pick up the cup with the left hand", "pick up the cup with the agent"),
    ("the Franka arm places the can", "the agent places the can"),
    ("handle the item on the table", "handle the item on the table"),  # 'handle' is no hand
])
def test_neutral_prompt(prompt, neutral):
    from data.prompts import neutral_prompt

    assert neutral_prompt(prompt) == neutral


def test_a_rerun_replaces_its_own_output_and_a_foreign_folder_is_refused(tmp_path, capsys):
    """The issue's case: 8 clips, then 2 into the same folder: the folder then holds the 2, not both sets."""
    out = tmp_path / "data"
    synthetic_shards.write_dataset(out=str(out), num_clips=8, seed=0, clips_per_shard=1, **SIZE)
    capsys.readouterr()
    manifest = synthetic_shards.write_dataset(out=str(out), num_clips=2, seed=0, clips_per_shard=1, **SIZE)
    assert sorted(p.name for p in out.glob("*.tar")) == manifest["shards"] == ["shard-000000.tar", "shard-000001.tar"]
    assert f"data.synthetic: replacing 9 files it wrote earlier in {out} (it was " in capsys.readouterr().err
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "shard-000000.tar").write_bytes(b"someone else's")
    with pytest.raises(SystemExit) as exc:
        synthetic_cli.main(["--out", str(tmp_path / "mine"), "--num-clips", "2", "--seed", "0"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not empty and not written by data.synthetic (shard-000000.tar)" in err[0], err
    assert (tmp_path / "mine" / "shard-000000.tar").read_bytes() == b"someone else's"


@pytest.mark.parametrize("args, words", [
    (["--num-clips", "0"], ["--num-clips", "must be >= 1, got 0"]),
    (["--num-clips", "-3"], ["--num-clips", "must be >= 1, got -3"]),
    (["--num-clips", "2", "--clips-per-shard", "0"], ["--clips-per-shard", ">= 1"]),
    (["--num-clips", "2", "--frames", "-1"], ["--frames"]),
    (["--num-clips", "2", "--fps", "0"], ["--fps", "> 0"]),
    (["--num-clips", "2", "--height", "31"], ["even"]),
    (["--num-clips", "two"], ["--num-clips", "expected int"]),
    (["--num-clips", "2", "--counterparts", "--embodiments", "gripper_grey"],
     ["--counterparts needs at least two embodiments", "gives 1 (gripper_grey)"]),
    (["--num-clips", "2", "--embodiments", "gripper_grey,robot_arm"], ["--embodiments", "unknown", "robot_arm"]),
])
def test_bad_arguments_are_one_line_and_exit_2(args, words, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        synthetic_cli.main(["--out", str(tmp_path / "out"), "--seed", "0", *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: python -m data.synthetic: "), err
    assert all(w in err[0] for w in words), err
    assert not (tmp_path / "out").exists()


# --- counterparts --------------------------------------------------------------------------------


def test_a_counterpart_with_the_clips_own_look_is_the_clip():
    for index in (0, 5, 10):
        names = synthetic.EMBODIMENT_NAMES
        clip = synthetic.render_clip(index=index, seed=0, fps=15.0, counterparts=names, **SIZE)
        own = clip.meta["embodiment"]
        video, mask, agent = clip.counterparts[own]
        assert np.array_equal(video, clip.video) and np.array_equal(mask, clip.mask)
        assert _encode_mp4(video, fps=15.0) == _encode_mp4(clip.video, fps=15.0)  # byte-identical member
        # Drawing counterparts draws no randomness: the clip is the one rendered without them.
        plain = synthetic.render_clip(index=index, seed=0, fps=15.0, **SIZE)
        assert np.array_equal(plain.video, clip.video) and plain.meta == clip.meta
        assert np.array_equal(plain.embodiment_image, clip.embodiment_image)
        for name in names:
            if name == own:
                continue
            video, mask, agent = clip.counterparts[name]
            changed = (video != clip.video).any(-1)
            assert changed.any(), name  # another look is another picture ...
            assert not (changed & ~(agent | clip.agent_pixels)).any(), name  # ... only where either agent is drawn
            assert (agent != clip.agent_pixels).any(), name


def test_counterparts_are_stored_keyed_by_embodiment_and_training_still_reads_the_shards(tmp_path):
    out = tmp_path / "out"
    manifest = synthetic_shards.write_dataset(out=str(out), num_clips=3, seed=0, clips_per_shard=2, counterparts=True,
                                       embodiments=("human_hand", "gripper_grey"), **SIZE)
    assert manifest["counterparts"] is True and manifest["embodiments"] == ["human_hand", "gripper_grey"]
    urls = [str(out / s) for s in manifest["shards"]]
    raws = list(wds.DataPipeline(wds.SimpleShardList(urls), wds.tarfile_to_samples()))
    assert len(raws) == 3
    for raw in raws:
        sample, counterparts = decode_sample(raw), decode_counterparts(raw)
        own = sample["meta"]["embodiment"]
        other = {"human_hand": "gripper_grey", "gripper_grey": "human_hand"}[own]
        assert list(counterparts) == [other]
        clip = synthetic.render_clip(index=sample["meta"]["clip_index"], seed=0, fps=15.0, counterparts=(other,),
                                     embodiments=synthetic.embodiment_set(("human_hand", "gripper_grey")), **SIZE)
        assert np.array_equal(counterparts[other]["mask"], clip.counterparts[other][1])
        assert np.abs(counterparts[other]["video"].astype(int) - clip.counterparts[other][0]).mean() < 6
    # The training stream reads them as any other shards (the extra members are ignored).
    from data.onepass import iter_batches
    batches = list(iter_batches(urls, batch_size=3, seed=0))
    assert batches[0]["video"].shape[0] == 3
    with pytest.raises(ValueError, match="counterparts need at least two embodiments, got 1"):
        synthetic_shards.write_dataset(out=str(tmp_path / "o"), num_clips=1, seed=0, counterparts=True,
                                embodiments=("human_hand",), **SIZE)


def test_a_read_only_out_is_one_line_naming_it_and_exit_1(read_only_dir, capsys):
    """An --out that cannot be written is one line naming it, exit 1, and nothing written (not an OSError
    traceback)."""
    assert synthetic_cli.main(["--out", str(read_only_dir / "data"), "--num-clips", "2", "--seed", "0"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {read_only_dir}: "), err
    assert list(read_only_dir.iterdir()) == []
