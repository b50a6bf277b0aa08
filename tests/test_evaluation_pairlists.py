"""Pair-list format, reproducible generation, and evaluation pairs."""
import cv2
import numpy as np
import pytest
from skimage import data

from datasets.errors import DatasetError
from datasets.homographies import resize_scale, scale_homography
from evaluation.pairlists import (PairEntry, generate_pair_list, load_eval_pair, read_pair_list,
                                  write_pair_list)


@pytest.fixture()
def image_dir(tmp_path):
    folder = tmp_path / "images"
    folder.mkdir()
    photo = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)
    for k, name in enumerate(["d.png", "b.png", "c.jpg", "a.png", "e.png"]):   # not in sorted order
        size = (160 + 16 * k, 120 + 8 * k)
        assert cv2.imwrite(str(folder / name), cv2.resize(photo, size))
    return folder


def test_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    entries = [PairEntry("img_1.jpg", rng.normal(size=(3, 3))), PairEntry("x.png", np.eye(3) / 3)]
    path = tmp_path / "pairs.txt"
    write_pair_list(path, entries)
    first = path.read_text().splitlines()[0].split()
    assert first[0] == "img_1.jpg" and len(first) == 10
    back = read_pair_list(path)
    assert [e.name for e in back] == ["img_1.jpg", "x.png"]
    for a, b in zip(entries, back):
        np.testing.assert_array_equal(a.H, b.H)


def test_a_list_with_a_byte_order_mark_keeps_its_first_name(tmp_path):
    path = tmp_path / "pairs.txt"
    write_pair_list(path, [PairEntry("img_1.jpg", np.eye(3))])
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes().replace(b"\n", b"\r\n"))
    assert [e.name for e in read_pair_list(path)] == ["img_1.jpg"]


def test_bad_lists_fail_clearly(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        read_pair_list(tmp_path / "missing.txt")
    path = tmp_path / "bad.txt"
    path.write_text("# header\n\na.png 1 0 0 0 1 0 0 0\n")
    with pytest.raises(DatasetError, match=r"bad.txt:3"):
        read_pair_list(path)
    path.write_text("a.png 1 0 0 0 1 0 0 0 x\n")
    with pytest.raises(DatasetError, match="bad number"):
        read_pair_list(path)
    with pytest.raises(ValueError):
        write_pair_list(path, [PairEntry("a b.png", np.eye(3))])


@pytest.mark.parametrize("text, words", [
    ("a.png 0 0 0 0 0 0 0 0 0\n", "not finite and invertible"),         # would score as a failure
    ("a.png 1 0 nan 0 1 0 0 0 1\n", "not finite and invertible"),
    ("a.png 1e30 0 0 0 1 0 0 0 1\n", "not finite and invertible"),
    ("a.png 1 0 0 0 1 0 0 0 1\nb.png 1 0 0 0 1 0 0 0 1\na.png 1 0 5 0 1 0 0 0 1\n",
     "a.png is listed twice"),
    ("# only a comment\n\n", "no pairs in it"),
])
def test_lists_that_would_mislead_the_tables_are_refused(tmp_path, text, words):
    path = tmp_path / "pairs.txt"
    path.write_text(text)
    with pytest.raises(DatasetError, match=words):
        read_pair_list(path)


def test_a_binary_file_is_named_not_a_codec_error(tmp_path):
    path = tmp_path / "pairs.txt"
    path.write_bytes(bytes(range(128, 256)))
    with pytest.raises(DatasetError, match="pairs.txt is not a text pair list"):
        read_pair_list(path)


def test_generation_is_reproducible(image_dir, tmp_path):
    a = generate_pair_list(image_dir, 3, seed=5)
    b = generate_pair_list(image_dir, 3, seed=5)
    assert [e.name for e in a] == [e.name for e in b] == sorted(e.name for e in a)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.H, y.H)
    write_pair_list(tmp_path / "a.txt", a)
    write_pair_list(tmp_path / "b.txt", b)
    assert (tmp_path / "a.txt").read_bytes() == (tmp_path / "b.txt").read_bytes()
    c = generate_pair_list(image_dir, 3, seed=6)
    assert [e.name for e in c] != [e.name for e in a] or not np.allclose(c[0].H, a[0].H)
    everything = generate_pair_list(image_dir, None, seed=5)
    assert [e.name for e in everything] == ["a.png", "b.png", "c.jpg", "d.png", "e.png"]
    with pytest.raises(DatasetError, match="asked for 9"):
        generate_pair_list(image_dir, 9, seed=5)


def test_load_eval_pair_resizes_and_rescales(image_dir):
    entry = generate_pair_list(image_dir, None, seed=1)[3]          # d.png, 160 x 120
    pair = load_eval_pair(image_dir / entry.name, entry.H)
    assert pair.image0.shape == pair.image1.shape == (600, 800, 3)
    s = resize_scale((160, 120), (800, 600))
    np.testing.assert_allclose(pair.H, scale_homography(entry.H, s, s))
    original = cv2.imread(str(image_dir / entry.name))
    expected = cv2.resize(original, (800, 600), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(pair.image0, expected)
    native = load_eval_pair(image_dir / entry.name, entry.H, resize=None)
    assert native.image0.shape == (120, 160, 3)
    np.testing.assert_array_equal(native.H, entry.H)
    with pytest.raises(DatasetError):
        load_eval_pair(image_dir / "nope.png", entry.H)


def test_rotated_pairs_turn_image_1_about_its_centre(image_dir, tmp_path, capsys):
    """benchmarks/rotated_pairs.py: H' = R H, so the evaluation's image 1 of a turned list is
    the original list's image 1 turned, and a quarter turn goes the way it says."""
    from benchmark_scripts import load_benchmark
    rotated = load_benchmark("rotated_pairs")
    R = rotated.turn_about_centre(160, 120, 90)
    right_of_centre = R @ np.array([79.5 + 10, 59.5, 1.0])
    np.testing.assert_allclose(right_of_centre[:2], [79.5, 59.5 - 10], atol=1e-9)  # now above
    np.testing.assert_allclose(rotated.turn_about_centre(160, 120, 180) @ [0, 0, 1],
                               [159, 119, 1], atol=1e-9)
    entries = generate_pair_list(image_dir, 3, seed=4)
    original, turned = tmp_path / "pairs.txt", tmp_path / "turned.txt"
    write_pair_list(original, entries)
    assert rotated.main(["--pairs", str(original), "--data_root", str(image_dir), "--first", "2",
                         "--degrees", "180", "--output", str(turned)]) == 0
    assert "2 pairs, image 1 turned by 180 degrees" in capsys.readouterr().out
    back = read_pair_list(turned)
    assert [e.name for e in back] == [e.name for e in entries[:2]]
    for entry, turned_entry in zip(entries, back):
        plain = load_eval_pair(image_dir / entry.name, entry.H)
        turn = load_eval_pair(image_dir / entry.name, turned_entry.H)
        np.testing.assert_array_equal(turn.image0, plain.image0)
        difference = np.abs(turn.image1.astype(int) - cv2.rotate(plain.image1, cv2.ROTATE_180))
        assert difference.mean() < 0.5, difference.mean()


def test_rotated_pairs_refuses_bad_flags_in_one_line(image_dir, tmp_path, capsys):
    from benchmark_scripts import load_benchmark
    rotated = load_benchmark("rotated_pairs")
    pairs = tmp_path / "pairs.txt"
    write_pair_list(pairs, generate_pair_list(image_dir, 1, seed=0))
    for argv, says in ((["--degrees", "1000", "--output", "o.txt"], "--degrees must be in"),
                       (["--degrees", "90", "--output", str(pairs)], "is the --pairs file")):
        with pytest.raises(SystemExit) as exit_:
            rotated.parse_args(["--pairs", str(pairs), "--data_root", str(image_dir), *argv])
        assert exit_.value.code == 2 and says in capsys.readouterr().err
    assert rotated.main(["--pairs", str(pairs), "--data_root", str(tmp_path / "none"),
                         "--degrees", "90", "--output", str(tmp_path / "t.txt")]) == 2
    assert capsys.readouterr().err.count("\n") == 1 and not (tmp_path / "t.txt").exists()
