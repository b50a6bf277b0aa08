"""Two images in, matches out: the GIMS pipeline and its baselines behind one API.

Methods (the paper's Table "combination"):
  ssn    SIFT keypoints + SIFT descriptors + NNDR (0.8)
  scn    SIFT keypoints + CAR-HyNet descriptors + NNDR
  dgims  SIFT + CAR-HyNet + Delaunay graph + GNNMatcher
  gims   SIFT + CAR-HyNet + adaptive graph construction (AGC) + GNNMatcher
followed by RANSAC homography verification for every method.

Coordinates: images may be resized inside (``resize`` or the ``max_side`` cap); every output
coordinate and the homography are in the pixels of the images as they were passed in.
"""
from __future__ import annotations

import hashlib
import json
import time
import warnings
from dataclasses import asdict, dataclass, field, replace

import cv2
import numpy as np
import torch

from features.patches import extract_patches
from features.sift import DEFAULT_MAX_KEYPOINTS, Keypoints, create_sift, detect_sift, sift_descriptors
from graph.agc import ALPHA, BETA, THETA
from matching.cli import AGC_RANGES, device_error, is_whole_number
from matching.io import MAX_RESIZE, MAX_SIDE, MIN_SIDE, SIDE_RANGE, check_size, to_bgr_uint8
from matching.nndr import DEFAULT_RATIO, nndr_match
from matching.ransac import (DEFAULT_ESTIMATOR, RANSAC_SEED, RANSAC_THRESHOLD, RansacResult,
                             check_estimator, check_ransac_settings, ransac_homography,
                             refine_homography)
from matching.refinement import gray_intensities, refine_matches, voting_matches

METHODS = ("ssn", "scn", "dgims", "gims")
GRAPH_METHODS = {"gims": "agc", "dgims": "delaunay"}


@dataclass
class MatchOptions:
    method: str = "gims"
    max_keypoints: int = DEFAULT_MAX_KEYPOINTS
    # (W, H) to match at, like the paper's 800x600, or one int: the longer side's length
    # (SuperGlue's --resize N), up or down, the aspect kept
    resize: tuple[int, int] | int | None = None
    max_side: int = MAX_SIDE                    # larger inputs are downscaled (a notice); 0: none
    device: str = "cpu"
    ratio: float = DEFAULT_RATIO                # NNDR methods
    mutual: bool = False                        # NNDR methods: keep mutual nearest neighbours only
    beta: float = BETA                          # AGC radius in working-image px
    alpha: float = ALPHA                        # AGC percentile
    theta: int = THETA                          # AGC minimum component size
    match_threshold: float | None = None        # GNNMatcher; None = the weights' own setting
    size_dustbin: tuple[float, float] | None = None  # GNNMatcher (slope, from px); None: weights'
    initial_blur: bool = True                   # SIFT-consistent pyramid (reference: False)
    ransac_threshold: float = RANSAC_THRESHOLD
    estimator: str = DEFAULT_ESTIMATOR          # robust fit: matching.ransac.ESTIMATORS
    ransac_seed: int = RANSAC_SEED              # 0: RANSAC fits the matches as given (protocol)
    refit_px: float | None = None               # refit H on RANSAC's inliers within this many px
    refine: bool = False                        # sub-pixel fit of matched points, RANSAC again

    def validate(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        if self.max_keypoints is not None and not (is_whole_number(self.max_keypoints)
                                                   and self.max_keypoints >= 0):
            raise ValueError(f"max_keypoints must be an integer >= 0 (0 keeps all), got "
                             f"{self.max_keypoints!r}")
        if self.resize is not None and not (is_whole_number(self.resize)
                                            or (isinstance(self.resize, (tuple, list))
                                                and len(self.resize) == 2
                                                and all(is_whole_number(v)
                                                        for v in self.resize))):
            raise ValueError(f"resize must be (W, H) or the longer side, in whole px, got "
                             f"{self.resize!r}")
        if self.resize is not None and not all(SIDE_RANGE[0](v)
                                               for v in np.atleast_1d(self.resize)):
            raise ValueError(f"resize needs W and H (or the longer side) of {MIN_SIDE} to "
                             f"{MAX_RESIZE} px, got {self.resize!r}")
        if not 0 < self.ratio <= 1:
            raise ValueError("ratio must be in (0, 1]")
        problem = device_error("device", self.device)
        if problem:
            raise ValueError(problem)
        if self.max_side is not None and not (is_whole_number(self.max_side)
                                              and (self.max_side == 0
                                                   or self.max_side >= MIN_SIDE)):
            raise ValueError(f"max_side must be an integer >= {MIN_SIDE} px (0 or None: no cap), "
                             f"got {self.max_side!r}")
        check_estimator(self.estimator)
        check_ransac_settings(self.ransac_threshold, self.ransac_seed)
        if self.refit_px is not None and not self.refit_px > 0:
            raise ValueError("refit_px must be > 0 (or None: OpenCV's fit, the protocol)")
        if self.size_dustbin is not None:
            from models.gnn_matcher import check_size_dustbin
            check_size_dustbin(self.size_dustbin)
        check_agc_settings(self.beta, self.alpha, self.theta)
        if self.match_threshold is not None and not 0 <= self.match_threshold < 1:
            # a threshold of 1 or more keeps no match at all (the probabilities are below 1)
            raise ValueError("match_threshold must be in [0, 1)")


def check_agc_settings(beta: float, alpha: float, theta: int) -> None:
    """ValueError unless the AGC settings are in AGC_RANGES; evaluate.py holds its parameter
    grid to the same rule before it runs."""
    for name, value in (("beta", beta), ("alpha", alpha), ("theta", theta)):
        ok, what = AGC_RANGES[name]
        if not ok(value):
            raise ValueError(f"AGC's {name} must be {what}, got {value:g}")
    if not float(theta).is_integer():    # a component size (the CLI takes integers only)
        raise ValueError(f"AGC's theta must be a whole number of vertices, got {theta:g}")


def network_fingerprint(net) -> str | None:
    """First 12 hex digits of a sha1 over a network's parameters (an ONNX matcher's file);
    None for no network."""
    if net is None:
        return None
    digest = hashlib.sha1()
    if hasattr(net, "state_dict"):
        for name, tensor in sorted(net.state_dict().items()):
            tensor = tensor.detach().cpu()
            if tensor.dtype == torch.bfloat16:      # numpy has no bfloat16
                tensor = tensor.float()
            digest.update(name.encode())
            digest.update(tensor.contiguous().numpy().tobytes())
    else:
        with open(net.meta["source"], "rb") as f:
            digest.update(f.read())
    return digest.hexdigest()[:12]


def input_pixels(xy: np.ndarray, to_input: tuple[float, float]) -> np.ndarray:
    """(N, 2) working-frame points -> the input image's pixels (float32).

    cv2.resize aligns the images' pixel edges, so a working pixel centre x lies at
    (x + 0.5) * s - 0.5 in the input (datasets.homographies.scaling_matrix): the plain x * s
    put every point, and so the homography, 0.5 * (s - 1) px off (0.76 px for a 4032 px phone
    photograph under the 1,600 px cap).
    """
    xy = np.asarray(xy, np.float32)
    if tuple(to_input) == (1.0, 1.0):
        return xy.copy()             # matched as given: bit for bit, not through +0.5 - 0.5
    return (xy + 0.5) * np.asarray(to_input, np.float32) - 0.5


@dataclass
class ImageFeatures:
    """One image's keypoints and descriptors in the working frame (after any internal resize)."""

    kpts: Keypoints
    descriptors: np.ndarray          # (N,128) float32
    size: tuple[int, int]            # working (W, H)
    to_input: tuple[float, float]    # working -> input scale (see input_pixels)
    graph: object | None = None      # graph.types.Graph for gims / dgims
    gray: np.ndarray | None = None   # (H,W) float32 input image, kept when matches are refined
    # What made them (Matcher.features sets both; None: features made by hand, taken as given):
    descriptor: str | None = None    # "sift" or "carhynet"
    graph_settings: tuple | None = None  # the graph's (builder, params), as Matcher.graph_settings


@dataclass
class MatchResult:
    """keypoints0 (N,2) / keypoints1 (M,2) in input px; matches (N,) index into keypoints1 or -1;
    match_confidence (N,); H (3,3) image0->image1 in input px or None; inliers (N,) bool;
    refined1 (N,2) with ``refine``: the image-1 end of each match after the sub-pixel fit (NaN
    where unmatched), else None. ``endpoints1`` gives the matches' image-1 ends either way."""

    method: str
    keypoints0: np.ndarray
    keypoints1: np.ndarray
    matches: np.ndarray
    match_confidence: np.ndarray
    H: np.ndarray | None
    inliers: np.ndarray
    timings: dict = field(default_factory=dict)
    notices: list = field(default_factory=list)
    graph0: object | None = None
    graph1: object | None = None
    refined1: np.ndarray | None = None

    @property
    def endpoints1(self) -> np.ndarray:
        return match_endpoints(self.keypoints1, self.matches, self.refined1)

    @property
    def num_matches(self) -> int:
        return int((self.matches >= 0).sum())

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())

    def arrays(self) -> dict:
        """Everything worth saving, as plain arrays (for np.savez)."""
        out = dict(method=np.array(self.method), keypoints0=self.keypoints0.astype(np.float32),
                   keypoints1=self.keypoints1.astype(np.float32), matches=self.matches,
                   match_confidence=self.match_confidence.astype(np.float32),
                   homography=self.H if self.H is not None else np.full((3, 3), np.nan),
                   inliers=self.inliers)
        if self.refined1 is not None:
            out["refined1"] = self.refined1.astype(np.float32)
        for k, g in (("0", self.graph0), ("1", self.graph1)):
            if g is not None:
                out[f"edges{k}"] = g.edges
                out[f"kept{k}"] = g.kept
        return out


def _working_image(image: np.ndarray, opts: MatchOptions, notices: list, name: str):
    """Resize for matching; returns (image, (sx, sy) working->input scale)."""
    h, w = image.shape[:2]
    if isinstance(opts.resize, (tuple, list)):
        tw, th = opts.resize
    elif opts.resize is not None:
        tw, th = _longer_side_to(w, h, int(opts.resize))
    elif opts.max_side and max(w, h) > opts.max_side and min(w, h) > MIN_SIDE:
        tw, th = _longer_side_to(w, h, opts.max_side)
        notices.append(f"{name} is {w}x{h}: matched at {tw}x{th}, coordinates reported in "
                       f"{w}x{h} (the {opts.max_side} px cap; max_side=0, match.py --max_side 0, "
                       f"keeps the full size)")
    else:
        return image, (1.0, 1.0)
    if (tw, th) == (w, h):
        return image, (1.0, 1.0)
    interp = cv2.INTER_AREA if tw * th < w * h else cv2.INTER_LINEAR
    return cv2.resize(image, (tw, th), interpolation=interp), (w / tw, h / th)


def _longer_side_to(w: int, h: int, side: int) -> tuple[int, int]:
    """(W, H) of a w x h image scaled so that its longer side is ``side``: one scale for both
    sides (a 2000x64 strip was once matched at 1600x64, stretched), but never a short side under
    MIN_SIDE (a long strip stays longer than ``side`` instead) unless it was shorter already."""
    s = side / max(w, h)
    if min(w, h) >= MIN_SIDE:
        s = max(s, MIN_SIDE / min(w, h))
    return int(round(w * s)), int(round(h * s))


class Matcher:
    """Holds the networks a method needs, so that many pairs reuse them.

    carhynet / gnn: pass modules explicitly (tests build random ones); otherwise they are loaded
    from ``weights_dir`` (default: the repository's weights/), and a missing file is an error.
    feature_cache: optional object with ``load(image, settings) -> (Keypoints, descriptors) | None``
    and ``save(image, settings, kpts, descriptors)``, asked before detection + description of
    each (working) image; ``settings`` is ``descriptor_settings()``. The cache must also key on
    the CAR-HyNet weights it was built for.
    """

    def __init__(self, options: MatchOptions | None = None, carhynet=None, gnn=None,
                 weights_dir=None, feature_cache=None, trust_checkpoint: bool = False):
        # A copy: a caller who edits or reuses the options object (for a second, cheaper
        # Matcher, say) must not change this one behind its checks and resolved threshold.
        self.opts = replace(options) if options is not None else MatchOptions()
        # Optional store of per-image keypoints + descriptors (see ``descriptor_settings``);
        # evaluation/cache.py:FeatureCache is one. None computes everything every time.
        self.feature_cache = feature_cache
        self.opts.validate()
        self.sift = create_sift()
        self.carhynet = carhynet
        self.gnn = gnn
        method = self.opts.method
        # This project's files or the authors' released ones (models/weights.py says which
        # comes first); trust_checkpoint allows a full unpickle of a file the user trusts.
        if method != "ssn" and self.carhynet is None:
            from models.weights import load_carhynet
            self.carhynet = load_carhynet(weights_dir, self.opts.device, trust_checkpoint)
        if method in GRAPH_METHODS and self.gnn is None:
            from models.gnn_matcher import load_gnn_matcher_dir
            self.gnn = load_gnn_matcher_dir(weights_dir, self.opts.device, trust_checkpoint)
        if (carhynet is None or gnn is None) and self.gnn is not None:
            # Files loaded here: a matcher fitted to another car_hynet.pt is worth a warning.
            from models.weights import PairingWarning, pairing_warning
            mismatch = pairing_warning(self.carhynet, self.gnn)
            if mismatch:
                warnings.warn(mismatch, PairingWarning, stacklevel=2)
        for net in (self.carhynet, self.gnn):
            if net is not None:
                net.to(self.opts.device).eval()
        # This matcher's own threshold; the network's config (shared by other Matchers that
        # hold the same network) is never written.
        self.match_threshold = self.size_dustbin = None
        if self.gnn is not None:
            self.match_threshold = float(self.gnn.config.match_threshold
                                         if self.opts.match_threshold is None
                                         else self.opts.match_threshold)
            self.size_dustbin = tuple(float(v) for v in (
                self.gnn.config.size_dustbin if self.opts.size_dustbin is None
                else self.opts.size_dustbin))

    # --- per image -------------------------------------------------------------------------
    def features(self, image: np.ndarray, timings: dict | None = None,
                 notices: list | None = None, name: str = "image") -> ImageFeatures:
        """One image's keypoints, descriptors (and graph), to match against many others with
        ``match_features``; ``timings`` and ``notices`` collect the stages' seconds and any
        notice (a downscaled image, say)."""
        timings = {} if timings is None else timings
        notices = [] if notices is None else notices
        image = to_bgr_uint8(image, name)
        check_size(image, name)
        work, to_input = _working_image(image, self.opts, notices, name)
        cached = None
        if self.feature_cache is not None:
            cached = self.feature_cache.load(work, self.descriptor_settings())
        if cached is not None:  # no detection / patches / descriptors time is added
            kpts, desc = cached
        else:
            kpts, desc = self._describe(work, timings)
            if self.feature_cache is not None:
                self.feature_cache.save(work, self.descriptor_settings(), kpts, desc)
        feats = ImageFeatures(kpts, desc, (work.shape[1], work.shape[0]), to_input,
                              descriptor=self.descriptor_settings()["descriptor"])
        if self.opts.refine:   # refined at the input's resolution, not the working one
            feats.gray = gray_intensities(image)
        if self.opts.method in GRAPH_METHODS:
            t = time.perf_counter()
            feats.graph, feats.graph_settings = self._graph(feats), self.graph_settings()
            _add(timings, "graph", t)
        return feats

    def descriptor_settings(self) -> dict:
        """What the keypoints + descriptors of a working image depend on (besides its pixels
        and, for CAR-HyNet, the network weights)."""
        kind = "sift" if self.opts.method == "ssn" else "carhynet"
        out = dict(descriptor=kind, max_keypoints=self.opts.max_keypoints)
        if kind == "carhynet":
            out["initial_blur"] = self.opts.initial_blur
            if str(self.opts.device).split(":")[0] != "cpu":
                # patches cut by grid_sample, not OpenCV: up to 0.008 apart, so a cache must
                # keep them apart (CPU keys stay as they were)
                out["patch_sampler"] = "torch"
        return out

    def _describe(self, work: np.ndarray, timings: dict) -> tuple[Keypoints, np.ndarray]:
        t = time.perf_counter()
        kpts = detect_sift(work, self.opts.max_keypoints, self.sift)
        _add(timings, "detection", t)
        if self.opts.method == "ssn":
            t = time.perf_counter()
            desc = sift_descriptors(work, kpts, self.sift)
            _add(timings, "descriptors", t)
        else:
            desc = self._carhynet_descriptors(work, kpts, timings)
        return kpts, desc

    def _carhynet_descriptors(self, work, kpts, timings) -> np.ndarray:
        from models.carhynet import describe_patches
        t = time.perf_counter()
        patches = extract_patches(work, kpts, self.opts.initial_blur, self.opts.device)
        _add(timings, "patches", t)
        t = time.perf_counter()
        desc = describe_patches(self.carhynet, patches, self.opts.device)
        _add(timings, "descriptors", t)
        return desc

    def settings(self) -> dict:
        """What this matcher's results depend on besides the images (JSON-ready): its options
        but the device, the match threshold and dustbin it resolved, and its networks'
        fingerprints. match.py stores it in every .npz, so a rerun can tell results made with
        other settings from its own."""
        out = {k: v for k, v in asdict(self.opts).items() if k != "device"}
        out.update(match_threshold=self.match_threshold, size_dustbin=self.size_dustbin,
                   carhynet=network_fingerprint(self.carhynet),
                   gnn=network_fingerprint(self.gnn))
        return out

    def settings_json(self) -> str:
        """``settings()`` as one JSON string, keys sorted: the .npz files' ``settings``."""
        return json.dumps(self.settings(), sort_keys=True)

    def graph_settings(self) -> tuple:
        """(builder, its parameters) of this matcher's graph: ("agc", ((alpha, a), ...)) for
        gims, ("delaunay", ()) for dgims."""
        o = self.opts
        builder = GRAPH_METHODS[o.method]
        params = dict(beta=o.beta, alpha=o.alpha, theta=o.theta) if builder == "agc" else {}
        return builder, tuple(sorted(params.items()))

    def _graph(self, feats: ImageFeatures):
        from graph.builders import build_graph
        builder, params = self.graph_settings()
        return build_graph(builder, feats.kpts.xy, feats.descriptors, **dict(params))

    # --- per pair --------------------------------------------------------------------------
    def match(self, image0: np.ndarray, image1: np.ndarray) -> MatchResult:
        timings, notices = {}, []
        t0 = time.perf_counter()
        f0 = self.features(image0, timings, notices, "image0")
        f1 = self.features(image1, timings, notices, "image1")
        result = self.match_features(f0, f1, timings, notices)
        timings["total"] = time.perf_counter() - t0
        return result

    def match_features(self, f0: ImageFeatures, f1: ImageFeatures, timings: dict | None = None,
                       notices: list | None = None) -> MatchResult:
        """Matching + RANSAC on features from ``features()`` (adds 'matching' and 'ransac' to
        ``timings``; 'total' is left to the caller)."""
        timings = {} if timings is None else timings
        if self.opts.method in GRAPH_METHODS:   # the result reports the graphs matched on
            t = time.perf_counter()
            f0, f1 = self._with_own_graph(f0), self._with_own_graph(f1)
            _add(timings, "graph", t)
        t = time.perf_counter()
        matches, conf = self.raw_matches(f0, f1)
        _add(timings, "matching", t)
        return self.verify(f0, f1, matches, conf, timings, notices)

    def raw_matches(self, f0: ImageFeatures, f1: ImageFeatures) -> tuple[np.ndarray, np.ndarray]:
        """matches (N,) index into f1's keypoints or -1, confidence (N,), before RANSAC.

        Features of another Matcher are fine when their descriptors are this method's kind (a
        graph method builds its own graph on them when theirs is missing or of other
        settings); SIFT descriptors for a CAR-HyNet method, or the other way, are a ValueError.
        """
        self._check_descriptors(f0, "image0")
        self._check_descriptors(f1, "image1")
        if self.opts.method in GRAPH_METHODS:
            return self._gnn_match(f0, f1)
        return nndr_match(f0.descriptors, f1.descriptors, self.opts.ratio, self.opts.mutual)

    def verify(self, f0: ImageFeatures, f1: ImageFeatures, matches: np.ndarray,
               conf: np.ndarray, timings: dict | None = None,
               notices: list | None = None) -> MatchResult:
        """RANSAC homography on given matches; coordinates go back to input pixels."""
        timings = {} if timings is None else timings
        notices = [] if notices is None else notices
        k0, k1 = input_pixels(f0.kpts.xy, f0.to_input), input_pixels(f1.kpts.xy, f1.to_input)
        t = time.perf_counter()
        valid = np.flatnonzero(matches >= 0)
        pts0, pts1 = k0[valid], k1[matches[valid]]
        ransac = ransac_homography(pts0, pts1, self.opts.ransac_threshold,
                                   seed=self.opts.ransac_seed, estimator=self.opts.estimator)
        refined1 = None
        if self.opts.refine:
            _add(timings, "ransac", t)
            t = time.perf_counter()
            pts1, refined1, votes = self._refine(f0, f1, pts0, pts1, ransac.H, valid, len(k0))
            _add(timings, "refinement", t)
            t = time.perf_counter()
            ransac = ransac_on(pts0, pts1, votes, self.opts.ransac_threshold,
                               self.opts.estimator, self.opts.ransac_seed)
        if self.opts.refit_px is not None and ransac.H is not None:
            ransac.H = refine_homography(pts0, pts1, ransac.H, ransac.inliers,
                                         self.opts.refit_px)
        inliers = np.zeros(len(k0), bool)
        inliers[valid] = ransac.inliers
        _add(timings, "ransac", t)
        return MatchResult(self.opts.method, k0, k1, matches, conf, ransac.H, inliers, timings,
                           notices, f0.graph, f1.graph, refined1)

    @staticmethod
    def _refine(f0: ImageFeatures, f1: ImageFeatures, pts0: np.ndarray, pts1: np.ndarray,
                H: np.ndarray | None, valid: np.ndarray, n: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The K matches' image-1 points after the sub-pixel fit (K,2), the same as the (n,2)
        ``refined1`` of the result, and (K,) bool: the matches the second RANSAC may use.

        Only the refined matches vote when there are enough of them: a match whose patch found
        no fit is wrong or lies where the images say nothing precise, and would pull the fit
        the refinement is for (measured: weights/EXPERIMENTS.md, session 25). Without a first
        homography nothing moves and every match votes."""
        if f0.gray is None or f1.gray is None:
            raise ValueError("refine needs the images: run Matcher.match or features() with "
                             "refine set, not bare features")
        votes = np.ones(len(pts0), bool)
        if H is not None:
            refinement = refine_matches(f0.gray, f1.gray, pts0, pts1, H)
            pts1, votes = refinement.points1, voting_matches(refinement.moved)
        refined1 = np.full((n, 2), np.nan, np.float32)
        refined1[valid] = pts1
        return pts1, refined1, votes

    def _check_descriptors(self, feats: ImageFeatures, name: str) -> None:
        """Features built by hand, checked alike for every method (ssn matched 40 descriptor
        rows against 50 keypoints without a word, dgims raised an IndexError)."""
        desc, xy = np.asarray(feats.descriptors), np.asarray(feats.kpts.xy)
        if desc.ndim != 2 or len(desc) != len(xy):
            raise ValueError(f"{name}: descriptors of shape {desc.shape} for {len(xy)} "
                             f"keypoints: one row per keypoint")
        if not np.isfinite(desc).all() or not np.isfinite(xy).all():
            raise ValueError(f"{name}: its descriptors or keypoints hold NaN or inf")
        mine = self.descriptor_settings()["descriptor"]
        if feats.descriptor is not None and feats.descriptor != mine:
            raise ValueError(f"{name}: its features hold {feats.descriptor} descriptors, and "
                             f"method {self.opts.method} matches {mine} ones: make them with "
                             f"this Matcher's features()")

    def with_graph(self, feats: ImageFeatures) -> ImageFeatures:
        """The same features with this matcher's graph built on them (graph methods only)."""
        return replace(feats, graph=self._graph(feats), graph_settings=self.graph_settings())

    def _with_own_graph(self, feats: ImageFeatures) -> ImageFeatures:
        """``feats`` when its graph is this matcher's (or made by hand), else ``with_graph``.

        A graph built on another number of keypoints (features masked after ``features()``)
        is rebuilt when it is a Matcher's; a hand-made one is refused, as it cannot be."""
        graph = feats.graph
        if graph is not None and graph.num_points != len(feats.kpts):
            if feats.graph_settings is None:
                raise ValueError(f"the features' graph was built on {graph.num_points} "
                                 f"keypoints and they hold {len(feats.kpts)}: build it again "
                                 f"on these keypoints (or leave graph None)")
            return self.with_graph(feats)
        if graph is not None and feats.graph_settings in (None, self.graph_settings()):
            return feats
        return self.with_graph(feats)

    @torch.no_grad()
    def _gnn_match(self, f0: ImageFeatures, f1: ImageFeatures) -> tuple[np.ndarray, np.ndarray]:
        """GNNMatcher on the kept vertices; removed keypoints stay unmatched (-1)."""
        dev = self.opts.device
        g0, g1 = self._with_own_graph(f0).graph, self._with_own_graph(f1).graph
        data = {}
        for k, f, g in (("0", f0, g0), ("1", f1, g1)):
            data[f"keypoints{k}"] = torch.from_numpy(f.kpts.xy[g.kept]).float().to(dev)
            data[f"descriptors{k}"] = torch.from_numpy(f.descriptors[g.kept]).float().to(dev)
            data[f"edges{k}"] = torch.from_numpy(g.local_edges()).to(dev)
            data[f"image_size{k}"] = f.size
            data[f"sizes{k}"] = torch.from_numpy(f.kpts.size[g.kept]).float().to(dev)
        out = self.gnn(data, match_threshold=self.match_threshold, size_dustbin=self.size_dustbin)
        m_local = out["matches0"].cpu().numpy()
        c_local = out["matching_scores0"].float().cpu().numpy()
        return kept_to_keypoint_matches(m_local, c_local, g0.kept, g1.kept, len(f0.kpts))


def ransac_on(pts0: np.ndarray, pts1: np.ndarray, votes: np.ndarray, threshold: float,
              estimator: str = DEFAULT_ESTIMATOR, seed: int = RANSAC_SEED) -> RansacResult:
    """RANSAC on the voting matches only; inliers (K,) over all K matches (False for the rest)."""
    found = ransac_homography(pts0[votes], pts1[votes], threshold, seed=seed,
                              estimator=estimator)
    inliers = np.zeros(len(pts0), bool)
    inliers[np.flatnonzero(votes)] = found.inliers
    return RansacResult(found.H, inliers)


def match_endpoints(keypoints1: np.ndarray, matches: np.ndarray,
                    refined1: np.ndarray | None = None) -> np.ndarray:
    """(N,2) float64: the image-1 end of each image-0 keypoint's match, NaN where unmatched;
    ``refined1`` (N,2), the sub-pixel ends of a refined result, wins where given."""
    matches = np.asarray(matches)
    if refined1 is not None:
        return np.asarray(refined1, np.float64).reshape(-1, 2).copy()
    ends = np.full((len(matches), 2), np.nan)
    ok = matches >= 0
    ends[ok] = np.asarray(keypoints1, np.float64).reshape(-1, 2)[matches[ok]]
    return ends


def kept_to_keypoint_matches(m_local: np.ndarray, c_local: np.ndarray, kept0: np.ndarray,
                             kept1: np.ndarray, num_keypoints0: int
                             ) -> tuple[np.ndarray, np.ndarray]:
    """Matches between kept vertices -> matches between keypoints.

    m_local (K0,): partner among image 1's kept vertices or -1; c_local (K0,) confidence;
    kept0 (K0,) / kept1 (K1,): keypoint index of each kept vertex. Returns matches (N,) into
    image 1's keypoints or -1 and confidence (N,); removed keypoints stay unmatched.
    """
    matches = np.full(num_keypoints0, -1, np.int64)
    conf = np.zeros(num_keypoints0, np.float32)
    ok = m_local >= 0
    matches[kept0[ok]] = kept1[m_local[ok]]
    conf[kept0[ok]] = c_local[ok]
    return matches, conf


def _add(timings: dict, key: str, start: float) -> None:
    timings[key] = timings.get(key, 0.0) + time.perf_counter() - start


def match_pair(image0: np.ndarray, image1: np.ndarray, method: str = "gims", carhynet=None,
               gnn=None, weights_dir=None, **options) -> MatchResult:
    """One-shot API: ``match_pair(img0, img1, method='scn', max_keypoints=2048)``.

    Images: (H,W,3) BGR, (H,W,4) BGRA or (H,W) grey; uint8, uint16 or float in [0, 1]
    (``matching.io.to_bgr_uint8``). For many pairs build a ``Matcher`` once.
    """
    return Matcher(MatchOptions(method=method, **options), carhynet, gnn, weights_dir).match(
        image0, image1)
