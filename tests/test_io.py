"""matching/io.py's writers: an output is whole or absent, and files that belong together
change together."""
import pytest

from matching.io import atomic_write, atomic_write_together


def _write(text):
    return lambda tmp: open(tmp, "w").write(text)


def _interrupt(tmp):
    open(tmp, "w").write("half")
    raise KeyboardInterrupt


def test_a_write_that_fails_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "a.txt"
    atomic_write(target, _write("old"))
    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, _interrupt)
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_files_written_together_change_together_or_not_at_all(tmp_path):
    first, second = tmp_path / "video.mp4", tmp_path / "video_frames.csv"
    atomic_write_together([(first, _write("v1")), (second, _write("t1"))])
    assert (first.read_text(), second.read_text()) == ("v1", "t1")
    # the second write fails after the first has finished: neither file moves to v2
    with pytest.raises(KeyboardInterrupt):
        atomic_write_together([(first, _write("v2")), (second, _interrupt)])
    assert (first.read_text(), second.read_text()) == ("v1", "t1")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["video.mp4", "video_frames.csv"]
    atomic_write_together([(first, _write("v3")), (second, _write("t3"))])
    assert (first.read_text(), second.read_text()) == ("v3", "t3")
    with pytest.raises(OSError, match="a parent of it is a file"):
        atomic_write_together([(tmp_path / "new.txt", _write("x")),
                               (first / "inside.txt", _write("y"))])
    assert not (tmp_path / "new.txt").exists()
