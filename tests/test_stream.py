"""The training stream: exact resume (new process, 0 and 2 workers), rank splits over uneven shards,
resharding, bad data, clip sampling."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from data.synthetic import world as synthetic
from data.clips import cut_clip
from data.stream import DataError, ShardStream

from tests.helpers import encoded_clip, planted_samples, write_tar

ROOT = Path(__file__).resolve().parents[1]
CLIP = dict(num_frames=5, height=32, width=32, fps=15.0)




@pytest.fixture(scope="module")
def uneven(tmp_path_factory) -> list[str]:
    """Four shards of 7, 2, 12 and 5 clips (26 in all)."""
    root = tmp_path_factory.mktemp("uneven")
    shards, n = [], 0
    for j, size in enumerate((7, 2, 12, 5)):
        shards.append(write_tar(root / f"shard-{j:06d}.tar", [encoded_clip(n + i) for i in range(size)]))
        n += size
    return shards


def _stream(shards, **kw) -> ShardStream:
    args = dict(batch_size=2, seed=3, chunk_size=4, **CLIP)
    args.update(kw)
    return ShardStream(shards, **args)


def _take(stream: ShardStream, n: int) -> list[dict]:
    it = iter(stream)
    return [next(it) for _ in range(n)]


def _epoch_keys(stream: ShardStream) -> list[list[str]]:
    """The key lists of every batch of the stream's current epoch."""
    out, epoch = [], stream.epoch
    for batch in stream:
        if batch["epoch"] != epoch:
            break
        out.append(batch["key"])
        if stream.position.batches >= stream.session.num_batches:
            break
    return out


def _assert_batches_equal(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x["key"] == y["key"]
        for name in ("video", "mask", "motion", "objects", "embodiment_image", "task_label", "embodiment_label"):
            assert torch.equal(x[name], y[name]), name


RESUME_SCRIPT = """
import json, sys, torch
from data.stream import ShardStream
shards, state_path, out_path, workers, n = json.loads(sys.argv[1])
stream = ShardStream(shards, batch_size=2, seed=3, chunk_size=4, num_frames=5, height=32, width=32, fps=15.0,
                     num_workers=workers)
with open(state_path) as f:
    stream.load_state_dict(json.load(f))
it = iter(stream)
torch.save([next(it) for _ in range(n)], out_path)
"""


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_in_a_new_process_yields_the_same_batches(uneven, tmp_path, workers):
    k, n = 5, 9  # 13 batches per epoch: the resumed part crosses into epoch 1
    reference = _take(_stream(uneven, num_workers=workers), k + n)
    first = _stream(uneven, num_workers=workers)
    _assert_batches_equal(_take(first, k), reference[:k])
    state = tmp_path / "state.json"
    state.write_text(json.dumps(first.state_dict()))  # JSON-able, as a checkpoint stores it
    out = tmp_path / "resumed.pt"
    subprocess.run([sys.executable, "-c", RESUME_SCRIPT, json.dumps([uneven, str(state), str(out), workers, n])],
                   cwd=ROOT, check=True, timeout=120,
                   env=dict(os.environ, PYTHONPATH=os.pathsep.join(
                       filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))))
    resumed = torch.load(out, weights_only=False)
    _assert_batches_equal(resumed, reference[k:])
    assert {b["epoch"] for b in resumed} == {0, 1}


def test_order_does_not_depend_on_the_number_of_workers(uneven):
    a = [b["key"] for b in _take(_stream(uneven, num_workers=0), 8)]
    b = [b["key"] for b in _take(_stream(uneven, num_workers=2), 8)]
    assert a == b


@pytest.mark.parametrize("world_size", [2, 4])
def test_ranks_split_an_epoch_once_with_equal_step_counts(uneven, world_size):
    keys_per_rank = []
    for rank in range(world_size):
        stream = _stream(uneven, rank=rank, world_size=world_size, num_workers=2)
        keys_per_rank.append(_epoch_keys(stream))
    counts = {len(k) for k in keys_per_rank}
    assert len(counts) == 1, f"ranks yield different numbers of batches: {[len(k) for k in keys_per_rank]}"
    seen = [key for rank in keys_per_rank for batch in rank for key in batch]
    assert len(seen) == len(set(seen)), "a sample appeared twice in one epoch"
    total, unit = 26, world_size * 2
    assert len(seen) == total // unit * unit  # all but the documented remainder (< world_size * batch_size)
    assert total - len(seen) < unit


def test_epochs_differ_and_repeat_by_seed(uneven):
    stream = _stream(uneven)
    e0 = _epoch_keys(stream)
    e1 = _epoch_keys(stream)
    assert e0 != e1
    again = _stream(uneven)
    assert _epoch_keys(again) == e0
    assert _epoch_keys(_stream(uneven, seed=4)) != e0
    ordered = _epoch_keys(_stream(uneven, shuffle=False, chunk_size=100))
    flat = [k for b in ordered for k in b]
    assert flat == sorted(flat)  # listed shard order, stored sample order (keys were written in order)


@pytest.mark.parametrize("old, new", [(2, 1), (2, 3), (1, 2)])
def test_resume_on_another_number_of_ranks_repeats_nothing(uneven, old, new):
    k = 2
    streams = [_stream(uneven, rank=r, world_size=old) for r in range(old)]
    before = []
    for s in streams:
        it = iter(s)
        before += [key for _ in range(k) for key in next(it)["key"]]
    # What state_dict gathers over a process group: every rank's local_state (here each rank is a stream of its own).
    state = dict(streams[0].state_dict(), positions=[s.local_state() for s in streams])
    after = []
    steps = set()
    for r in range(new):
        s = _stream(uneven, rank=r, world_size=new)
        s.load_state_dict(state)
        assert s.epoch == 0
        keys = _epoch_keys(s)
        steps.add(len(keys))
        after += [key for b in keys for key in b]
    assert len(steps) == 1
    epoch = before + after
    assert len(epoch) == len(set(epoch)), "resharding repeated samples"
    # Dropped: the new split's remainder (< new * batch) plus the rest of each old rank's current chunk.
    old_remainder, chunk_rest, new_remainder = 26 % (old * 2), old * (4 - 1), new * 2 - 1
    assert 26 - len(epoch) <= old_remainder + chunk_rest + new_remainder


def test_state_from_another_shard_set_is_refused(uneven):
    state = _stream(uneven).state_dict()
    with pytest.raises(DataError, match="another shard set"):
        _stream(uneven[:3]).load_state_dict(state)
    with pytest.raises(DataError, match="seed"):
        _stream(uneven, seed=9).load_state_dict(state)


# ----------------------------------------------------------------------------- bad data


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    """Shards with one planted fault of each kind; returns (shards, number of bad samples planted)."""
    root = tmp_path_factory.mktemp("planted")
    good = [encoded_clip(i) for i in range(24)]
    faults = planted_samples()
    bad_video, missing, extra_ok = faults["bad_video"], faults["missing_member"], faults["extra_member"]
    wrong_shape, bad_npy, short = faults["wrong_shape"], faults["bad_npy"], faults["too_short"]
    write_tar(root / "shard-000000.tar", good[:8] + [bad_video, missing])
    write_tar(root / "shard-000001.tar", good[8:16] + [extra_ok, wrong_shape, bad_npy, short])
    # A truncated tar: its last samples are cut off mid-member.
    full = write_tar(root / "full.tar", good[16:24])
    data = Path(full).read_bytes()
    (root / "shard-000002.tar").write_bytes(data[: len(data) * 3 // 4])
    os.remove(full)
    # A shard that is not a tar at all.
    (root / "shard-000003.tar").write_bytes(b"this is not a tar file" * 100)
    return sorted(str(p) for p in root.glob("shard-*.tar")), 5  # bad samples; plus 2 damaged shards


def test_planted_bad_samples_are_skipped_and_counted(planted):
    shards, bad = planted
    stream = _stream(shards, max_bad_fraction=0.5)
    keys = [k for b in _epoch_keys(stream) for k in b]
    assert stream.stats.bad == bad, stream.stats.last_bad
    reasons = " ".join(why for _, _, why in stream.stats.last_bad)
    for word in ("video.mp4", "motion.npy", "objects.npy", "frames"):
        assert word in reasons
    # 28 samples were planned (the damaged shards' complete samples included), 5 are bad: the 23 good ones are
    # all read, and the rank reads on into its piece again for the 5 slots, so its step count is unchanged.
    assert len(keys) == 28 and len(set(keys)) == 23
    assert any(k.startswith("synthetic-s0-000102/") for k in keys)  # an extra member is not an error
    # The damaged shards are reported by the index, with the complete samples before the damage kept.
    assert stream.stats.bad_shards == 2
    assert sorted(Path(u).name for u in stream.index_errors) == ["shard-000002.tar", "shard-000003.tar"]
    assert 0 < stream.counts[2] < 8 and stream.counts[3] == 0


def test_ranks_keep_equal_step_counts_with_bad_data(planted):
    shards, _ = planted
    lengths = []
    for rank in range(2):
        lengths.append(len(_epoch_keys(_stream(shards, rank=rank, world_size=2, max_bad_fraction=0.5))))
    assert lengths[0] == lengths[1] > 0


def test_too_much_bad_data_stops_with_a_clear_message(planted):
    shards, _ = planted
    stream = _stream(shards, max_bad_fraction=0.01, min_samples_for_bad_check=5)
    with pytest.raises(DataError, match="max_bad_fraction"):
        _epoch_keys(stream)


# ----------------------------------------------------------------------------- clips


def test_clip_sampling_steps_frames_and_resizes():
    clip = synthetic.render_clip(index=0, seed=0, frames=11, height=32, width=48, fps=30.0, image_size=32)
    sample = dict(key=clip.key, url="u", video=clip.video, mask=clip.mask, motion=clip.motion, objects=clip.objects,
                  embodiment_image=clip.embodiment_image, meta=clip.meta)
    out = cut_clip(sample, num_frames=5, fps=15.0, height=16, width=16, rng=np.random.default_rng(0))
    step, start = out["meta"]["frame_step"], out["meta"]["clip_start"]
    assert step == 2 and 0 <= start <= 11 - 9
    assert out["video"].shape == (5, 16, 16, 3) and out["mask"].shape == (5, 16, 16)
    assert np.array_equal(out["motion"], clip.motion[start : start + 9 : 2])
    assert out["meta"]["frame_indices"] == clip.meta["frame_indices"][start : start + 9 : 2]
    assert out["mask"].dtype == bool


def test_pipe_shards_read_sequentially_give_the_same_batches(uneven):
    piped = [f"pipe:cat {p}" for p in uneven]
    local = _take(_stream(uneven), 6)
    stream = _stream(piped)
    assert stream.counts == [7, 2, 12, 5]  # counted by a sequential pass, as URLs cannot be indexed
    _assert_batches_equal(_take(stream, 6), local)


def test_training_on_planted_bad_data_runs_to_the_end(planted, tmp_path):
    from core.config import Config
    from core.config_io import load_config
    from train.trainer import train

    shards, bad = planted
    out = tmp_path / "run"
    cfg = load_config(Config, [
        "--config", str(ROOT / "configs" / "demo.yaml"), f"data.shards={Path(shards[0]).parent}",
        "data.num_frames=5", "data.height=32", "data.width=32", "data.batch_size=7", "data.chunk_size=8",
        "data.max_bad_fraction=0.5", "train.max_steps=4", "logging.every=1", f"train.output_dir={out}",
    ])
    train(cfg)  # 4 steps of 7 = all 28 planned samples: every bad one is met
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(records) == 4
    assert records[-1]["bad_samples"] == bad and records[-1]["bad_shards"] == 2


def test_a_coarse_mask_kind_gives_each_clip_the_box_its_agent_sweeps(tiny_shards):
    """data.mask=box (data/masks.py): the stream's masks are the union box of the tracked ones, the same in every
    frame and covering every tracked pixel; precomputed shards must have been cut with the same kind."""
    kw = dict(batch_size=2, seed=0, num_frames=5, height=32, width=32, shuffle=False)
    tracked = next(iter(ShardStream(str(tiny_shards), **kw)))["mask"]
    box = next(iter(ShardStream(str(tiny_shards), mask_kind="box", **kw)))["mask"]
    assert (box >= tracked).all() and (box == box[:, :1]).all() and box.sum() > tracked.sum()
