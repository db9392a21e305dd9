"""Shard set writing (data.shards): rollover by count and bytes, atomic shards, fixed member mtime."""

import json
import tarfile

import pytest
import webdataset as wds

from data.shards import TAR_MTIME, ShardSetWriter, write_manifest, write_shard


def _samples(n, size=100):
    return [{"__key__": f"k{i:03d}", "a.bin": bytes([i]) * size, "b.txt": f"sample {i}".encode()} for i in range(n)]


def _members(path):
    with tarfile.open(path) as tar:
        return [(m.name, m.mtime) for m in tar.getmembers()]


def test_rollover_by_count_names_and_mtime(tmp_path):
    with ShardSetWriter(tmp_path, max_count=2) as shards:
        for sample in _samples(5):
            shards.write(sample)
    assert shards.names == ["shard-000000.tar", "shard-000001.tar", "shard-000002.tar"]
    assert sorted(p.name for p in tmp_path.iterdir()) == shards.names  # no temporary file left
    members = [_members(tmp_path / name) for name in shards.names]
    assert [len(m) for m in members] == [4, 4, 2]  # two members per sample
    assert {mtime for m in members for _, mtime in m} == {TAR_MTIME}


def test_rollover_by_bytes_matches_webdataset_shard_writer(tmp_path):
    samples = _samples(7)
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    theirs.mkdir()
    with ShardSetWriter(ours, max_bytes=250) as shards:
        for sample in samples:
            shards.write(sample)
    reference = []
    with wds.ShardWriter(str(theirs / "shard-%06d.tar"), maxcount=10**12, maxsize=250, verbose=0, mtime=TAR_MTIME,
                         post=reference.append) as writer:
        for sample in samples:
            writer.write(sample)
    assert shards.names == [p.rsplit("/", 1)[-1] for p in reference] and len(shards.names) == 3
    for name in shards.names:
        assert (ours / name).read_bytes() == (theirs / name).read_bytes()


def test_nothing_written_means_no_shard(tmp_path):
    with ShardSetWriter(tmp_path / "out", max_count=3) as shards:
        pass
    assert shards.names == [] and not (tmp_path / "out").exists()


def test_an_error_discards_only_the_shard_in_progress(tmp_path):
    with pytest.raises(RuntimeError):
        with ShardSetWriter(tmp_path, max_count=2) as shards:
            for sample in _samples(3):
                shards.write(sample)
            raise RuntimeError("stop")
    assert shards.names == ["shard-000000.tar"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shard-000000.tar"]


def test_write_shard_is_atomic(tmp_path):
    path = tmp_path / "one.tar"
    with pytest.raises(ValueError):
        with write_shard(path) as writer:
            writer.write(_samples(1)[0])
            assert not path.exists() and (tmp_path / "one.tar.tmp").exists()  # written under a temporary name
            raise ValueError("stop")
    assert list(tmp_path.iterdir()) == []
    with write_shard(path) as writer:
        writer.write(_samples(1)[0])
    assert [p.name for p in tmp_path.iterdir()] == ["one.tar"] and len(_members(path)) == 2


def test_write_manifest(tmp_path):
    write_manifest(tmp_path, {"shards": ["a.tar"], "counts": {"clips": 1}})
    text = (tmp_path / "manifest.json").read_text()
    assert json.loads(text) == {"counts": {"clips": 1}, "shards": ["a.tar"]}
    assert text.index('"counts"') < text.index('"shards"') and "\n  " in text  # sorted keys, indented
