"""Caches for evaluation runs: per-pair predictions and per-image features, as npz files.

Prediction cache: ``<cache>/predictions/<method>/<settings key>/<pair>-<pair digest>.npz``.
The settings key is the sha1 of everything a method's output depends on: the method, the
weights fingerprint (sha1 of the weight files, or of the state dict of networks passed in),
every MatchOptions field the method uses (max_keypoints, resize, AGC β/α/θ, NNDR ratio,
RANSAC threshold, device, …), the RANSAC iteration/confidence/seed constants and the SIFT
settings. The pair digest is the sha1 of the two images as the methods see them and of the
true H, so a changed pair list or image can never hit a stale file. Changing only the
protocol (AUC thresholds, minimum matches, correctness threshold) keeps every key: metrics
are recomputed from the cached predictions.

Feature cache: ``<cache>/features/<key[:2]>/<key>.npz`` holds one image's SIFT keypoints and
descriptors (SIFT or CAR-HyNet), keyed by the image's pixels, ``Matcher.descriptor_settings()``
and, for CAR-HyNet, the network fingerprint. scn, dgims and gims share the CAR-HyNet entries,
and a parameter sweep reuses them for every graph setting. A CAR-HyNet entry also holds that
fingerprint (field ``carhynet``): readers that walk the folder without the images (the
benchmarks) cannot recompute keys, and one image has one entry per network it was described by.

All writes are atomic (common.atomic_files.save_npz), so parallel workers and interrupted runs
never leave half-written files.
"""
from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import asdict
from pathlib import Path

import numpy as np

from features import sift as sift_mod
from common.fingerprints import array_digest, sha1_text
from features.sift import Keypoints
from matching import ransac as ransac_mod
from common.atomic_files import save_npz, save_text

PREDICTION_VERSION = 1   # bump when the pipeline's output changes for the same settings
FEATURE_VERSION = 1

# MatchOptions fields a method does not read (changing them must not invalidate its cache).
UNUSED_OPTIONS = {
    "ssn": {"beta", "alpha", "theta", "match_threshold", "size_dustbin", "initial_blur"},
    "scn": {"beta", "alpha", "theta", "match_threshold", "size_dustbin"},
    "dgims": {"beta", "alpha", "theta", "ratio", "mutual"},
    "gims": {"ratio", "mutual"},
}

def sift_settings() -> dict:
    return dict(contrast=sift_mod.SIFT_CONTRAST_THRESHOLD, edge=sift_mod.SIFT_EDGE_THRESHOLD,
                sigma=sift_mod.SIFT_SIGMA, layers=sift_mod.SIFT_LAYERS)


def prediction_settings(method: str, options, weights_fingerprint: str) -> dict:
    """Everything that determines a method's predictions, as a JSON-able dict."""
    opts = {k: v for k, v in asdict(options).items() if k not in UNUSED_OPTIONS[method]}
    opts["device"] = str(opts["device"]).split(":")[0]
    if opts.get("refit_px") is None:
        # Off (the protocol): left out, so predictions cached before the option keep their key.
        opts.pop("refit_px", None)
    if not opts.get("refine"):
        opts.pop("refine", None)   # off (the paper's pipeline): keys as before the option
    if opts.get("estimator") == ransac_mod.DEFAULT_ESTIMATOR:
        opts.pop("estimator", None)   # the protocol's RANSAC: keys as before the option
    # The seed goes where the key has always held it (ransac.seed), not among the options.
    seed = opts.pop("ransac_seed", ransac_mod.RANSAC_SEED)
    if opts.get("size_dustbin") is None:
        # The weights' own (their file's sha1 is in the key), as before the option existed.
        opts.pop("size_dustbin", None)
    return dict(version=PREDICTION_VERSION, method=method, weights=weights_fingerprint,
                options=opts, sift=sift_settings(),
                ransac=dict(iterations=ransac_mod.RANSAC_ITERATIONS,
                            confidence=ransac_mod.RANSAC_CONFIDENCE, seed=seed))


class PredictionCache:
    """Folder of per-pair npz predictions for one method and one settings dict.

    One file per pair (``evaluation.harness.prediction_arrays``), in input pixels:
        method () str; keypoints0 (N,2), keypoints1 (M,2) float32 (x, y);
        matches (N,) int64, index into keypoints1 or -1; match_confidence (N,) float32;
        homography (3,3) float64 image 0 -> 1, NaN when RANSAC found none; inliers (N,) bool;
        H_true (3,3) float64, the pair's true homography; size0, size1 (2,) = (W, H);
        timings () str, JSON of seconds per stage;
        refined1 (N,2) float32 (--refine only): the sub-pixel image-1 end of each match;
        edges0/1 (E,2) int64 and kept0/1 (K,) int64 (graph methods only): the graph's edges
        in keypoint indices and the keypoints it kept (graph.types.Graph).
    The benchmarks that read these files name the keys they need (e.g. PREDICTION_KEYS in
    benchmarks/match_offsets.py).
    """

    def __init__(self, root: str | Path, settings: dict):
        self.settings = settings
        self.key = sha1_text(json.dumps(settings, sort_keys=True))[:16]
        self.folder = Path(root) / "predictions" / settings["method"] / self.key

    def path(self, pair_stem: str, pair_digest: str) -> Path:
        return self.folder / f"{pair_stem}-{pair_digest[:16]}.npz"

    def write_settings(self) -> None:
        """settings.json beside the predictions, to tell what a key stands for."""
        self.folder.mkdir(parents=True, exist_ok=True)
        target = self.folder / "settings.json"
        if not target.is_file():     # whole or not at all: a cut one was never rewritten
            save_text(target, json.dumps(self.settings, indent=2, sort_keys=True))


def load_npz(path: Path) -> dict | None:
    """All arrays of an npz file, or None when it is missing or unreadable."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error):  # cut or corrupt
        return None


class FeatureCache:
    """Per-image keypoints + descriptors (the ``feature_cache`` hook of matching.Matcher)."""

    def __init__(self, root: str | Path, carhynet_fingerprint: str | None = None):
        self.folder = Path(root) / "features"
        self.carhynet_fingerprint = carhynet_fingerprint
        self.hits = 0
        self.misses = 0

    def key(self, image: np.ndarray, settings: dict) -> str:
        parts = dict(settings, version=FEATURE_VERSION, sift=sift_settings(),
                     image=array_digest(image))
        if settings.get("descriptor") == "carhynet":
            if not self.carhynet_fingerprint:
                raise ValueError("a CAR-HyNet feature cache needs the network fingerprint")
            parts["carhynet"] = self.carhynet_fingerprint
        return sha1_text(json.dumps(parts, sort_keys=True))

    def _path(self, key: str) -> Path:
        return self.folder / key[:2] / f"{key}.npz"

    def load(self, image: np.ndarray, settings: dict) -> tuple[Keypoints, np.ndarray] | None:
        z = load_npz(self._path(self.key(image, settings)))
        if z is None:
            self.misses += 1
            return None
        self.hits += 1
        kpts = Keypoints(z["xy"], z["size"], z["angle"], z["response"], z["octave"])
        if settings.get("descriptor") == "carhynet" and "carhynet" not in z:
            # Written before entries held their network: the key proves which one it was.
            # Best effort: a read-only cache still serves the entry (the benchmarks that need
            # the stamp then say it is missing).
            try:
                self.save(image, settings, kpts, z["descriptors"])
            except OSError:
                pass
        return kpts, z["descriptors"]

    def save(self, image: np.ndarray, settings: dict, kpts: Keypoints,
             descriptors: np.ndarray) -> None:
        stamp = {}
        if settings.get("descriptor") == "carhynet":
            stamp["carhynet"] = np.array(self.carhynet_fingerprint)
        save_npz(self._path(self.key(image, settings)), xy=kpts.xy, size=kpts.size,
                 angle=kpts.angle, response=kpts.response, octave=kpts.octave,
                 descriptors=descriptors, **stamp)
