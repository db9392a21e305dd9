"""core.atomic: what is renamed into place is complete, and readable as the umask says (weights included)."""

import os
import stat

import pytest
import torch
from safetensors.torch import save_file

from core import atomic


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.mark.parametrize("mask", [0o022, 0o027, 0o077])
def test_a_folder_written_by_safetensors_gets_the_umask_modes(tmp_path, mask):
    old = os.umask(mask)
    try:
        assert atomic.umask() == mask
        with atomic.atomic_dir(tmp_path / "export") as tmp:
            save_file({"w": torch.zeros(2)}, tmp / "model.safetensors")  # safetensors itself writes 0600
            (tmp / "sub").mkdir(mode=0o700)
            (tmp / "sub" / "config.json").write_text("{}")
        assert _mode(tmp_path / "export" / "model.safetensors") == 0o666 & ~mask
        assert _mode(tmp_path / "export" / "sub" / "config.json") == 0o666 & ~mask
        assert _mode(tmp_path / "export" / "sub") == 0o777 & ~mask
        assert _mode(tmp_path / "export") == 0o777 & ~mask
        with atomic.atomic_file(tmp_path / "weights.safetensors") as tmp:
            save_file({"w": torch.zeros(2)}, tmp)
        assert _mode(tmp_path / "weights.safetensors") == 0o666 & ~mask
    finally:
        os.umask(old)


def test_a_files_checksum_is_its_bytes_sha256_read_in_blocks(tmp_path):
    import hashlib

    data = os.urandom((1 << 24) + 5)  # more than one block
    (tmp_path / "a").write_bytes(data)
    (tmp_path / "b").write_bytes(b"tail")
    assert atomic.sha256_of(tmp_path / "a") == "sha256:" + hashlib.sha256(data).hexdigest()
    both = atomic.stream_into(atomic.stream_into(hashlib.sha256(), tmp_path / "a"), tmp_path / "b")
    assert both.hexdigest() == hashlib.sha256(data + b"tail").hexdigest()
