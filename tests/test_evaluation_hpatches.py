"""HPatches loader and its short-side resize, on a tiny fake release folder."""
import json

import cv2
import numpy as np
import pytest

import evaluate
from datasets.errors import DatasetError
from datasets.homographies import warp_points
from datasets.pairs import ImagePair, resize_short_side
from evaluation.hpatches import HPATCHES_SKIPPED, hpatches_pairs
from evaluation.sets import resolve_set, sample_image


def warp(k: int) -> np.ndarray:
    """A mild, different homography for each image k of a sequence (image-1 px -> image-k px)."""
    a, s = np.deg2rad(4.0 * (k - 1)), 1.0 - 0.04 * (k - 1)
    return np.array([[s * np.cos(a), -s * np.sin(a), 30.0], [s * np.sin(a), s * np.cos(a), 10.0],
                     [2e-5 * k, -1e-5 * k, 1.0]])


def make_sequence(folder, name, size0=(800, 600), size_k=(720, 560)):
    """Image 1: a photograph at size0; image k: its warp by warp(k), at another size (v_), or
    the same view darker (i_, H = identity, as HPatches' illumination sequences)."""
    seq = folder / name
    seq.mkdir(parents=True)
    img = cv2.resize(sample_image("astronaut"), size0, interpolation=cv2.INTER_AREA)
    assert cv2.imwrite(str(seq / "1.ppm"), img)
    for k in range(2, 7):
        if name.startswith("i_"):
            view, H = (img * (1.0 - 0.1 * k)).astype(np.uint8), np.eye(3)
        else:
            view, H = cv2.warpPerspective(img, warp(k), size_k), warp(k)
        assert cv2.imwrite(str(seq / f"{k}.ppm"), view)
        np.savetxt(seq / f"H_1_{k}", 3.0 * H)                  # unnormalised on purpose
    return seq


@pytest.fixture(scope="module")
def fake_hpatches(tmp_path_factory):
    root = tmp_path_factory.mktemp("hp")
    release = root / "hpatches-sequences-release"
    make_sequence(release, "v_fake")
    make_sequence(release, "i_fake", size0=(640, 480))
    make_sequence(release, "v_talent", size0=(64, 48), size_k=(64, 48))   # one the protocol skips
    return root


def test_pairs_of_the_release_folder_skip_the_oversized_sequences(fake_hpatches):
    pairs, left_out = hpatches_pairs(fake_hpatches)
    assert [(p.scene, p.k) for p in pairs] == [(s, k) for s in ("i_fake", "v_fake")
                                               for k in range(2, 7)]
    assert left_out == ["v_talent"] and "v_talent" in HPATCHES_SKIPPED
    np.testing.assert_allclose(pairs[5].H, warp(2) / warp(2)[2, 2])
    same, _ = hpatches_pairs(fake_hpatches / "hpatches-sequences-release")   # the folder itself
    assert [p.path1 for p in same] == [p.path1 for p in pairs]


def test_short_side_resize_keeps_the_homography_true():
    """After each view gets its own factor, H still maps the resized pixels exactly."""
    H = warp(4)
    pair = resize_short_side(ImagePair(np.zeros((600, 800, 3), np.uint8),
                                       np.zeros((560, 720, 3), np.uint8), H), 480)
    assert pair.image0.shape[:2] == (480, 640) and pair.image1.shape[:2] == (480, 617)
    pts = np.array([[0.0, 0.0], [799.0, 599.0], [400.0, 250.0]])
    s0 = (640 / 800, 480 / 600)
    s1 = (617 / 720, 480 / 560)
    resized0 = (pts + 0.5) * s0 - 0.5                        # cv2.resize aligns pixel edges
    resized1 = (warp_points(H, pts) + 0.5) * s1 - 0.5
    np.testing.assert_allclose(warp_points(pair.H, resized0), resized1, atol=1e-9)


def test_set_and_evaluation_on_the_fake_release(fake_hpatches, tmp_path):
    """SIFT finds each pair's H to a small corner error after the resize, which a wrong
    rescaling of the true H would not give."""
    s = resolve_set("hpatches", fake_hpatches)
    assert len(s.pairs) == 10 and "2 sequences (1 viewpoint, 1 illumination)" in s.description
    assert any("v_talent" in n for n in s.notes)
    assert "2 of the protocol's 108 sequences found: the release is incomplete" in s.notes
    image0, image1, _ = s.pairs[5].load()
    assert min(image0.shape[:2]) == min(image1.shape[:2]) == 480
    out = tmp_path / "out"
    assert evaluate.main(["--set", "hpatches", "--data_root", str(fake_hpatches), "--methods",
                          "ssn", "--output", str(out), "--max_keypoints", "512", "--no_progress",
                          "--pictures", "0"]) == 0
    rows = [line.split(",") for line in (out / "per_pair.csv").read_text().splitlines()]
    head = rows[0]
    errors = [float(r[head.index("corner_error")]) for r in rows[1:]]
    assert len(errors) == 10 and max(errors) < 1.0, errors
    groups = json.loads((out / "auc.json").read_text())["groups"]
    assert {g: groups[g]["ssn"]["pairs"] for g in groups} == {"illumination": 5, "viewpoint": 5}
    assert "By subset" in (out / "auc.md").read_text()


def test_missing_parts_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(DatasetError, match="no i_\\*/v_\\* sequence folder"):
        hpatches_pairs(tmp_path)
    seq = make_sequence(tmp_path / "hpatches", "i_fake", size0=(64, 48), size_k=(64, 48))
    (seq / "H_1_5").unlink()
    with pytest.raises(DatasetError, match="H_1_5"):
        hpatches_pairs(tmp_path)
    assert evaluate.main(["--set", "hpatches", "--data_root", str(tmp_path / "absent"),
                          "--methods", "ssn", "--output", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "hpatches-sequences-release" in err
    assert not (tmp_path / "out").exists()
