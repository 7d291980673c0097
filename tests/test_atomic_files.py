import pytest

from lerobot_egox.atomic_files import copy_atomically, write_text_atomically


def test_a_write_replaces_the_file_whole_and_leaves_nothing_beside_it(tmp_path):
    target = tmp_path / "results.json"
    target.write_text("old")
    write_text_atomically(target, "new")
    source = tmp_path / "video.mp4"
    source.write_bytes(b"\x00\x01")
    copy_atomically(source, tmp_path / "copy.mp4")
    assert target.read_text() == "new" and (tmp_path / "copy.mp4").read_bytes() == b"\x00\x01"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy.mp4", "results.json", "video.mp4"]


def test_a_failed_write_keeps_the_old_file_and_removes_its_partial_one(tmp_path):
    target = tmp_path / "plan.json"
    target.mkdir()  # the rename onto it fails
    with pytest.raises(OSError):
        write_text_atomically(target, "new")
    with pytest.raises(OSError):
        copy_atomically(tmp_path / "missing.mp4", tmp_path / "copy.mp4")
    assert [p.name for p in tmp_path.iterdir()] == ["plan.json"] and target.is_dir()
