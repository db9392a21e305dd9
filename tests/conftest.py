"""Shared fixtures: a small synthetic shard set written once per test session."""

from __future__ import annotations

import pytest

from data.synthetic.shards import write_dataset

# Small enough for a 2-core CI machine, large enough for batches with repeated task and embodiment labels.
TINY_DATA = dict(num_clips=12, seed=0, frames=5, height=32, width=32, image_size=32, clips_per_shard=6)


@pytest.fixture(scope="session")
def tiny_shards(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny-shards")
    write_dataset(out=str(out), **TINY_DATA)
    return out


@pytest.fixture(scope="session")
def counterpart_shards(tmp_path_factory):
    """The first 6 clips of the tiny set (4 of one embodiment, 2 of another), each with its counterparts
    (data.synthetic --counterparts: the same clip drawn with every other embodiment's look)."""
    out = tmp_path_factory.mktemp("counterpart-shards")
    write_dataset(out=str(out), **dict(TINY_DATA, num_clips=6), counterparts=True)
    return out


@pytest.fixture
def read_only_dir(tmp_path):
    """A folder this process cannot write into: a read-only tmpfs when running as root (root ignores modes) and
    mount works, else a folder of mode 0555; skipped when neither is possible."""
    import os
    import subprocess

    folder = tmp_path / "read-only"
    folder.mkdir()
    if os.geteuid() != 0:
        folder.chmod(0o555)
        yield folder
        folder.chmod(0o755)
        return
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(folder)],
                             capture_output=True).returncode == 0
    if not mounted:
        pytest.skip("root, and a read-only tmpfs cannot be mounted here")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=False)


@pytest.fixture
def full_disk(tmp_path):
    """A folder on a 600 KiB tmpfs (root only; skipped where it cannot be mounted): a real disk that fills up."""
    import os
    import subprocess

    folder = tmp_path / "small-disk"
    folder.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=600k", "tmpfs", str(folder)],
                                           capture_output=True).returncode != 0:
        pytest.skip("a small tmpfs cannot be mounted here")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=False)
