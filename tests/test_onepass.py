"""One-pass reader (data.onepass), shard specs (data.shards), collation and labels (data.collate):
batch layout, (seed, epoch) determinism, drop_last, skipping bad data."""

import os
import shutil
import tarfile
import zlib

import numpy as np
import pytest
import torch
import webdataset as wds

from data import schema
from data.synthetic import shards as synthetic_shards, world as synthetic
from data.collate import collate, label_id
from data.onepass import ReaderStats, iter_batches
from data.shards import list_shards
from data.schema import decode_sample

NUM_CLIPS, PER_SHARD = 12, 4
FRAMES, HEIGHT, WIDTH, IMAGE = 5, 32, 48, 24


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """12 clips in 3 shards of 4 (clip i in shard i // 4, in index order)."""
    out = tmp_path_factory.mktemp("reader-data")
    synthetic_shards.write_dataset(out=str(out), num_clips=NUM_CLIPS, seed=0, frames=FRAMES, height=HEIGHT,
                            width=WIDTH, image_size=IMAGE, clips_per_shard=PER_SHARD)
    return out


@pytest.fixture(scope="module")
def shards(dataset):
    return [str(dataset / f"shard-{i:06d}.tar") for i in range(3)]


def _raw_samples(url):
    """Raw webdataset samples of one shard, as TarWriter.write takes them back."""
    pipeline = wds.DataPipeline(wds.SimpleShardList([url]), wds.tarfile_to_samples())
    return [{k: v for k, v in raw.items() if k == "__key__" or not k.startswith("__")} for raw in pipeline]


def _clip_indices(batches):
    return [m["clip_index"] for b in batches for m in b["meta"]]


def _keys(batches):
    return [k for b in batches for k in b["key"]]


def _assert_batches_equal(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for name, value in x.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, y[name]), name
            else:
                assert value == y[name], name


# --- list_shards -------------------------------------------------------------------------------


def test_list_shards_directory(dataset, shards):
    assert list_shards(str(dataset)) == shards  # sorted, *.tar only (manifest.json left out)
    assert list_shards(str(dataset) + os.sep) == shards


def test_list_shards_glob(dataset, shards):
    assert list_shards(str(dataset / "shard-*.tar")) == shards
    assert list_shards(str(dataset / "shard-00000[02].tar")) == [shards[0], shards[2]]


def test_list_shards_brace(dataset, shards):
    assert list_shards(str(dataset / "shard-{000000..000002}.tar")) == shards
    assert list_shards(str(dataset / "shard-{000002,000000}.tar")) == [shards[2], shards[0]]  # order kept
    assert list_shards(shards[1]) == [shards[1]]


def test_list_shards_missing(dataset, tmp_path):
    for spec in (str(dataset / "nope.tar"), str(tmp_path / "no-dir"), str(dataset / "shard-{000000..000003}.tar")):
        with pytest.raises(FileNotFoundError) as info:
            list_shards(spec)
        assert repr(spec) in str(info.value)
    with pytest.raises(FileNotFoundError, match="000003"):
        list_shards(str(dataset / "shard-{000000..000003}.tar"))  # names the shard that is missing
    for spec in (str(dataset / "*.nope"), str(tmp_path)):  # a glob with no match, a directory with no tar
        with pytest.raises(FileNotFoundError, match="no shards match") as info:
            list_shards(spec)
        assert repr(spec) in str(info.value)


def test_list_shards_passes_urls_through():
    assert list_shards("https://example.com/s-{0..2}.tar") == [f"https://example.com/s-{i}.tar" for i in range(3)]
    assert list_shards("s3://bucket/s-*.tar") == ["s3://bucket/s-*.tar"]
    assert list_shards("pipe:cat /nowhere/a.tar") == ["pipe:cat /nowhere/a.tar"]


# --- batches -----------------------------------------------------------------------------------


def test_batch_shapes_and_dtypes(dataset):
    stats = ReaderStats()
    batches = list(iter_batches(str(dataset), batch_size=4, seed=0, stats=stats))
    assert len(batches) == 3 and stats.batches == 3 and stats.samples == NUM_CLIPS and stats.num_skipped == 0
    for batch in batches:
        video, mask = batch["video"], batch["mask"]
        assert video.dtype == torch.uint8 and video.shape == (4, FRAMES, HEIGHT, WIDTH, 3)
        assert video.is_contiguous()
        assert mask.dtype == torch.bool and mask.shape == (4, FRAMES, HEIGHT, WIDTH)
        assert mask.sum() > 0
        assert batch["motion"].dtype == torch.float32 and batch["motion"].shape == (4, FRAMES, 1, 10)
        assert batch["objects"].dtype == torch.float32 and batch["objects"].shape == (4, FRAMES, 1, 9)
        image = batch["embodiment_image"]
        assert image.dtype == torch.uint8 and image.shape == (4, IMAGE, IMAGE, 3)
        for name, field in (("task_label", "task"), ("embodiment_label", "embodiment")):
            assert batch[name].dtype == torch.int64 and batch[name].shape == (4,)
            assert batch[name].tolist() == [label_id(m[field]) for m in batch["meta"]]
        assert batch["prompt"] == [m["prompt"] for m in batch["meta"]]
        assert len(batch["key"]) == 4 and len(batch["meta"]) == 4
    assert sorted(_clip_indices(batches)) == list(range(NUM_CLIPS))  # each sample once


def test_collate_values_match_decoded_samples(shards):
    samples = [decode_sample(raw) for raw in wds.DataPipeline(wds.SimpleShardList(shards[:1]),
                                                               wds.tarfile_to_samples())]
    batch = collate(samples)
    first = samples[0]
    assert torch.equal(batch["video"][0], torch.from_numpy(first["video"]))
    assert torch.equal(batch["mask"][0], torch.from_numpy(first["mask"]))
    assert torch.equal(batch["motion"][0], torch.from_numpy(first["motion"]))
    assert torch.equal(batch["embodiment_image"][0], torch.from_numpy(first["embodiment_image"]))
    assert batch["key"] == [s["key"] for s in samples]


def test_collate_rejects_empty_and_mixed_shapes(shards):
    with pytest.raises(ValueError, match="empty"):
        collate([])
    sample = decode_sample(next(iter(wds.DataPipeline(wds.SimpleShardList(shards[:1]), wds.tarfile_to_samples()))))
    other = {**sample, "key": "other", "motion": np.zeros((FRAMES, 2, 10), np.float32)}
    with pytest.raises(ValueError, match="motion shapes differ"):
        collate([sample, other])


def test_same_seed_and_epoch_give_identical_batches(dataset):
    a = list(iter_batches(str(dataset), batch_size=3, seed=7, epoch=2))
    b = list(iter_batches(str(dataset), batch_size=3, seed=7, epoch=2))
    _assert_batches_equal(a, b)


def test_different_epoch_or_seed_gives_different_order(dataset):
    order = {(seed, epoch): _keys(iter_batches(str(dataset), batch_size=1, seed=seed, epoch=epoch))
             for seed, epoch in ((0, 0), (0, 1), (0, 2), (1, 0))}
    for keys in order.values():
        assert sorted(keys) == sorted(order[0, 0])  # the same samples, once each
    assert len({tuple(keys) for keys in order.values()}) == len(order)
    unshuffled = _keys(iter_batches(str(dataset), batch_size=1, seed=0, shuffle=False))
    assert order[0, 0] != unshuffled


def test_shuffle_false_keeps_listed_order(dataset, shards):
    batches = list(iter_batches([shards[2], shards[0], shards[1]], batch_size=3, seed=0, shuffle=False))
    assert _clip_indices(batches) == [8, 9, 10, 11, 0, 1, 2, 3, 4, 5, 6, 7]
    again = list(iter_batches([shards[2], shards[0], shards[1]], batch_size=3, seed=99, epoch=5, shuffle=False))
    _assert_batches_equal(batches, again)  # seed and epoch do not matter without shuffling
    assert _clip_indices(iter_batches(str(dataset), batch_size=4, seed=0, shuffle=False)) == list(range(NUM_CLIPS))


def test_drop_last(dataset):
    stats = ReaderStats()
    kept = list(iter_batches(str(dataset), batch_size=5, seed=0, drop_last=True, stats=stats))
    assert [len(b["key"]) for b in kept] == [5, 5] and stats.batches == 2 and stats.samples == NUM_CLIPS
    stats = ReaderStats()
    full = list(iter_batches(str(dataset), batch_size=5, seed=0, drop_last=False, stats=stats))
    assert [len(b["key"]) for b in full] == [5, 5, 2] and stats.batches == 3
    assert full[2]["video"].shape[0] == 2
    assert _keys(full)[:10] == _keys(kept)  # drop_last only drops the tail
    assert list(iter_batches(str(dataset), batch_size=NUM_CLIPS + 1, seed=0)) == []
    assert len(list(iter_batches(str(dataset), batch_size=NUM_CLIPS, seed=0))) == 1
    with pytest.raises(ValueError, match="batch_size"):
        next(iter_batches(str(dataset), batch_size=0, seed=0))


# --- bad data ----------------------------------------------------------------------------------


def test_corrupt_sample_is_skipped_and_recorded(tmp_path, shards):
    good = _raw_samples(shards[0])
    bad_key = good[1]["__key__"]
    good[1] = {**good[1], schema.VIDEO: b"\x00\x00\x00\x18ftypmp42 this is not a video"}
    no_meta = {k: v for k, v in _raw_samples(shards[1])[0].items() if k != schema.META}
    path = str(tmp_path / "corrupt.tar")
    with wds.TarWriter(path) as writer:
        for raw in [*good, no_meta]:
            writer.write(raw)
    stats = ReaderStats()
    batches = list(iter_batches([path, shards[2]], batch_size=1, seed=0, shuffle=False, stats=stats))
    keys = _keys(batches)
    assert bad_key not in keys and no_meta["__key__"] not in keys
    assert len(keys) == 3 + PER_SHARD  # the rest of the tar and the next shard still come
    assert stats.samples == len(keys) and stats.num_skipped == 2
    (shard_a, key_a, why_a), (shard_b, key_b, why_b) = stats.skipped
    assert (shard_a, key_a) == (path, bad_key) and "video.mp4" in why_a and "undecodable" in why_a
    assert (shard_b, key_b) == (path, no_meta["__key__"]) and "meta.json" in why_b and "missing member" in why_b


def _truncate_inside_second_sample(src, dst):
    """Copy `src` cut in the middle of the second sample's second member; returns (first key, second key)."""
    with tarfile.open(src) as tar:
        members = tar.getmembers()
    keys = list(dict.fromkeys(m.name.split(".", 1)[0] for m in members))
    cut_member = [m for m in members if m.name.startswith(keys[1] + ".")][1]
    with open(src, "rb") as f:
        data = f.read()
    with open(dst, "wb") as f:
        f.write(data[: cut_member.offset_data + cut_member.size // 2])
    return keys[0], keys[1]


def test_truncated_tar_is_skipped_and_recorded(tmp_path, shards):
    directory = tmp_path / "shards"
    directory.mkdir()
    for i in (0, 2):
        shutil.copy(shards[i], directory)
    truncated = str(directory / os.path.basename(shards[1]))
    first_key, cut_key = _truncate_inside_second_sample(shards[1], truncated)
    stats = ReaderStats()
    batches = list(iter_batches(str(directory), batch_size=1, seed=0, shuffle=False, stats=stats))
    # Shard 0, the one whole sample of shard 1, then shard 2: the run goes on past the damage.
    assert _clip_indices(batches) == [0, 1, 2, 3, 4, 8, 9, 10, 11]
    assert first_key in _keys(batches) and cut_key not in _keys(batches)
    assert stats.samples == 9
    tar_errors = [s for s in stats.skipped if s[2].startswith("tar:")]
    assert tar_errors and all(shard == truncated for shard, _, _ in tar_errors)  # names the shard
    assert (truncated, cut_key) in [(shard, key) for shard, key, _ in stats.skipped]  # and the partial sample
    assert all(shard == truncated for shard, _, _ in stats.skipped)


def test_unreadable_shards_are_skipped_and_recorded(tmp_path, shards):
    garbage = tmp_path / "garbage.tar"
    garbage.write_bytes(b"this is not a tar file" * 40)
    missing = str(tmp_path / "missing.tar")  # a list bypasses list_shards' existence check
    stats = ReaderStats()
    batches = list(iter_batches([str(garbage), missing, shards[0]], batch_size=2, seed=0, shuffle=False,
                                stats=stats))
    assert _clip_indices(batches) == [0, 1, 2, 3]
    assert {shard for shard, _, _ in stats.skipped} == {str(garbage), missing}
    assert all(why.startswith("tar:") for _, _, why in stats.skipped)


# --- labels ------------------------------------------------------------------------------------


def test_label_id_is_stable_crc32():
    assert label_id("") == 0
    assert label_id("hello") == 0x3610A686 == 907060870
    assert label_id("The quick brown fox jumps over the lazy dog") == 0x414FA339
    assert label_id("lift") == 1937579532 and label_id("human_hand") == 1933243376
    assert label_id("grün") == zlib.crc32("grün".encode("utf-8"))
    ids = {label_id(name) for name in [t.name for t in synthetic.TASKS] + [e.name for e in synthetic.EMBODIMENTS]}
    assert len(ids) == len(synthetic.TASKS) + len(synthetic.EMBODIMENTS)
    assert all(0 <= i < 2**32 for i in ids)  # fits int64 without wrapping
