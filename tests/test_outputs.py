"""core.outputs: the one policy for output folders (claim, refuse, replace what was ours, resume)."""

import json

import pytest

from core.outputs import MARKER, OutputError, check, claim


def _lines():
    said = []
    return said, said.append


def test_new_and_empty_folders_are_claimed(tmp_path):
    c = claim(tmp_path / "new", writer="data.synthetic", identity="a")
    assert c.path.is_dir() and c.kept == []
    (tmp_path / "empty").mkdir()
    claim(tmp_path / "empty", writer="data.synthetic")
    assert json.loads((tmp_path / "empty" / MARKER).read_text())["state"] == "writing"


def test_a_folder_of_unknown_files_is_refused_and_kept(tmp_path):
    (tmp_path / "mine.txt").write_text("keep me")
    with pytest.raises(OutputError, match=r"not empty and not written by data.synthetic \(mine.txt\)"):
        claim(tmp_path, writer="data.synthetic")
    assert (tmp_path / "mine.txt").read_text() == "keep me" and not (tmp_path / MARKER).exists()


def test_another_writers_folder_is_refused(tmp_path):
    claim(tmp_path, writer="data.precompute").done()
    with pytest.raises(OutputError, match="holds the output of data.precompute, not data.synthetic"):
        claim(tmp_path, writer="data.synthetic")


def test_rewriting_replaces_exactly_what_was_written_and_says_so(tmp_path):
    c = claim(tmp_path, writer="data.synthetic", identity="x")
    for i in range(8):
        (tmp_path / f"shard-{i:06d}.tar").write_bytes(b"old")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "v.mp4").write_bytes(b"old")
    c.done()
    said, say = _lines()
    claim(tmp_path, writer="data.synthetic", identity="y", say=say)
    assert sorted(p.name for p in tmp_path.iterdir()) == [MARKER]
    assert said == [f"data.synthetic: replacing 9 files it wrote earlier in {tmp_path} (it was x, now y)"]


def test_files_added_by_someone_else_after_a_finished_call_are_refused(tmp_path):
    c = claim(tmp_path, writer="data.synthetic")
    (tmp_path / "a.tar").write_bytes(b"")
    c.done()
    (tmp_path / "b.tar").write_bytes(b"")
    with pytest.raises(OutputError, match=r"did not write \(b.tar\)"):
        claim(tmp_path, writer="data.synthetic")
    assert (tmp_path / "a.tar").exists() and (tmp_path / "b.tar").exists()


def test_an_unfinished_call_owns_everything_it_left(tmp_path):
    claim(tmp_path, writer="inference.translate", identity="e1")
    (tmp_path / "clip-1.tar").write_bytes(b"1")  # stopped before done()
    said, say = _lines()
    (tmp_path / "clip-2.tar.tmp").write_bytes(b"half")  # killed while writing clip 2 (core.atomic's temporary)
    c = claim(tmp_path, writer="inference.translate", identity="e1", resume=True, say=say)
    assert c.kept == ["clip-1.tar"] and (tmp_path / "clip-1.tar").exists()
    assert not (tmp_path / "clip-2.tar.tmp").exists()  # neither kept nor counted: the rerun writes clip 2 again
    assert said == [f"inference.translate: resuming in {tmp_path}: 1 files from the earlier call kept"]
    # another identity is not resumed: the old files go
    claim(tmp_path, writer="inference.translate", identity="e2", resume=True, say=say)
    assert not (tmp_path / "clip-1.tar").exists()


def test_a_file_in_place_of_the_folder_and_a_broken_marker_are_named(tmp_path):
    (tmp_path / "f").write_text("")
    with pytest.raises(OutputError, match="is a file, not a folder"):
        claim(tmp_path / "f", writer="w")
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / MARKER).write_text("{not json")
    with pytest.raises(OutputError, match="unreadable output marker"):
        claim(tmp_path / "d", writer="w")


def test_a_folder_that_cannot_be_written_is_an_os_error_naming_it_before_anything_is_written(read_only_dir):
    """A folder that cannot be written is the environment's failure (exit status 1 in the commands), found by the
    check before anything is written, not by a traceback midway."""
    import errno

    for folder in (read_only_dir, read_only_dir / "new" / "deeper"):
        with pytest.raises(OSError) as err:
            check(folder, writer="w")
        assert err.value.errno in (errno.EROFS, errno.EACCES) and err.value.filename == str(read_only_dir)
        with pytest.raises(OSError):
            claim(folder, writer="w")
    assert list(read_only_dir.iterdir()) == []
