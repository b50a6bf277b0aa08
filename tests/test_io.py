"""matching/io.py and common/atomic_files.py: an input array becomes BGR uint8 or a one-line error that names it; an
output is whole or absent, and files that belong together change together."""
import warnings

import numpy as np
import pytest
import torch

from common.atomic_files import atomic_write, atomic_write_together
from matching.io import BitDepthWarning, ImageError, to_bgr_uint8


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


def test_a_full_disk_names_the_file_it_could_not_write(tmp_path, monkeypatch):
    """numpy's and torch's words for a full disk named neither file nor disk ("135887
    requested and 106496 written"; torch's a RuntimeError, a traceback in train.py)."""
    from common.atomic_files import save_npz
    from models.weights import atomic_torch_save

    def numpy_full(file, **arrays):
        raise OSError("135887 requested and 106496 written")
    monkeypatch.setattr(np, "savez", numpy_full)
    with pytest.raises(OSError, match=rf"^cannot write {tmp_path / 'a.npz'}: 135887 requested"):
        save_npz(tmp_path / "a.npz", x=np.zeros(3))

    def torch_full(obj, f):
        raise RuntimeError("[enforce fail at inline_container.cc:595] . PytorchStreamWriter "
                           "failed writing file data/0: file write failed")
    monkeypatch.setattr(torch, "save", torch_full)
    with pytest.raises(OSError, match=rf"^cannot write {tmp_path / 'last.pt'}: .*disk full"):
        atomic_torch_save({"x": 1}, tmp_path / "last.pt")
    assert list(tmp_path.iterdir()) == []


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


# --- input arrays ------------------------------------------------------------------------------
def test_every_supported_array_becomes_the_same_bgr_uint8():
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (70, 80, 3), dtype=np.uint8)
    grey = bgr[:, :, 0]
    assert np.array_equal(to_bgr_uint8(bgr), bgr)
    assert np.array_equal(to_bgr_uint8(np.dstack([bgr, bgr[:, :, :1]])), bgr)      # alpha dropped
    assert np.array_equal(to_bgr_uint8(bgr.astype(np.uint16) * 257), bgr)          # 16 bits
    for dtype in (np.float16, np.float32, np.float64):
        assert np.array_equal(to_bgr_uint8(bgr.astype(dtype) / 255), bgr)
    for g in (grey, grey[:, :, None]):
        out = to_bgr_uint8(g)
        assert out.shape == (70, 80, 3) and all(np.array_equal(out[:, :, c], grey) for c in range(3))
    for big_endian in (bgr.astype(">u2") * 257, (bgr / 255).astype(">f4")):   # a FITS reader's
        assert np.array_equal(to_bgr_uint8(big_endian), bgr)
    ringing = np.array([[-0.2, 1.2]]).repeat(70, 0).repeat(40, 1)   # resampling's overshoot
    assert np.array_equal(to_bgr_uint8(ringing)[0, [0, -1], 0], [0, 255])    # is clipped


@pytest.mark.parametrize("image, says", [
    (None, r"image0: got None \(cv2.imread returns None"),
    (torch.zeros(3, 70, 80), "image0: got a torch tensor; pass a numpy array"),
    ([[0, 1], [1, 0]], "image0: expected a numpy array, got list"),
    (np.full((70, 80, 3), 200.0, np.float32), r"float pixels span \[200, 200\]; a float image "
                                               r"is read as 0..1 \(divide a 0..255 image by 255\)"),
    (np.full((70, 80), -1.5), r"float pixels span \[-1.5, -1.5\]; a float image is read as 0..1$"),
    (np.full((70, 80), np.nan, np.float32), "image0: NaN or infinite pixels"),
    (np.zeros((70, 80), bool), "image0: unsupported pixel type bool"),
    (np.zeros((70, 80), np.int64), "image0: unsupported pixel type int64"),
    (np.zeros((70, 80, 5), np.uint8), r"image0: unsupported image shape \(70, 80, 5\)"),
    (np.zeros((0, 0), np.uint8), r"image0: empty image array, shape \(0, 0\)"),
    (np.zeros((0, 80, 3), np.float32), r"image0: empty image array"),
])
def test_an_array_that_is_not_an_image_is_an_error_naming_it(image, says):
    """A float image on a 0..255 scale used to clip to white: no keypoints and no word why."""
    with pytest.raises(ImageError, match=says):
        to_bgr_uint8(image, "image0")


@pytest.mark.parametrize("bits", [10, 12, 14])
def test_a_16_bit_file_of_fewer_bits_is_read_at_its_depth_and_says_so(bits):
    rng = np.random.default_rng(bits)
    bgr = rng.integers(0, 256, (70, 80, 3), dtype=np.uint8)
    bgr[0, 0] = 255                                                   # the depth's top value
    sensor = np.round(bgr.astype(np.float64) * (2 ** bits - 1) / 255).astype(np.uint16)
    with pytest.warns(BitDepthWarning, match=f"cam.png: 16-bit pixels all below {2 ** bits}; "
                                              f"read as {bits}-bit"):
        out = to_bgr_uint8(sensor, "cam.png")
    assert np.array_equal(out, bgr)


def test_a_full_16_bit_image_is_read_without_a_warning():
    full = np.full((70, 80), 65535, np.uint16)
    full[:10] = 4096
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = to_bgr_uint8(full)
    assert out.max() == 255 and out[0, 0, 0] == round(4096 / 257)


def _jpeg_with_orientation(path, image, orientation: int) -> None:
    """Write ``image`` as a JPEG whose EXIF block says it is stored turned (tag 0x0112)."""
    import struct
    import cv2
    jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    tiff = (b"II" + struct.pack("<HI", 42, 8) + struct.pack("<H", 1)
            + struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack("<I", 0))
    payload = b"Exif\0\0" + tiff
    path.write_bytes(jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
                     + jpeg[2:])


def test_a_photograph_is_read_upright_by_its_exif_orientation_as_cv2_imread_reads_it(tmp_path):
    import cv2
    from matching.io import load_image
    stored = np.random.default_rng(1).integers(0, 256, (80, 120, 3), dtype=np.uint8)
    path = tmp_path / "portrait.jpg"
    _jpeg_with_orientation(path, stored, 6)           # 6: turn 90 degrees clockwise to view
    image = load_image(path)
    assert image.shape == (120, 80, 3)
    assert np.array_equal(image, cv2.imread(str(path)))
