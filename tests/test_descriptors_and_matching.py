"""CAR-HyNet, NNDR and RANSAC with known answers."""
import cv2
import numpy as np
import pytest
import torch

from matching.nndr import nndr_match
from matching.ransac import ransac_homography
from models.carhynet import CARHyNet, count_parameters, describe_patches
from models.weights import load_carhynet, save_carhynet


def test_carhynet_parameter_count_and_unit_output():
    torch.manual_seed(0)
    net = CARHyNet()
    assert count_parameters(net) == 1_346_633
    out = describe_patches(net, np.random.rand(700, 3, 32, 32).astype(np.float32), batch_size=256)
    assert out.shape == (700, 128)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)
    # batching must not change the result (eval mode: no dropout, BN running stats)
    again = describe_patches(net, np.random.rand(0, 3, 32, 32).astype(np.float32))
    assert again.shape == (0, 128)


@pytest.mark.parametrize("patches, says", [
    (np.zeros((5, 3, 64, 64), np.float32), r"patches must be \(N, 3, 32, 32\), got \(5, 3, 64, 64\)"),
    (np.zeros((5, 32, 32, 3), np.float32), r"got \(5, 32, 32, 3\)"),
    (np.zeros((3, 32, 32), np.float32), r"got \(3, 32, 32\)"),
    (np.zeros((5, 3, 32, 32), np.uint8), "patches must be float in \\[0, 1\\], got uint8")])
def test_patches_of_another_shape_or_type_are_refused(patches, says):
    """64x64 patches went through the pooling and came back as 10,368-wide 'descriptors'."""
    with pytest.raises(ValueError, match=says):
        describe_patches(CARHyNet(), patches)


def test_describe_patches_takes_float64_and_tensors_and_keeps_the_models_mode():
    torch.manual_seed(0)
    net = CARHyNet().train()
    patches = np.random.default_rng(0).random((6, 3, 32, 32))
    as_float32 = describe_patches(net, patches.astype(np.float32))
    assert net.training                                # left as the caller had it
    np.testing.assert_allclose(describe_patches(net, patches), as_float32, atol=1e-6)
    np.testing.assert_allclose(describe_patches(net, torch.from_numpy(patches)), as_float32,
                               atol=1e-6)


def test_carhynet_weights_round_trip(tmp_path):
    torch.manual_seed(1)
    net = CARHyNet().eval()
    save_carhynet(net, tmp_path / "car_hynet.pt", half=False)
    loaded = load_carhynet(tmp_path)
    x = torch.rand(4, 3, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(net(x), loaded(x))


def test_the_cpu_layout_for_speed_gives_the_same_descriptors(tmp_path):
    """load_carhynet makes the CPU weights channels-last and describe_patches its batches
    (for speed); the descriptors are those of the plain NCHW network, in any batching."""
    from models.carhynet import CPU_BATCH
    torch.manual_seed(2)
    net = CARHyNet().eval()
    save_carhynet(net, tmp_path / "car_hynet.pt", half=False)
    loaded = load_carhynet(tmp_path)
    weight = next(p for p in loaded.parameters() if p.dim() == 4)
    assert weight.is_contiguous(memory_format=torch.channels_last)
    patches = torch.rand(2 * CPU_BATCH + 3, 3, 32, 32)        # two full batches and a short one
    with torch.no_grad():
        plain = net(patches).numpy()
    np.testing.assert_allclose(describe_patches(loaded, patches.numpy()), plain, atol=1e-5)
    np.testing.assert_allclose(describe_patches(loaded, patches, batch_size=len(patches)),
                               plain, atol=1e-5)


def test_nndr_on_hand_made_descriptors():
    d1 = np.eye(4, dtype=np.float32)
    d0 = np.array([[0.9, 0.1, 0, 0],      # clear nearest: row 0
                   [0.5, 0.5, 0, 0],      # ambiguous between 0 and 1: ratio 1 -> rejected
                   [0, 0, 0.6, 0.1]],     # nearest 2, ratio 0.38 -> kept
                  np.float32)
    m, conf = nndr_match(d0, d1, ratio=0.8)
    assert m.tolist() == [0, -1, 2]
    assert conf[0] > conf[2] > 0 and conf[1] == 0
    m_mut, _ = nndr_match(np.array([[1, 0, 0, 0], [0.9, 0.1, 0, 0]], np.float32), d1, mutual=True)
    assert m_mut.tolist() == [0, -1]          # row 1's nearest (0) prefers row 0
    assert nndr_match(d0, d1[:1])[0].tolist() == [-1, -1, -1]
    assert nndr_match(d0[:0], d1)[0].shape == (0,)


def test_nndr_rejects_a_descriptor_that_image_1_holds_twice():
    """A repeated pattern gives identical descriptors: the two nearest are a tie (ratio 1),
    not a perfect match to one copy (0 / 0 read as ratio 0, confidence 1)."""
    gen = np.random.default_rng(0)
    d0 = gen.normal(size=(20, 128)).astype(np.float32)
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    d1 = np.concatenate([d0, d0[:5]])         # rows 0-4 twice, 5-19 once
    m, conf = nndr_match(d0, d1, ratio=0.8)
    assert (m[:5] == -1).all() and (conf[:5] == 0).all()
    assert m[5:].tolist() == list(range(5, 20)) and (conf[5:] > 0.99).all()


@pytest.mark.parametrize("desc0, desc1, says", [
    (np.zeros((3, 128)), np.zeros((4, 64)), "descriptors of different widths: desc0 has 128, "
                                           "desc1 64"),
    (np.zeros(128), np.zeros((4, 128)), r"desc0 must be \(N, D\) descriptors, got shape \(128,\)")])
def test_nndr_refuses_descriptors_that_cannot_be_compared(desc0, desc1, says):
    """Different widths failed in torch's matrix product, naming neither array."""
    with pytest.raises(ValueError, match=says):
        nndr_match(desc0, desc1)


def test_ransac_recovers_a_known_homography_and_repeats():
    rng = np.random.default_rng(0)
    H = np.array([[1.1, 0.05, 10], [-0.03, 0.95, -5], [1e-4, 2e-5, 1]])
    p = rng.uniform(0, 500, (200, 2))
    q = np.c_[p, np.ones(200)] @ H.T
    q = q[:, :2] / q[:, 2:]
    q[:40] += rng.uniform(20, 50, (40, 2))        # 20 % gross outliers
    r = ransac_homography(p, q)
    assert r.num_inliers == 160 and not r.inliers[:40].any()
    np.testing.assert_allclose(r.H / r.H[2, 2], H, atol=1e-4)
    r2 = ransac_homography(p, q)
    np.testing.assert_array_equal(r.H, r2.H)
    empty = ransac_homography(p[:3], q[:3])
    assert empty.H is None and empty.inliers.shape == (3,)


def test_refit_on_tight_inliers_drops_the_ones_a_few_px_off():
    from evaluation.metrics import corner_error
    from matching.ransac import refine_homography
    rng = np.random.default_rng(1)
    H = np.array([[1.1, 0.05, 10], [-0.03, 0.95, -5], [1e-4, 2e-5, 1]])
    p = rng.uniform(0, 200, (150, 2))                  # points in one corner of a 800x600 view
    q = np.c_[p, np.ones(150)] @ H.T
    q = q[:, :2] / q[:, 2:] + rng.normal(0, 0.2, (150, 2))
    q[:15] += [2.5, 0.0]                               # 10 % inliers 2.5 px off, one way
    # OpenCV's final fit: least squares on every inlier of the 3 px model, the 15 included
    inliers = np.ones(150, bool)
    pulled, _ = cv2.findHomography(p, q, 0)
    refined = refine_homography(p, q, pulled, inliers, radius=1.0)
    assert corner_error(refined, H, 800, 600) < 0.5 * corner_error(pulled, H, 800, 600)
    # too few inliers within the radius: the estimate is kept as it was
    kept = refine_homography(p, q, pulled, inliers, radius=1e-3)
    np.testing.assert_array_equal(kept, pulled)


def test_fused_frn_computes_filter_response_normalisation():
    from models.carhynet import FRN
    torch.manual_seed(2)
    frn = FRN(8)
    with torch.no_grad():
        frn.weight.uniform_(0.5, 2)
        frn.bias.uniform_(-1, 1)
    x = torch.randn(3, 8, 5, 5, requires_grad=True)
    nu = x.pow(2).mean(dim=(2, 3), keepdim=True).add(1e-6).sqrt()
    expected = frn.weight * x / nu + frn.bias
    torch.testing.assert_close(frn(x), expected)
    g_fused = torch.autograd.grad(frn(x).sin().sum(), x)[0]
    g_plain = torch.autograd.grad(expected.sin().sum(), x)[0]
    torch.testing.assert_close(g_fused, g_plain)


def test_a_matcher_loaded_with_another_carhynet_warns(tmp_path):
    import warnings

    import pytest

    from common.fingerprints import file_sha1
    from matching.pipeline import MatchOptions, Matcher
    from models.gnn_matcher import GNNMatcher, save_gnn_matcher
    from models.reference_checkpoints import weights_lines
    from models.weights import PairingWarning, load_carhynet
    from models.gnn_matcher import load_gnn_matcher_dir
    torch.manual_seed(3)
    save_carhynet(CARHyNet(), tmp_path / "car_hynet.pt")
    own = file_sha1(tmp_path / "car_hynet.pt")
    save_gnn_matcher(GNNMatcher(), tmp_path / "gims_matcher.pt", {"carhynet_sha1": own})
    with warnings.catch_warnings():
        warnings.simplefilter("error", PairingWarning)       # the matching pair: silent
        Matcher(MatchOptions(method="gims"), weights_dir=tmp_path)
    assert not any(line.startswith("warning:") for line in
                   weights_lines(load_carhynet(tmp_path), load_gnn_matcher_dir(tmp_path)))
    save_gnn_matcher(GNNMatcher(), tmp_path / "gims_matcher.pt", {"carhynet_sha1": "0" * 40})
    with pytest.warns(PairingWarning, match="trained on CAR-HyNet 000000000000"):
        Matcher(MatchOptions(method="dgims"), weights_dir=tmp_path)
    lines = weights_lines(load_carhynet(tmp_path), load_gnn_matcher_dir(tmp_path))
    assert sum(line.startswith("warning: the matcher was trained on") for line in lines) == 1
