"""The learned pipeline's integration with known answers: kept-vertex numbering, thresholds that
belong to a Matcher, batch-size invariance of CAR-HyNet inference, the DGL fallback."""
import warnings

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from features.sift import Keypoints
from graph.types import Graph
from matching.pipeline import ImageFeatures, Matcher, MatchOptions, kept_to_keypoint_matches
from models.carhynet import CARHyNet, describe_patches
from models.gnn_matcher import GNNMatcher
from models.matcher_init import descriptor_preserving_init_


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _features(xy: np.ndarray, desc: np.ndarray, kept: np.ndarray,
              sizes: np.ndarray | None = None) -> ImageFeatures:
    n = len(xy)
    sizes = np.ones(n, np.float32) if sizes is None else sizes.astype(np.float32)
    kpts = Keypoints(xy.astype(np.float32), sizes, np.zeros(n, np.float32),
                     np.ones(n, np.float32), np.zeros(n, np.int32))
    edges = np.stack([kept[:-1], kept[1:]], axis=1).astype(np.int64)    # a path on kept vertices
    graph = Graph(num_points=n, kept=kept.astype(np.int64), edges=edges, builder="test")
    return ImageFeatures(kpts, desc.astype(np.float32), (640, 480), (1.0, 1.0), graph)


def test_matches_come_back_in_keypoint_numbering_when_vertices_are_removed():
    """Image 1 is a permutation of image 0; AGC-like removal keeps every other vertex of image 0
    and all but two of image 1. The descriptor matcher then finds exactly the true partners of
    the kept keypoints, reported as keypoint indices (not kept-vertex indices)."""
    rng = np.random.default_rng(0)
    n = 40
    xy0 = rng.uniform(0, 640, (n, 2))
    desc0 = F.normalize(torch.randn(n, 128, generator=torch.Generator().manual_seed(1)),
                        dim=1).numpy()
    perm = rng.permutation(n)                      # keypoint j of image 1 is keypoint perm[j] of 0
    xy1, desc1 = xy0[perm], desc0[perm]
    partner = np.argsort(perm)                     # partner[i]: where keypoint i went in image 1
    kept0 = np.arange(0, n, 2)
    removed1 = partner[[0, 2]]                     # the partners of keypoints 0 and 2 are gone
    kept1 = np.setdiff1d(np.arange(n), removed1)
    f0, f1 = _features(xy0, desc0, kept0), _features(xy1, desc1, kept1)
    gnn = descriptor_preserving_init_(GNNMatcher({"sage_backend": "torch"}))
    matcher = Matcher(MatchOptions(method="gims", match_threshold=0.0), carhynet=CARHyNet(),
                      gnn=gnn)
    matches, conf = matcher.raw_matches(f0, f1)
    both = kept0[~np.isin(partner[kept0], removed1)]         # partner kept on both sides
    np.testing.assert_array_equal(matches[both], partner[both])
    assert (conf[both] > 0.5).all()
    removed0 = np.setdiff1d(np.arange(n), kept0)
    assert (matches[removed0] == -1).all() and (conf[removed0] == 0).all()
    orphans = matches[[0, 2]]                  # their partners were removed: anything kept or -1
    assert np.isin(orphans[orphans >= 0], kept1).all()


def test_kept_to_keypoint_matches_by_hand():
    matches, conf = kept_to_keypoint_matches(np.array([1, -1, 0]), np.array([0.9, 0.0, 0.5]),
                                             np.array([0, 3, 4]), np.array([2, 5]), 6)
    np.testing.assert_array_equal(matches, [5, -1, -1, -1, 2, -1])
    np.testing.assert_allclose(conf, [0.9, 0, 0, 0, 0.5, 0])


def test_a_matcher_threshold_does_not_leak_into_another_matcher():
    gnn = descriptor_preserving_init_(GNNMatcher({"sage_backend": "torch"}))
    gnn.config.match_threshold = 0.2
    strict = Matcher(MatchOptions(method="gims", match_threshold=0.9), carhynet=CARHyNet(), gnn=gnn)
    default = Matcher(MatchOptions(method="gims"), carhynet=CARHyNet(), gnn=gnn)
    assert gnn.config.match_threshold == 0.2
    assert strict.match_threshold == 0.9 and default.match_threshold == 0.2
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 640, (30, 2))
    desc = F.normalize(torch.randn(30, 128, generator=torch.Generator().manual_seed(4)),
                       dim=1).numpy()
    noisy = F.normalize(torch.from_numpy(desc) + 0.3 * torch.randn(30, 128), dim=1).numpy()
    f0, f1 = _features(xy, desc, np.arange(30)), _features(xy, noisy, np.arange(30))
    loose = (default.raw_matches(f0, f1)[0] >= 0).sum()
    tight = (strict.raw_matches(f0, f1)[0] >= 0).sum()
    assert tight < loose                  # each Matcher applies its own threshold
    assert (default.raw_matches(f0, f1)[0] >= 0).sum() == loose


def test_the_size_dustbin_reads_the_kept_keypoints_sizes():
    """The pipeline hands the matcher the SIFT sizes of the kept vertices: with the size dustbin
    on (the weights' config, or MatchOptions.size_dustbin), exactly the large keypoints' matches
    go; off, every match is kept."""
    rng = np.random.default_rng(5)
    n = 30
    xy = rng.uniform(0, 640, (n, 2))
    desc = F.normalize(torch.randn(n, 128, generator=torch.Generator().manual_seed(6)),
                       dim=1).numpy()
    sizes = np.where(np.arange(n) % 3 == 0, 40.0, 4.0)          # every third one is large
    kept = np.arange(1, n)                                       # vertex 0 removed
    f0, f1 = _features(xy, desc, kept, sizes), _features(xy, desc, kept, sizes)
    gnn = descriptor_preserving_init_(GNNMatcher({"sage_backend": "torch",
                                                  "size_dustbin": [20.0, 8.0]}))
    own = Matcher(MatchOptions(method="gims", match_threshold=0.02), carhynet=CARHyNet(), gnn=gnn)
    off = Matcher(MatchOptions(method="gims", match_threshold=0.02, size_dustbin=(0.0, 8.0)),
                  carhynet=CARHyNet(), gnn=gnn)
    matched = own.raw_matches(f0, f1)[0] >= 0
    np.testing.assert_array_equal(matched, (sizes < 8) & np.isin(np.arange(n), kept))
    np.testing.assert_array_equal(off.raw_matches(f0, f1)[0][kept], kept)
    assert tuple(gnn.config.size_dustbin) == (20.0, 8.0)        # the option did not leak
    with pytest.raises(ValueError, match="slope >= 0"):
        MatchOptions(method="gims", size_dustbin=(-1.0, 8.0)).validate()


@pytest.mark.parametrize("batch_size", [1, 7, 128])
def test_descriptor_inference_does_not_depend_on_the_batch_size(batch_size):
    torch.manual_seed(0)
    net = CARHyNet().eval()
    patches = np.random.default_rng(0).random((300, 3, 32, 32), dtype=np.float32)
    whole = describe_patches(net, patches, batch_size=300)
    parts = describe_patches(net, patches, batch_size=batch_size)
    assert parts.shape == (300, 128)
    np.testing.assert_allclose(parts, whole, atol=1e-5)


def test_a_broken_dgl_install_falls_back_to_the_torch_sage(monkeypatch):
    import builtins
    from models import sage
    real_import = builtins.__import__

    def broken_import(name, *args, **kwargs):       # like a DGL wheel built for another torch
        if name == "dgl" or name.startswith("dgl."):
            raise OSError("libdgl.so: undefined symbol: _ZN3c104impl")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(sage, "_DGL_IMPORT", {})
    monkeypatch.setattr(builtins, "__import__", broken_import)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        encoder = sage.GraphSAGEEncoder(backend="auto")
    assert isinstance(encoder.layers[0], sage.TorchSAGEConv)
    assert any("does not import" in str(w.message) for w in caught)
    with pytest.raises(ImportError, match="does not import"):
        sage.GraphSAGEEncoder(backend="dgl")


def test_refit_after_ransac_keeps_the_inliers_and_moves_only_h():
    import cv2
    from evaluation.sets import sample_image
    img = cv2.resize(sample_image("astronaut"), (320, 240), interpolation=cv2.INTER_AREA)
    H = np.array([[0.95, 0.08, 12.0], [-0.05, 1.02, 6.0], [1e-4, 0.0, 1.0]])
    warped = cv2.warpPerspective(img, H, (320, 240))
    plain = Matcher(MatchOptions(method="ssn", max_keypoints=300)).match(img, warped)
    refit = Matcher(MatchOptions(method="ssn", max_keypoints=300, refit_px=1.0)).match(img, warped)
    np.testing.assert_array_equal(plain.matches, refit.matches)
    np.testing.assert_array_equal(plain.inliers, refit.inliers)    # RANSAC's set, unchanged
    assert refit.H is not None and np.isfinite(refit.H).all()
    assert not np.allclose(plain.H, refit.H, rtol=0, atol=1e-12)


def test_refine_moves_the_image1_ends_of_matches_and_runs_ransac_again():
    import cv2
    from evaluation.metrics import corner_error
    from evaluation.sets import sample_image
    from matching.refinement import REFINE_SEARCH
    img = cv2.resize(sample_image("astronaut"), (320, 240), interpolation=cv2.INTER_AREA)
    H = np.array([[0.95, 0.08, 12.0], [-0.05, 1.02, 6.0], [1e-4, 0.0, 1.0]])
    warped = cv2.warpPerspective(img, H, (320, 240))
    plain = Matcher(MatchOptions(method="ssn", max_keypoints=300)).match(img, warped)
    refined = Matcher(MatchOptions(method="ssn", max_keypoints=300, refine=True)).match(img, warped)
    np.testing.assert_array_equal(plain.matches, refined.matches)   # the matcher's output is kept
    assert plain.refined1 is None and "refined1" not in plain.arrays()
    ends = refined.endpoints1
    matched = refined.matches >= 0
    assert np.isnan(ends[~matched]).all() and np.isfinite(ends[matched]).all()
    np.testing.assert_array_equal(plain.endpoints1[matched],
                                  plain.keypoints1[plain.matches[matched]])
    shift = np.linalg.norm(ends[matched] - plain.endpoints1[matched], axis=1)
    assert (shift > 0).mean() > 0.5 and shift.max() < REFINE_SEARCH * 2 ** 0.5 + 1.0
    moved = np.zeros(len(matched), bool)
    moved[np.flatnonzero(matched)[shift > 0]] = True
    assert refined.inliers.any() and not (refined.inliers & ~moved).any()   # only they vote
    assert "refinement" in refined.timings and "refined1" in refined.arrays()
    # an exact synthetic warp leaves SIFT little to get wrong: both fits are within a fraction
    # of a pixel (the gain on imprecise matches is tests/test_refinement.py's)
    assert max(corner_error(r.H, H, 320, 240) for r in (plain, refined)) < 0.5


def test_refine_on_features_without_their_images_is_a_clear_error():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 300, (30, 2))
    desc = F.normalize(torch.randn(30, 128, generator=torch.Generator().manual_seed(0)), dim=1)
    f = _features(xy, desc.numpy(), np.arange(30))
    matcher = Matcher(MatchOptions(method="ssn", refine=True))
    with pytest.raises(ValueError, match="refine needs the images"):
        matcher.verify(f, f, np.arange(30), np.ones(30, np.float32))


def test_ransac_on_the_voting_matches_only():
    from matching.pipeline import ransac_on
    from matching.ransac import ransac_homography
    rng = np.random.default_rng(4)
    p0 = rng.uniform(0, 300, (40, 2))
    p1 = p0 + np.array([5.0, -3.0])
    p1[30:] = rng.uniform(0, 300, (10, 2))                          # ten wrong matches
    votes = np.arange(40) < 30
    got = ransac_on(p0, p1, votes, 3.0)
    alone = ransac_homography(p0[:30], p1[:30], 3.0)
    np.testing.assert_allclose(got.H, alone.H)
    assert got.inliers[:30].all() and not got.inliers[30:].any()


def test_features_described_once_match_as_a_pair_does(warped_pair):
    """The Python API's reuse of one image's features (features() with its defaults, then
    match_features) gives what match() gives for the pair."""
    image0, image1, _ = warped_pair
    matcher = Matcher(MatchOptions(method="ssn", max_keypoints=300))
    reference = matcher.features(image0)
    reused = matcher.match_features(reference, matcher.features(image1))
    whole = matcher.match(image0, image1)
    assert reused.num_matches > 50
    assert np.array_equal(reused.matches, whole.matches)
    assert np.allclose(reused.H, whole.H)


def test_features_of_another_matcher_are_used_refused_or_given_this_matchers_graph(warped_pair):
    """scn's features serve gims (the graph is built for it, and the result reports that graph);
    a graph of other settings is rebuilt; SIFT descriptors for a CAR-HyNet method, or the
    reverse, are refused by name (they were matched as if they were the other kind)."""
    image0, image1, _ = warped_pair
    torch.manual_seed(0)
    carhynet = CARHyNet().eval()
    gnn = descriptor_preserving_init_(GNNMatcher({"sage_backend": "torch"})).eval()
    opts = dict(max_keypoints=200)
    made = {m: Matcher(MatchOptions(method=m, **opts), carhynet=carhynet, gnn=gnn)
            for m in ("ssn", "scn", "dgims")}
    gims = Matcher(MatchOptions(method="gims", beta=25.0, **opts), carhynet=carhynet, gnn=gnn)
    own = gims.match(image0, image1)
    for other in ("scn", "dgims"):
        f0, f1 = made[other].features(image0), made[other].features(image1)
        result = gims.match_features(f0, f1)
        assert np.array_equal(result.matches, own.matches)
        assert np.array_equal(result.graph0.kept, own.graph0.kept)
        assert "graph" in result.timings
    for maker, user in (("ssn", gims), ("ssn", made["scn"]), ("scn", made["ssn"])):
        f = made[maker].features(image0)
        with pytest.raises(ValueError, match="image0: its features hold .* descriptors, and "
                                             f"method {user.opts.method} matches"):
            user.match_features(f, f)


def test_points_matched_at_another_size_come_back_to_the_input_pixel_centres():
    """Image 1 is image 0 upscaled 3x by cv2.resize, matched at image 0's size: in input pixels
    a point x of image 0 lies at 3 (x + 0.5) - 0.5 in image 1. Mapped back by the plain 3x
    every match was off by 1 px in x and y, and the homography with it."""
    import cv2
    from datasets.homographies import scaling_matrix
    from evaluation.sets import sample_image
    img = cv2.resize(sample_image("astronaut"), (320, 240), interpolation=cv2.INTER_AREA)
    big = cv2.resize(img, (960, 720), interpolation=cv2.INTER_LINEAR)
    result = Matcher(MatchOptions(method="ssn", max_keypoints=400, resize=(320, 240))).match(
        img, big)
    truth = scaling_matrix((3.0, 3.0))
    inliers = np.flatnonzero(result.inliers)
    assert len(inliers) > 50
    pts0 = result.keypoints0[inliers].astype(np.float64)
    pts1 = result.keypoints1[result.matches[inliers]]
    projected = cv2.perspectiveTransform(pts0[None], truth)[0]
    offset = (pts1 - projected).mean(axis=0)
    assert np.abs(offset).max() < 0.2, offset                  # 1.0 before
    assert np.allclose(result.H[:2, 2], truth[:2, 2], atol=0.3), result.H


def test_a_matcher_keeps_its_own_copy_of_the_options(warped_pair):
    """The options object a Matcher was made from, edited or reused for a cheaper Matcher, does
    not change it: the first matcher found 100 keypoints after opts.max_keypoints = 100."""
    image0, _, _ = warped_pair
    opts = MatchOptions(method="ssn", max_keypoints=300)
    full = Matcher(opts)
    opts.max_keypoints = 100
    cheap = Matcher(opts)
    assert len(full.features(image0).kpts) == 300
    assert len(cheap.features(image0).kpts) == 100


def test_features_masked_after_their_graph_was_built_get_a_graph_that_fits(warped_pair):
    """Keypoints removed with dataclasses.replace left the graph of all of them: an IndexError,
    or a wrong graph when the removed points were ones AGC had dropped. A Matcher's graph is
    rebuilt; a hand-made one that does not fit is refused."""
    from dataclasses import replace
    image0, image1, _ = warped_pair
    torch.manual_seed(0)
    matcher = Matcher(MatchOptions(method="dgims", max_keypoints=200), carhynet=CARHyNet().eval(),
                      gnn=descriptor_preserving_init_(GNNMatcher({"sage_backend": "torch"})))
    f0, f1 = matcher.features(image0), matcher.features(image1)
    keep = np.arange(0, len(f0.kpts), 2)
    masked = replace(f0, kpts=Keypoints(*(a[keep] for a in (
        f0.kpts.xy, f0.kpts.size, f0.kpts.angle, f0.kpts.response, f0.kpts.octave))),
        descriptors=f0.descriptors[keep])
    result = matcher.match_features(masked, f1)
    assert result.graph0.num_points == len(keep) and result.matches.shape == (len(keep),)
    assert np.array_equal(result.matches, matcher.match_features(
        matcher.with_graph(masked), f1).matches)
    with pytest.raises(ValueError, match=f"graph was built on {len(f0.kpts)} keypoints and "
                                         f"they hold {len(keep)}"):
        matcher.match_features(replace(masked, graph_settings=None), f1)


@pytest.mark.parametrize("method", ["ssn", "scn", "dgims", "gims"])
@pytest.mark.parametrize("break_it, says", [
    (lambda xy, d: (xy, d[:-10]), "descriptors of shape (30, 128) for 40 keypoints"),
    (lambda xy, d: (xy, np.where(np.arange(40)[:, None] == 3, np.nan, d)), "NaN or inf"),
    (lambda xy, d: (np.where(np.arange(40)[:, None] == 3, np.inf, xy), d), "NaN or inf"),
])
def test_hand_made_features_are_checked_alike_by_every_method(method, break_it, says):
    """Before: ssn/scn matched 30 descriptor rows for 40 keypoints (and NaN ones) silently,
    dgims raised an IndexError, gims one line."""
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 640, (40, 2))
    desc = F.normalize(torch.randn(40, 128, generator=torch.Generator().manual_seed(1)),
                       dim=1).numpy()
    good = _features(xy, desc, np.arange(40))
    bad_xy, bad_desc = break_it(xy, desc)
    bad = _features(bad_xy, bad_desc, np.arange(40))
    gnn = descriptor_preserving_init_(GNNMatcher({"sage_backend": "torch"}))
    matcher = Matcher(MatchOptions(method=method), carhynet=CARHyNet(), gnn=gnn)
    for f0, f1, name in ((bad, good, "image0"), (good, bad, "image1")):
        with pytest.raises(ValueError) as info:
            matcher.raw_matches(f0, f1)
        assert str(info.value).startswith(f"{name}: ") and says in str(info.value)


@pytest.mark.parametrize("size, working", [((2400, 1800), (1600, 1200)),
                                           ((2000, 70), (1829, 64)),    # short side kept at 64
                                           ((2000, 64), (2000, 64))])   # cannot shrink at all
def test_the_size_cap_keeps_the_aspect_ratio(size, working):
    """The 1600 px cap scales both sides alike (a 2000x64 strip was matched at 1600x64)."""
    from matching.pipeline import _working_image
    image = np.zeros((size[1], size[0], 3), np.uint8)
    notices = []
    out, scale = _working_image(image, MatchOptions(method="ssn"), notices, "image0")
    assert (out.shape[1], out.shape[0]) == working
    assert scale == pytest.approx((size[0] / working[0], size[1] / working[1]))
    assert abs(scale[0] / scale[1] - 1) < 0.01 and bool(notices) == (working != size)
