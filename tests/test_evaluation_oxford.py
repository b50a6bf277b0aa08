"""Oxford-Affine loader on a tiny fake layout, and the OpenCV graf sample reader."""
import cv2
import numpy as np
import pytest

from datasets.errors import DatasetError
from evaluation.oxford import OXFORD_URL, opencv_graf_pair, oxford_affine_pairs

H_TRUE = np.array([[0.9, 0.1, 12.0], [-0.05, 1.1, -7.5], [1e-4, 2e-5, 1.0]])


def make_scene(root, scene, suffix, h_scale=1.0):
    folder = root / scene
    folder.mkdir(parents=True)
    grey = suffix == ".pgm"
    image = np.zeros((24, 32) if grey else (24, 32, 3), np.uint8)
    for k in range(1, 7):
        assert cv2.imwrite(str(folder / f"img{k}{suffix}"), image)
    for k in range(2, 7):
        np.savetxt(folder / f"H1to{k}p", h_scale * k * H_TRUE)     # leuven-style: H[2,2] != 1


def test_loads_pairs_and_normalises(tmp_path):
    make_scene(tmp_path, "graf", ".ppm")
    make_scene(tmp_path, "boat", ".pgm", h_scale=0.37)
    pairs = oxford_affine_pairs(tmp_path, scenes=("graf", "boat"))
    expected = [(scene, k) for scene in ("graf", "boat") for k in range(2, 7)]
    assert [(p.scene, p.k) for p in pairs] == expected
    assert pairs[0].path0.name == "img1.ppm" and pairs[-1].path1.name == "img6.pgm"
    for p in pairs:
        np.testing.assert_allclose(p.H, H_TRUE, rtol=1e-12)
    assert cv2.imread(str(pairs[-1].path0), cv2.IMREAD_COLOR).shape == (24, 32, 3)


def test_missing_data_is_explained(tmp_path):
    with pytest.raises(DatasetError) as err:
        oxford_affine_pairs(tmp_path / "absent")
    assert OXFORD_URL in str(err.value) and "<folder>/<scene>/img1.ppm" in str(err.value)
    make_scene(tmp_path, "graf", ".png")
    with pytest.raises(DatasetError, match="bark"):
        oxford_affine_pairs(tmp_path)                                # all 8 scenes by default
    (tmp_path / "graf" / "H1to4p").unlink()
    with pytest.raises(DatasetError, match="H1to4p"):
        oxford_affine_pairs(tmp_path, scenes=["graf"])


def test_bad_homography_file(tmp_path):
    make_scene(tmp_path, "wall", ".ppm")
    (tmp_path / "wall" / "H1to2p").write_text("1 0\n0 1\n")
    with pytest.raises(DatasetError, match="H1to2p"):
        oxford_affine_pairs(tmp_path, scenes=["wall"])


@pytest.mark.parametrize("text, says", [
    ("nan 0 0\n0 1 0\n0 0 1\n", "not finite and invertible"),
    ("1 0 0\n0 1 0\n0 0 inf\n", "not finite and invertible"),
    ("1 2 0\n2 4 0\n0 0 1\n", "not finite and invertible"),
    ("1 0 5\n0 1 0\n1e-3 0 0\n", r"H\[2, 2\] is 0")])
def test_a_homography_file_that_cannot_be_a_ground_truth_is_refused(tmp_path, text, says):
    """A NaN H scored pair bark-1to2 as a failure of every method (AUC@5 92 -> 46), exit 0."""
    make_scene(tmp_path, "bark", ".ppm")
    (tmp_path / "bark" / "H1to2p").write_text(text)
    with pytest.raises(DatasetError, match=f"H1to2p: the homography.*{says}"):
        oxford_affine_pairs(tmp_path, scenes=["bark"])


@pytest.mark.parametrize("xml", ["", '<?xml version="1.0"?><opencv_storage><H13 type_id',
                                 '<?xml version="1.0"?>\n<opencv_storage>\n</opencv_storage>\n'])
def test_a_malformed_graf_xml_is_a_dataset_error(tmp_path, xml):
    """OpenCV's own parser raised cv2.error and then a SystemError: a traceback, exit 1."""
    for name in ("graf1.png", "graf3.png"):
        assert cv2.imwrite(str(tmp_path / name), np.zeros((8, 8, 3), np.uint8))
    (tmp_path / "H1to3p.xml").write_text(xml)
    with pytest.raises(DatasetError, match="H1to3p.xml does not hold a 3×3 OpenCV matrix"):
        opencv_graf_pair(tmp_path)


@pytest.mark.parametrize("xml_name", ["H1to3p.xml", "H1to3p.xml.gz"])
def test_opencv_graf_pair(tmp_path, xml_name):
    for name in ("graf1.png", "graf3.png"):
        assert cv2.imwrite(str(tmp_path / name), np.zeros((8, 8, 3), np.uint8))
    storage = cv2.FileStorage(str(tmp_path / xml_name), cv2.FILE_STORAGE_WRITE)
    storage.write("H13", 2.0 * H_TRUE)
    storage.release()
    pair = opencv_graf_pair(tmp_path)
    assert (pair.scene, pair.k, pair.path1.name) == ("graf", 3, "graf3.png")
    np.testing.assert_allclose(pair.H, H_TRUE, rtol=1e-12)


def test_opencv_graf_pair_missing(tmp_path):
    with pytest.raises(DatasetError, match="opencv-doc"):
        opencv_graf_pair(tmp_path)
