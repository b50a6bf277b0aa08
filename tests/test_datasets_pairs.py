"""Pair making, photometric augmentation, image listing and the training dataset."""
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from skimage import data

from datasets.errors import DatasetError
from datasets.homographies import TRAIN_PRESET, resize_scale, scale_homography
from datasets.images import list_images
from datasets.pairs import HomographyPairDataset, make_pair
from datasets.photometric import (adjust_brightness, adjust_contrast, gaussian_noise,
                                  motion_blur_kernel, photometric_augment)


@pytest.fixture(scope="module")
def photo():
    return cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)   # (512, 512, 3) uint8


def test_make_pair_with_given_h(photo):
    H = np.array([[1.1, 0.05, -20], [-0.04, 1.05, 15], [0, 0, 1.0]])
    pair = make_pair(photo, H, size=(640, 480))
    assert pair.image0.shape == pair.image1.shape == (480, 640, 3)
    assert pair.image0.dtype == np.uint8
    np.testing.assert_array_equal(pair.image0, cv2.resize(photo, (640, 480), interpolation=cv2.INTER_AREA))
    s = resize_scale((512, 512), (640, 480))
    np.testing.assert_allclose(pair.H, scale_homography(H, s, s))
    image0, image1, H_out = pair                                   # unpacks like a tuple
    assert H_out is pair.H


def test_pair_homography_maps_image0_onto_image1(photo):
    pair = make_pair(photo, np.random.default_rng(5), TRAIN_PRESET, size=(320, 240))
    predicted = cv2.warpPerspective(pair.image0, pair.H, (320, 240)).astype(np.float64)
    valid = cv2.warpPerspective(np.ones((240, 320), np.uint8), pair.H, (320, 240),
                                flags=cv2.INTER_NEAREST) > 0
    valid = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert valid.mean() > 0.2
    a, b = predicted[valid].ravel(), pair.image1.astype(np.float64)[valid].ravel()
    assert np.corrcoef(a, b)[0, 1] > 0.9
    wrong = cv2.warpPerspective(pair.image0, np.linalg.inv(pair.H), (320, 240)).astype(np.float64)
    assert np.corrcoef(wrong[valid].ravel(), b)[0, 1] < 0.8        # direction matters


def test_pairs_reproduce_with_seed(photo):
    def make(seed):
        return make_pair(photo, np.random.default_rng(seed), size=(160, 120), photometric=True)

    a, b, c = make(11), make(11), make(12)
    for x, y in [(a.image0, b.image0), (a.image1, b.image1), (a.H, b.H)]:
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.H, c.H)


def test_photometric_building_blocks():
    image = np.full((16, 16, 3), 100, np.uint8)
    assert (adjust_brightness(image, 0.2) == 151).all()
    assert (adjust_brightness(image, -0.5) == 0).all()             # clipped
    assert (adjust_contrast(image, 1.3) == 130).all()
    k = motion_blur_kernel(7, 0.0)
    assert k.shape == (7, 7) and np.isclose(k.sum(), 1) and (k[3] > 0).all() and k[:3].sum() == 0
    noisy = gaussian_noise(image, 5.0, np.random.default_rng(0)).astype(float)
    assert 4.5 < noisy.std() < 5.5 and abs(noisy.mean() - 100) < 0.5


def test_photometric_probabilities():
    # P(unchanged) = 0.35 + 0.65 * 0.4 * 0.5 = 0.48 with the reference's probabilities.
    image = np.random.default_rng(0).integers(20, 230, size=(8, 8, 3), dtype=np.uint8)
    rng = np.random.default_rng(1)
    unchanged = np.mean([np.array_equal(photometric_augment(image, rng), image) for _ in range(2000)])
    assert abs(unchanged - 0.48) < 0.04


def write_images(folder: Path, names, size=(64, 48)):
    folder.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(0).integers(0, 255, size=(size[1], size[0], 3), dtype=np.uint8)
    for name in names:
        assert cv2.imwrite(str(folder / name), img)


def test_list_images_flat_folder_skips_unreadable(tmp_path):
    write_images(tmp_path, ["b.png", "a.jpg"])
    (tmp_path / "broken.jpg").write_bytes(b"not an image")
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("ignored")
    listing = list_images(tmp_path)
    assert [p.name for p in listing.paths] == ["a.jpg", "b.png"]
    assert sorted(p.name for p in listing.skipped) == ["broken.jpg", "empty.png"]
    assert listing.num_skipped == 2 and len(listing) == 2


def test_list_images_coco_layout_and_list_file(tmp_path):
    write_images(tmp_path / "train2017", ["000002.jpg", "000001.jpg"])
    assert [p.name for p in list_images(tmp_path).paths] == ["000001.jpg", "000002.jpg"]
    listfile = tmp_path / "list.txt"
    listfile.write_text("# comment\ntrain2017/000002.jpg\n\ntrain2017/missing.jpg\n")
    listing = list_images(listfile)
    assert [p.name for p in listing.paths] == ["000002.jpg"] and listing.num_skipped == 1
    # saved by Windows Notepad: a byte-order mark before the first path, CRLF line ends
    listfile.write_bytes("\ufefftrain2017/000002.jpg\r\ntrain2017/000001.jpg\r\n".encode())
    listing = list_images(listfile)
    assert [p.name for p in listing.paths] == ["000002.jpg", "000001.jpg"]   # in the list's order
    assert listing.num_skipped == 0


def test_list_images_errors_clearly(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        list_images(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no readable images"):
        list_images(tmp_path / "empty")
    (tmp_path / "empty" / "x.jpg").write_bytes(b"junk")
    with pytest.raises(DatasetError, match="1 unreadable"):
        list_images(tmp_path / "empty")


def test_dataset_is_deterministic_per_seed_and_index(tmp_path):
    write_images(tmp_path, ["a.png", "b.png", "c.png"], size=(96, 72))
    ds = HomographyPairDataset(tmp_path, size=(80, 60), seed=3)
    item = ds[1]
    assert item["image0"].shape == (60, 80, 3) and item["image0"].dtype == torch.uint8
    assert item["H_0to1"].shape == (3, 3) and item["H_0to1"].dtype == torch.float64
    again = HomographyPairDataset(tmp_path, size=(80, 60), seed=3)[1]
    for key in ("image0", "image1", "H_0to1"):
        assert torch.equal(item[key], again[key])
    assert not torch.equal(item["H_0to1"], ds[2]["H_0to1"])
    other_seed = HomographyPairDataset(tmp_path, size=(80, 60), seed=4)[1]
    assert not torch.equal(item["H_0to1"], other_seed["H_0to1"])
    ds.set_epoch(1)
    assert not torch.equal(item["H_0to1"], ds[1]["H_0to1"])


def test_dataset_falls_through_unreadable_file(tmp_path):
    write_images(tmp_path, ["good.png"], size=(96, 72))
    (tmp_path / "bad.png").write_bytes(b"junk")
    ds = HomographyPairDataset([tmp_path / "bad.png", tmp_path / "good.png"], size=(80, 60))
    with pytest.warns(RuntimeWarning, match="bad.png"):
        item = ds[0]
    assert item["path"].endswith("good.png")


def test_an_image_skipped_in_a_data_worker_is_one_line_on_stderr(tmp_path, capfd):
    """Training reads pairs in a spawned worker: Python's own warning format there is two
    lines that point at torch's fetch loop; the worker shows the message alone."""
    from datasets.online_pairs import online_loader
    write_images(tmp_path, ["good.png"], size=(96, 72))
    (tmp_path / "bad.png").write_bytes(b"junk")
    ds = HomographyPairDataset([tmp_path / "bad.png", tmp_path / "good.png"], size=(80, 60))
    items = list(online_loader(ds, workers=1, prefetch=1))   # to the end: the worker exits
    assert [Path(item["path"]).name for item in items] == ["good.png", "good.png"]
    err = capfd.readouterr().err
    assert err == f"warning: skipping unreadable image {tmp_path / 'bad.png'}\n"


def test_read_image_refuses_a_truncated_jpeg_without_libjpegs_own_line(tmp_path, capfd):
    """As match.py reads images: a cut-off JPEG is an error (cv2.imread would print
    'Premature end of JPEG file' on stderr and return the part it read)."""
    from datasets.images import read_image
    ok, jpeg = cv2.imencode(".jpg", (np.random.default_rng(0).random((120, 160, 3)) * 255)
                            .astype(np.uint8))
    (tmp_path / "cut.jpg").write_bytes(jpeg.tobytes()[:-2])      # only the end marker missing
    (tmp_path / "whole.jpg").write_bytes(jpeg.tobytes())
    assert read_image(tmp_path / "whole.jpg").shape == (120, 160, 3)
    with pytest.raises(DatasetError, match="cannot read image .*cut.jpg"):
        read_image(tmp_path / "cut.jpg")
    ok, ppm = cv2.imencode(".ppm", np.zeros((120, 160, 3), np.uint8))
    (tmp_path / "cut.ppm").write_bytes(ppm.tobytes()[:200])       # OpenCV 4.11 logs an ERROR
    with pytest.raises(DatasetError, match="cannot read image .*cut.ppm"):
        read_image(tmp_path / "cut.ppm")
    assert capfd.readouterr().err == ""


def _distinct_images(folder: Path, names, size=(64, 48)):
    folder.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(names):
        img = np.random.default_rng(i).integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
        assert cv2.imwrite(str(folder / name), img)


def test_repeated_images_are_left_out_of_the_split_before_it_is_drawn(tmp_path):
    """A copy of an image under another name, a symlink to it and a list's repeated line were
    split as separate images: the held-out image's copy was trained on."""
    from datasets.split import split_images
    _distinct_images(tmp_path, [f"{c}.png" for c in "abcdef"])
    plain = split_images(list_images(tmp_path).paths, heldout=2, val=1, seed=0)
    assert plain["duplicates"] == []
    order = np.random.default_rng(0).permutation(6)          # the split as it always was
    names = [sorted(p.name for p in tmp_path.iterdir())[i] for i in order]
    assert [p.name for p in plain["heldout"] + plain["val"] + plain["train"]] == names
    (tmp_path / "z_copy.png").write_bytes((tmp_path / "a.png").read_bytes())
    (tmp_path / "z_link.png").symlink_to(tmp_path / "b.png")
    listed = list_images(tmp_path).paths + [tmp_path / "c.png"]       # a repeated list line
    split = split_images(listed, heldout=2, val=1, seed=0)
    assert [p.name for p in split["heldout"] + split["val"] + split["train"]] == names
    assert sorted((a.name, b.name) for a, b in split["duplicates"]) == [
        ("c.png", "c.png"), ("z_copy.png", "a.png"), ("z_link.png", "b.png")]


def test_a_broken_link_is_counted_as_skipped(tmp_path):
    _distinct_images(tmp_path, ["a.png"])
    (tmp_path / "gone.png").symlink_to(tmp_path / "nowhere.png")
    (tmp_path / "loop.png").symlink_to(tmp_path / "loop.png")
    listing = list_images(tmp_path)
    assert [p.name for p in listing.paths] == ["a.png"]
    assert sorted(p.name for p in listing.skipped) == ["gone.png", "loop.png"]


def test_a_12_bit_png_is_read_for_training_as_match_py_reads_it(tmp_path):
    """IMREAD_COLOR kept the top 8 of 16 bits (0..15 for 12-bit values) while match.py
    stretches the file to 0..255: training and inference saw other pixels."""
    from datasets.images import read_image
    from matching.io import BitDepthWarning, load_image, to_bgr_uint8
    values = np.random.default_rng(0).integers(0, 4096, (80, 100, 3)).astype(np.uint16)
    assert cv2.imwrite(str(tmp_path / "raw.png"), values)
    with pytest.warns(BitDepthWarning):
        want = to_bgr_uint8(load_image(tmp_path / "raw.png"))
    with pytest.warns(BitDepthWarning):
        got = read_image(tmp_path / "raw.png")
    assert np.array_equal(got, want) and got.max() > 200
    _distinct_images(tmp_path, ["eight.png"])
    assert np.array_equal(read_image(tmp_path / "eight.png"),
                          cv2.imread(str(tmp_path / "eight.png"), cv2.IMREAD_COLOR))


def test_a_truncated_cached_pair_is_made_again_and_named_where_it_is_read(tmp_path):
    from datasets.pair_cache import build_cache, cached_pairs, read_record
    _distinct_images(tmp_path / "img", ["a.png", "b.png"], size=(96, 72))
    paths = list_images(tmp_path / "img").paths
    folder = build_cache(paths, tmp_path / "cache", size=(80, 60), max_keypoints=32, workers=1)
    files = cached_pairs(folder)
    whole = files[0].read_bytes()
    files[0].write_bytes(whole[:len(whole) // 2])              # a full disk, a killed copy
    with pytest.raises(DatasetError, match=f"cached pair {files[0]} is unreadable"):
        read_record(files[0])
    stamp = (folder / "settings.json").stat().st_mtime_ns
    build_cache(paths, tmp_path / "cache", size=(80, 60), max_keypoints=32, workers=1)
    assert files[0].read_bytes() == whole
    # a complete cache is read without a write (a read-only disk refused it, Errno 13)
    assert (folder / "settings.json").stat().st_mtime_ns == stamp


def test_a_pair_whose_image_was_overwritten_is_made_again(tmp_path, capsys):
    """The folder's key holds the image paths only: an image replaced in place kept its old
    pair, and training went on with the old picture."""
    from datasets.pair_cache import build_cache, cached_pairs, read_record
    _distinct_images(tmp_path / "img", ["a.png", "b.png"], size=(96, 72))
    paths = list_images(tmp_path / "img").paths
    folder = build_cache(paths, tmp_path / "cache", size=(80, 60), max_keypoints=32, workers=1)
    first = [read_record(f) for f in cached_pairs(folder)]
    build_cache(paths, tmp_path / "cache", size=(80, 60), max_keypoints=32, workers=1)
    assert "changed since" not in capsys.readouterr().out        # unchanged images: kept
    other = np.random.default_rng(9).integers(0, 255, (72, 96, 3), dtype=np.uint8)
    assert cv2.imwrite(str(paths[1]), other)                     # b.png overwritten
    build_cache(paths, tmp_path / "cache", size=(80, 60), max_keypoints=32, workers=1)
    assert "1 image(s)" in capsys.readouterr().out
    again = [read_record(f) for f in cached_pairs(folder)]
    assert np.array_equal(again[0]["patches0"], first[0]["patches0"])      # a.png's: kept
    assert not np.array_equal(again[1]["patches0"], first[1]["patches0"])  # b.png's: remade


def test_an_error_in_the_pair_worker_reaches_the_trainer_as_one_line(tmp_path):
    """torch re-raised it with 'Caught DatasetError in DataLoader worker process 0.' and the
    worker's whole traceback as the message: train.py's one-line report printed 20 lines."""
    import warnings
    from datasets.online_pairs import online_loader
    (tmp_path / "bad.png").write_bytes(b"junk")
    ds = HomographyPairDataset([tmp_path / "bad.png"], size=(80, 60))
    with warnings.catch_warnings(), pytest.raises(DatasetError) as info:
        warnings.simplefilter("ignore")
        list(online_loader(ds, workers=1, prefetch=1))
    assert str(info.value) == ("no readable image among the 1 starting at index 0 "
                               "(in the pair worker)")
