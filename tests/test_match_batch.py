"""match.py --pairs: a pairs file matched into a folder, one .npz per pair."""
import csv

import cv2
import numpy as np
import pytest

import match
from matching.batch import match_batch, read_pairs_file
from matching.pipeline import Matcher, MatchOptions

FAST = ["--method", "ssn", "--max_keypoints", "300"]


def run_cli(*args):
    return match.main([str(a) for a in args])


@pytest.fixture
def image_dir(tmp_path, warped_pair):
    """a.png, b.png (a warped) and c.png (a warped another way) in tmp/images, and a pairs file
    with a comment, a blank line, SuperGlue-style extra columns and a missing image."""
    img0, img1, _ = warped_pair
    folder = tmp_path / "images"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), img0)
    cv2.imwrite(str(folder / "b.png"), img1)
    cv2.imwrite(str(folder / "c.png"), cv2.rotate(img0, cv2.ROTATE_90_CLOCKWISE))
    (folder / "pairs.txt").write_text("# image0 image1 [rot0 rot1 ...]\n\na.png b.png 0 0\n"
                                      "a.png c.png\nb.png gone.png\n")
    return folder


def read_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_batch_writes_each_pair_reports_the_failed_one_and_resumes(image_dir, tmp_path, capsys):
    out = tmp_path / "out"
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, "--pictures",
                   *FAST) == 2                                     # one pair failed
    captured = capsys.readouterr()
    assert "gone.png" in captured.out and "3 pairs: 2 matched, 0 skipped" in captured.out
    assert len(captured.err.strip().splitlines()) == 1 and "Traceback" not in captured.err
    rows = read_rows(out / "matches.csv")
    assert [r["status"] for r in rows] == ["matched", "matched", "failed"]
    assert "image not found" in rows[2]["error"] and int(rows[0]["inliers"]) > 50
    for stem in ("a_b", "a_c"):
        z = np.load(out / f"{stem}_matches.npz")
        assert z["matches"].shape == (len(z["keypoints0"]),)
        assert cv2.imread(str(out / f"{stem}_matches.png")) is not None
    assert not (out / "b_gone_matches.npz").exists()

    # the same pair alone gives the same file
    single = tmp_path / "single.npz"
    assert run_cli("--image0", image_dir / "a.png", "--image1", image_dir / "b.png",
                   "--output", single, *FAST) == 0
    with np.load(single) as a, np.load(out / "a_b_matches.npz") as b:
        assert set(a.files) | {"sources"} == set(b.files)       # a batch's names its images
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key])

    # a rerun skips what exists; --overwrite redoes it
    stamp = (out / "a_b_matches.npz").stat().st_mtime_ns
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, *FAST) == 2
    assert "2 skipped" in capsys.readouterr().out
    assert (out / "a_b_matches.npz").stat().st_mtime_ns == stamp
    (image_dir / "pairs.txt").write_text("a.png b.png\n")
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, "--overwrite",
                   *FAST) == 0
    assert (out / "a_b_matches.npz").stat().st_mtime_ns != stamp


def test_an_interrupt_while_drawing_leaves_the_pair_to_be_redone(image_dir, tmp_path,
                                                                   monkeypatch):
    """The .npz, which makes a rerun skip the pair, is written only after its picture."""
    import matching.batch as batch
    out = tmp_path / "out"
    (image_dir / "pairs.txt").write_text("a.png b.png\n")

    def interrupted(path, image):
        raise KeyboardInterrupt
    monkeypatch.setattr(batch, "save_image", interrupted)
    with pytest.raises(KeyboardInterrupt):
        match_batch(Matcher(MatchOptions(method="ssn", max_keypoints=300)),
                    read_pairs_file(image_dir / "pairs.txt"), out, pictures=True)
    assert not (out / "a_b_matches.npz").exists()


def test_an_image_in_several_pairs_is_described_once(image_dir, tmp_path, monkeypatch):
    matcher = Matcher(MatchOptions(method="ssn", max_keypoints=200))
    described = []
    features = matcher.features
    monkeypatch.setattr(matcher, "features",
                        lambda image, *a: described.append(a[-1]) or features(image, *a))
    jobs = read_pairs_file(image_dir / "pairs.txt")[:2]           # a-b, a-c
    done = match_batch(matcher, jobs, tmp_path / "out", log=lambda line: None)
    assert done.matched == 2 and sorted(described) == ["a.png", "b.png", "c.png"]


@pytest.mark.parametrize("text, message", [
    ("a.png\n", "expected two image paths"),
    ("# nothing\n\n", "lists no pair"),
    ("a.png b.png\nx/a.png y/b.png\n", "writes a_b_matches.npz, as line 1 does"),
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", "is not a text pairs file"),  # an image given
])
def test_bad_pairs_files_are_one_line_errors(tmp_path, capsys, text, message):
    pairs = tmp_path / "pairs.txt"
    pairs.write_bytes(text if isinstance(text, bytes) else text.encode())
    assert run_cli("--pairs", pairs, "--output_dir", tmp_path / "out", *FAST) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert not (tmp_path / "out").exists()
    assert run_cli("--pairs", tmp_path / "absent.txt", "--output_dir", tmp_path / "out") == 2
    assert "pairs file not found" in capsys.readouterr().err


def test_a_pairs_file_saved_by_windows_notepad_reads_as_its_text(tmp_path):
    """A byte-order mark and CRLF line ends: the first path was read as '\ufeffa.png', an image
    'not found' whose name printed exactly as the one that exists."""
    pairs = tmp_path / "pairs.txt"
    pairs.write_bytes("\ufeffa.png b.png\r\nb.png c.png\r\n".encode("utf-8"))
    jobs = read_pairs_file(pairs)
    assert [(j.name0, j.name1) for j in jobs] == [("a.png", "b.png"), ("b.png", "c.png")]
    assert jobs[0].image0 == tmp_path / "a.png"


@pytest.mark.parametrize("args", [
    ["--pairs", "p.txt"],                                          # no --output_dir
    ["--pairs", "p.txt", "--output_dir", "o", "--image0", "a", "--image1", "b"],
    ["--pairs", "p.txt", "--output_dir", "o", "--viz", "x.png"],
    ["--output_dir", "o"],                                         # without --pairs
    ["--pictures"],
])
def test_batch_flags_that_do_not_fit_are_usage_errors(args):
    with pytest.raises(SystemExit) as exc:
        match.parse_args(args)
    assert exc.value.code == 2


def test_hloc_files_hold_one_keypoint_set_per_image_and_every_pair(image_dir, tmp_path, capsys):
    import h5py
    from matching.hloc_export import pair_key
    sub = image_dir / "sub"
    sub.mkdir()
    cv2.imwrite(str(sub / "d.png"), cv2.imread(str(image_dir / "b.png")))
    pairs = image_dir / "pairs_hloc.txt"
    pairs.write_text("a.png b.png\na.png sub/d.png\nb.png gone.png\n")
    out = tmp_path / "out"
    assert run_cli("--pairs", pairs, "--output_dir", out, "--hloc", *FAST) == 2  # gone.png
    assert "hloc's layout" in capsys.readouterr().out
    assert pair_key("a.png", "sub/d.png") == "a.png/sub-d.png"
    with h5py.File(out / "features.h5", "r") as f, h5py.File(out / "matches.h5", "r") as m:
        assert sorted(f.keys()) == ["a.png", "b.png", "sub"] and list(f["sub"]) == ["d.png"]
        for stem, (name0, name1) in (("a_b", ("a.png", "b.png")),
                                     ("a_d", ("a.png", "sub/d.png"))):
            z = np.load(out / f"{stem}_matches.npz")
            np.testing.assert_array_equal(f[name0]["keypoints"][()], z["keypoints0"])
            np.testing.assert_array_equal(f[name1]["keypoints"][()], z["keypoints1"])
            group = m[pair_key(name0, name1)]
            np.testing.assert_array_equal(group["matches0"][()], z["matches"])
            np.testing.assert_allclose(group["matching_scores0"][()], z["match_confidence"])
            assert group["matches0"].dtype == np.int32
        h, w = cv2.imread(str(image_dir / "a.png")).shape[:2]
        assert f["a.png"]["image_size"][()].tolist() == [w, h]
        assert len(m["a.png"]) == 2 and "b.png" not in m     # the failed pair is not there
    # a rerun skips the matched pairs and still writes both pairs, sizes read from the images
    (out / "features.h5").unlink()
    assert run_cli("--pairs", pairs, "--output_dir", out, "--hloc", *FAST) == 2
    with h5py.File(out / "features.h5", "r") as f:
        assert f["sub/d.png"]["image_size"][()].tolist() == [w, h]
    # outputs of other settings mixed in: one line naming the image, and no half-written file
    z = dict(np.load(out / "a_d_matches.npz"))
    z["keypoints0"] = z["keypoints0"] + 1.0
    np.savez(out / "a_d_matches.npz", **z)
    (out / "matches.h5").unlink()
    capsys.readouterr()
    assert run_cli("--pairs", pairs, "--output_dir", out, "--hloc", *FAST) == 2
    err = capsys.readouterr().err
    assert "a.png has different keypoints" in err and "Traceback" not in err
    assert not (out / "matches.h5").exists()



def test_an_interrupt_while_writing_matches_h5_leaves_features_h5_as_it_was(image_dir, tmp_path,
                                                                           monkeypatch, capsys):
    """hloc reads each pair's matches against the image's features: the two files are
    written together, so an interrupt cannot leave a new features.h5 beside an old matches.h5."""
    import matching.hloc_export as hloc_export
    out = tmp_path / "out"
    (image_dir / "pairs.txt").write_text("a.png b.png\n")
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, "--hloc", *FAST) == 0
    before = {name: (out / name).read_bytes() for name in ("features.h5", "matches.h5")}
    (image_dir / "pairs.txt").write_text("a.png b.png\na.png c.png\n")

    def interrupted(tmp, pairs):
        raise KeyboardInterrupt
    monkeypatch.setattr(hloc_export, "_write_matches", interrupted)
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, "--hloc", *FAST) == 130
    assert {name: (out / name).read_bytes() for name in before} == before
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]   # no temporaries

def test_hloc_needs_pairs():
    with pytest.raises(SystemExit):
        match.parse_args(["--hloc"])


def test_a_rerun_with_other_settings_is_refused_before_any_work(image_dir, tmp_path, capsys):
    """Each .npz records the matcher's settings: a rerun that would skip pairs made with
    another --max_keypoints (or method, weights, ...) stops in one line instead; a rerun with
    the same ones keeps each pair's counts in matches.csv."""
    out = tmp_path / "out"
    (image_dir / "pairs.txt").write_text("a.png b.png\na.png c.png\n")
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, *FAST) == 0
    first = read_rows(out / "matches.csv")
    stamp = (out / "a_b_matches.npz").stat().st_mtime_ns
    capsys.readouterr()
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, "--method", "ssn",
                   "--max_keypoints", "200") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "2 pair(s) matched with other settings" in err
    assert "max_keypoints 300 -> 200" in err and "--overwrite" in err
    assert (out / "a_b_matches.npz").stat().st_mtime_ns == stamp
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, *FAST) == 0
    again = read_rows(out / "matches.csv")
    assert [r["status"] for r in again] == ["exists", "exists"]
    for key in ("keypoints0", "keypoints1", "matches", "inliers"):
        assert [r[key] for r in again] == [r[key] for r in first]


def test_a_rerun_with_pictures_draws_the_pictures_it_lacks(image_dir, tmp_path, capsys):
    out = tmp_path / "out"
    (image_dir / "pairs.txt").write_text("a.png b.png\n")
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, *FAST) == 0
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, "--pictures",
                   *FAST) == 0
    assert "1 matched, 0 skipped" in capsys.readouterr().out
    assert cv2.imread(str(out / "a_b_matches.png")) is not None


def test_a_pair_that_fails_on_overwrite_loses_its_old_output(image_dir, tmp_path, capsys):
    out = tmp_path / "out"
    (image_dir / "pairs.txt").write_text("a.png b.png\na.png c.png\n")
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, "--pictures",
                   *FAST) == 0
    (image_dir / "c.png").write_bytes(b"not an image")
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, "--pictures",
                   "--overwrite", "--hloc", *FAST) == 2
    assert not (out / "a_c_matches.npz").exists() and not (out / "a_c_matches.png").exists()
    import h5py
    with h5py.File(out / "matches.h5") as f:
        assert list(f) == ["a.png"] and list(f["a.png"]) == ["b.png"]
    assert "cannot decode" in capsys.readouterr().out


def test_a_repeated_line_is_matched_once(image_dir, tmp_path, capsys):
    (image_dir / "pairs.txt").write_text("a.png b.png\na.png c.png\na.png b.png 0 0\n")
    jobs = read_pairs_file(image_dir / "pairs.txt")
    assert [job.stem for job in jobs] == ["a_b", "a_c"]
    assert "pairs.txt:3 repeats the pair of line 1; matched once" in capsys.readouterr().out


def test_an_npz_of_another_pair_of_the_same_names_is_refused_and_a_changed_image_redone(
        image_dir, tmp_path, capsys):
    """other/a.png other/b.png write a_b_matches.npz too: the rerun skipped the pair as done
    and exported the first folder's keypoints under the new names (--hloc)."""
    import os
    import shutil
    out = tmp_path / "out"
    (image_dir / "pairs.txt").write_text("a.png b.png\n")
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, *FAST) == 0
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy2(image_dir / "c.png", other / "a.png")
    shutil.copy2(image_dir / "b.png", other / "b.png")
    (other / "pairs.txt").write_text("a.png b.png\n")
    capsys.readouterr()
    assert run_cli("--pairs", other / "pairs.txt", "--output_dir", out, *FAST) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "another pair than this pairs file's" in err
    assert f"{image_dir / 'a.png'} {image_dir / 'b.png'}" in err
    # the same pair, with image 0 changed since: matched again, not skipped
    stamp = (out / "a_b_matches.npz").stat().st_mtime_ns
    shutil.copy2(image_dir / "c.png", image_dir / "a.png")
    os.utime(image_dir / "a.png", ns=(stamp + 10**9, stamp + 10**9))
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, *FAST) == 0
    assert [r["status"] for r in read_rows(out / "matches.csv")] == ["matched"]


def test_a_pair_that_raises_is_an_error_and_the_others_still_run(image_dir, tmp_path, capsys,
                                                                 monkeypatch):
    """A bug met by one pair (here an IndexError in its matching) is listed with its type and
    exits 1, a crash rather than a refused input; the pairs after it are still written."""
    from matching.pipeline import Matcher as RealMatcher
    real = RealMatcher.match_features
    calls = []

    def flaky(self, *args):
        calls.append(1)
        if len(calls) == 1:
            raise IndexError("index 7 is out of bounds")
        return real(self, *args)
    monkeypatch.setattr(RealMatcher, "match_features", flaky)
    (image_dir / "pairs.txt").write_text("a.png b.png\na.png c.png\n")
    out = tmp_path / "out"
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, *FAST) == 1
    captured = capsys.readouterr()
    assert "1 matched, 0 skipped (their .npz exists), 0 failed, 1 raised an exception" in captured.out
    assert len(captured.err.strip().splitlines()) == 1 and "a bug to report" in captured.err
    rows = read_rows(out / "matches.csv")
    assert [r["status"] for r in rows] == ["error", "matched"]
    assert rows[0]["error"] == "IndexError: index 7 is out of bounds"
    assert not (out / "a_b_matches.npz").exists() and (out / "a_c_matches.npz").exists()


def test_a_pair_too_large_for_the_memory_is_refused_not_a_bug(image_dir, tmp_path, capsys,
                                                             monkeypatch):
    """A failed allocation (MemoryError here; OpenCV's 'Insufficient memory' alike) is the
    input's size, not a crash: status failed, exit 2, and the other pairs are still written."""
    from matching.pipeline import Matcher as RealMatcher
    real = RealMatcher.match_features
    calls = []

    def hungry(self, *args):
        calls.append(1)
        if len(calls) == 1:
            raise MemoryError()
        return real(self, *args)
    monkeypatch.setattr(RealMatcher, "match_features", hungry)
    (image_dir / "pairs.txt").write_text("a.png b.png\na.png c.png\n")
    out = tmp_path / "out"
    assert run_cli("--pairs", image_dir / "pairs.txt", "--output_dir", out, *FAST) == 2
    capsys.readouterr()
    assert [r["status"] for r in read_rows(out / "matches.csv")] == ["failed", "matched"]
