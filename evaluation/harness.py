"""One implementation of the evaluation protocol, used by every method.

Stage 1, predictions: every (method, pair) task loads the pair, looks up the prediction cache
(evaluation/cache.py) and otherwise runs ``matching.Matcher`` and stores the result. Tasks run
in this process (``workers=1``) or in a spawn pool of worker processes, with a tqdm bar.

Stage 2, protocol: each prediction becomes a ``PairRecord`` under a ``Protocol`` (SPEC
"Evaluation protocol"):

* the homography estimate is the pipeline's seeded estimator (the protocol's: OpenCV RANSAC,
  3 px; ``--estimator`` / ``--ransac_threshold`` choose others); the error is the mean
  distance of the 4 image corners warped by the estimate and by the true H;
* a pair is a failure when RANSAC gives no H or there are fewer than ``min_matches`` matches
  (the reference's --min_matches 12); failures count as infinite error (ours) or are dropped
  (the reference's convention) — both are reported;
* match number = RANSAC inliers (the paper's MN, AMN = mean over pairs); GT-correct = predicted
  matches whose reprojection under the true H is closer than ``correct_threshold`` (3 px).

Changing the protocol recomputes stage 2 only: the predictions come from the cache.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
from dataclasses import asdict, dataclass, field, replace
from itertools import product
from pathlib import Path

import numpy as np

from common.interrupt import interrupts_deferred
from datasets.errors import DatasetError
from datasets.ground_truth import correct_ends, gt_matches
from common.fingerprints import array_digest, file_sha1, state_fingerprint
from evaluation.cache import FeatureCache, PredictionCache, load_npz, prediction_settings
from evaluation.metrics import (AUC_THRESHOLDS, auc_table, average_match_number, corner_error,
                                paired_auc_difference)
from evaluation.sets import PairSpec
from common.atomic_files import save_npz
from matching.pipeline import GRAPH_METHODS, METHODS, MatchOptions, Matcher, match_endpoints
from models.weights import WeightsNotFoundError, resolve_weight_file

PROTOCOL_MIN_MATCHES = 12          # the reference's --min_matches
CORRECT_THRESHOLD = 3.0   # px, GT-correct matches

# networks each method needs (in-process names = models/weights.py WEIGHT_FILES kinds)
NEEDS = {"ssn": (), "scn": ("carhynet",), "dgims": ("carhynet", "gnn"),
         "gims": ("carhynet", "gnn")}

COARSE_GRID = dict(beta=(10, 15, 20, 30), alpha=(0, 2, 5, 10), theta=(0, 3, 7, 10))
FULL_GRID = dict(beta=tuple(range(10, 31)), alpha=tuple(range(0, 11)), theta=tuple(range(0, 11)))


@dataclass(frozen=True)
class Protocol:
    thresholds: tuple[float, ...] = AUC_THRESHOLDS
    min_matches: int = PROTOCOL_MIN_MATCHES
    correct_threshold: float = CORRECT_THRESHOLD


@dataclass
class MethodSpec:
    """A method that can run: its weights fingerprint and, optionally, in-process networks."""

    name: str
    weights_fingerprint: str = ""
    carhynet_fingerprint: str | None = None
    weights_dir: str | None = None
    nets: dict | None = None          # {"carhynet": module, "gnn": module}; else from files
    trust_checkpoint: bool = False    # full unpickle of weight files the safe loader refuses


def weight_file_fingerprint(net: str, weights_dir=None) -> str:
    """How a method's spec names a weight file ("file:<sha1>"); the CAR-HyNet one is also the
    stamp of its feature-cache entries. WeightsNotFoundError when the file is missing."""
    return "file:" + file_sha1(resolve_weight_file(net, weights_dir).path)


def resolve_methods(names, weights_dir=None, nets: dict | None = None,
                    trust_checkpoint: bool = False
                    ) -> tuple[list[MethodSpec], dict[str, str]]:
    """Split methods into runnable specs and skipped ones ({method: reason}).

    A network in ``nets`` is used as given (fingerprint: its state dict); otherwise its weight
    file must exist (fingerprint: the file's sha1): this project's, else the authors' released
    one (models/weights.py:resolve_weight_file).
    """
    specs, skipped = [], {}
    nets = nets or {}
    for name in names:
        if name not in METHODS:
            raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
        prints, given = {}, {}
        try:
            for net in NEEDS[name]:
                if nets.get(net) is not None:
                    given[net] = nets[net]
                    prints[net] = "state:" + state_fingerprint(nets[net])
                else:
                    prints[net] = weight_file_fingerprint(net, weights_dir)
        except WeightsNotFoundError as exc:
            skipped[name] = str(exc)
            continue
        specs.append(MethodSpec(name, "+".join(f"{k}={v}" for k, v in sorted(prints.items())),
                                prints.get("carhynet"),
                                str(weights_dir) if weights_dir else None, given or None,
                                trust_checkpoint))
    return specs, skipped


@dataclass
class PairRecord:
    """One method on one pair, under one protocol."""

    pair: str
    method: str
    scene: str = ""
    k: int = 0
    keypoints0: int = 0
    keypoints1: int = 0
    kept0: int = 0                 # graph vertices left after AGC (= keypoints otherwise)
    kept1: int = 0
    matches: int = 0
    inliers: int = 0
    correct: int = 0
    gt_pairs: int = 0              # image-0 keypoints with a true partner (mutual NN < 3 px)
    recalled: int = 0              # of them, those given a GT-correct match
    corner_error: float = float("inf")
    failed: bool = True
    timings: dict = field(default_factory=dict)
    cached: bool = False
    feature_hits: int = 0
    error: str = ""
    path: str = ""

    @property
    def time_total(self) -> float:
        return float(self.timings.get("total", float("nan")))


def prediction_arrays(result, H_true: np.ndarray, shape0, shape1) -> dict:
    """What the cache keeps of a MatchResult, plus what the protocol needs of the pair (the
    keys: evaluation.cache.PredictionCache). shape0, shape1: the images' ``.shape`` (H, W, C),
    stored as size0 / size1 = (W, H)."""
    out = result.arrays()
    out.update(H_true=np.asarray(H_true, np.float64),
               size0=np.array([shape0[1], shape0[0]]), size1=np.array([shape1[1], shape1[0]]),
               timings=np.array(json.dumps(result.timings)))
    return out


def evaluate_prediction(z: dict, pair: PairSpec, method: str, protocol: Protocol) -> PairRecord:
    """Stage 2: the protocol's numbers for one cached prediction."""
    k0, k1, matches = z["keypoints0"], z["keypoints1"], z["matches"]
    H_est = z["homography"]
    H_est = None if not np.isfinite(H_est).all() else H_est
    n_matches = int((matches >= 0).sum())
    failed = H_est is None or n_matches < protocol.min_matches
    w0, h0 = (int(v) for v in z["size0"])
    err = float("inf") if failed else corner_error(H_est, z["H_true"], w0, h0)
    # GT-correct judges the matches' image-1 ends as output: the sub-pixel ones when refined.
    correct = correct_ends(k0, match_endpoints(k1, matches, z.get("refined1")), z["H_true"],
                           protocol.correct_threshold)
    # Recall: of the image-0 keypoints that have a true partner, the share given a GT-correct
    # match (to the partner or to another detection within the radius, e.g. SIFT's duplicate
    # of the same point at another orientation).
    gt0, _ = gt_matches(k0, k1, z["H_true"], tuple(int(v) for v in z["size1"]), (w0, h0),
                        protocol.correct_threshold)
    has_partner = gt0 >= 0
    kept0 = len(z["kept0"]) if "kept0" in z else len(k0)
    kept1 = len(z["kept1"]) if "kept1" in z else len(k1)
    return PairRecord(pair.name, method, pair.scene, pair.k, len(k0), len(k1), kept0, kept1,
                      n_matches, int(z["inliers"].sum()), int(correct.sum()),
                      int(has_partner.sum()), int((correct & has_partner).sum()), err,
                      failed or not np.isfinite(err), json.loads(str(z["timings"])))


# --- stage 1: predictions, in this process or in workers -------------------------------------
_WORKER: dict = {}


def _init_worker(spec: MethodSpec, cache_root: str, protocol: Protocol, overwrite: bool,
                 threads: int | None = None) -> None:
    if threads:
        import cv2
        import torch
        torch.set_num_threads(threads)
        cv2.setNumThreads(threads)
    _WORKER.clear()
    _WORKER.update(spec=spec, cache_root=cache_root, protocol=protocol, overwrite=overwrite,
                   nets={}, matchers={},
                   features=FeatureCache(cache_root, spec.carhynet_fingerprint))


def load_networks(spec: MethodSpec, device: str = "cpu"):
    """(carhynet, gnn) a method needs (None where it needs none): given, or from its files."""
    from models.gnn_matcher import load_gnn_matcher_dir
    from models.weights import load_carhynet
    given = spec.nets or {}
    carhynet = gnn = None
    if spec.name != "ssn":
        carhynet = given.get("carhynet") or load_carhynet(spec.weights_dir, device,
                                                          spec.trust_checkpoint)
    if spec.name in GRAPH_METHODS:
        gnn = given.get("gnn") or load_gnn_matcher_dir(spec.weights_dir, device,
                                                       spec.trust_checkpoint)
    return carhynet, gnn


def check_weights(specs: list[MethodSpec]) -> tuple[object, object]:
    """Load, once and on the CPU, every weight file the specs read (networks given in-process
    are skipped): a bad file then stops the run before any pair with its one-line error.
    Returns (carhynet, gnn) as loaded (None where no spec reads that file), whose ``meta``
    says what they are."""
    from models.gnn_matcher import load_gnn_matcher_dir
    from models.weights import load_carhynet
    carhynet = gnn = None
    for spec in specs:
        given = spec.nets or {}
        if carhynet is None and spec.name != "ssn" and given.get("carhynet") is None:
            carhynet = load_carhynet(spec.weights_dir, "cpu", spec.trust_checkpoint)
        if gnn is None and spec.name in GRAPH_METHODS and given.get("gnn") is None:
            gnn = load_gnn_matcher_dir(spec.weights_dir, "cpu", spec.trust_checkpoint)
    return carhynet, gnn


def _networks(device: str):
    """load_networks for the worker's method, once per process and device."""
    if device not in _WORKER["nets"]:
        _WORKER["nets"][device] = load_networks(_WORKER["spec"], device)
    return _WORKER["nets"][device]


def _matcher(options: MatchOptions) -> Matcher:
    key = json.dumps(asdict(options), sort_keys=True)
    if key not in _WORKER["matchers"]:
        carhynet, gnn = _networks(options.device)
        _WORKER["matchers"][key] = Matcher(options, carhynet, gnn, _WORKER["spec"].weights_dir,
                                           feature_cache=_WORKER["features"])
    return _WORKER["matchers"][key]


def _predict(task: tuple[PairSpec, MatchOptions]) -> PairRecord:
    """One (pair, options) task of the method the worker was set up for."""
    pair, options = task
    spec, protocol = _WORKER["spec"], _WORKER["protocol"]
    try:
        image0, image1, H = pair.load()
        settings = prediction_settings(spec.name, options, spec.weights_fingerprint)
        cache = PredictionCache(_WORKER["cache_root"], settings)
        path = cache.path(pair.file_stem, array_digest(image0, image1, H))
        z = None if _WORKER["overwrite"] else load_npz(path)
        cached = z is not None
        hits = _WORKER["features"].hits
        if z is None:
            result = _matcher(options).match(image0, image1)
            z = prediction_arrays(result, H, image0.shape, image1.shape)
            cache.write_settings()
            save_npz(path, **z)
        record = evaluate_prediction(z, pair, spec.name, protocol)
        return replace(record, cached=cached, feature_hits=_WORKER["features"].hits - hits,
                       path=str(path))
    except Exception as exc:  # noqa: BLE001 - recorded as an *error*, never as a failed pair
        # A pair whose method raised is not a RANSAC failure: it is kept apart (``error``),
        # left out of every AUC, and evaluate.py stops non-zero on it unless --keep_going.
        return PairRecord(pair.name, spec.name, pair.scene, pair.k,
                          error=f"{type(exc).__name__}: {exc}")


def run_tasks(spec: MethodSpec, tasks: list[tuple[PairSpec, MatchOptions]], cache_root,
              protocol: Protocol = Protocol(), workers: int = 1, overwrite: bool = False,
              desc: str | None = None, progress: bool = True) -> list[PairRecord]:
    """Run (pair, options) tasks for one method; records come back in task order."""
    from tqdm import tqdm
    bar = dict(total=len(tasks), desc=desc or spec.name, disable=not progress, unit="pair")
    args = (spec, str(cache_root), protocol, overwrite)
    if workers <= 1 or len(tasks) <= 1:
        _init_worker(*args)
        return [_predict(t) for t in tqdm(tasks, **bar)]
    threads = max(1, (os.cpu_count() or 1) // workers)
    with start_pool(workers, _init_worker, args + (threads,)) as pool:
        return list(tqdm(pool.imap(_predict, tasks), **bar))


def start_pool(workers: int, initializer, initargs: tuple):
    """A spawn Pool, started whole: a Ctrl-C or SIGTERM during the start is acted on once it
    is up (the pool is stopped and KeyboardInterrupt raised), not in the middle of handing a
    worker its start-up data, which left that worker printing its own traceback."""
    with interrupts_deferred() as stop:
        pool = mp.get_context("spawn").Pool(workers, initializer, initargs)
    if stop.requested:
        pool.terminate()
        raise KeyboardInterrupt
    return pool


def run_method(spec: MethodSpec, pairs: list[PairSpec], options: MatchOptions, cache_root,
               protocol: Protocol = Protocol(), workers: int = 1, overwrite: bool = False,
               progress: bool = True) -> list[PairRecord]:
    """All pairs of a set with one method."""
    options = replace(options, method=spec.name)
    return run_tasks(spec, [(p, options) for p in pairs], cache_root, protocol, workers,
                     overwrite, progress=progress)


def on_common_pairs(records: dict[str, list[PairRecord]]
                    ) -> tuple[dict[str, list[PairRecord]], list[str]]:
    """(each method's records without the pairs another method raised on, those pairs): with
    --keep_going, every method's figures are then over the same pairs (a method that crashed
    on its hardest pairs otherwise scored over the easier rest). A method's own errored
    records stay, for ``summarize``'s ``errors``; a method that ran no pair at all leaves the
    others' pairs alone (it has no figure to compare)."""
    left_out = {r.pair for recs in records.values() if any(not r.error for r in recs)
                for r in recs if r.error}
    kept = {m: [r for r in recs if r.error or r.pair not in left_out]
            for m, recs in records.items()}
    return kept, sorted(left_out)


def summarize(records: list[PairRecord], protocol: Protocol = Protocol()) -> dict:
    """Per-method numbers of the AUC table: means over the pairs that ran (failures count as
    infinite error); pairs whose method raised are counted in ``errors`` and left out (and,
    through ``on_common_pairs``, out of every other method's figures too)."""
    errors = sum(bool(r.error) for r in records)
    records = [r for r in records if not r.error]
    t = auc_table([r.corner_error for r in records], protocol.thresholds)
    def mean(key: str) -> float:
        return float(np.mean([getattr(r, key) for r in records])) if records else float("nan")

    times = [r.time_total for r in records if np.isfinite(r.time_total)]
    errors_px = [r.corner_error for r in records]
    return dict(pairs=t.n_pairs, failed=t.n_failed, auc=t.failures_as_inf,
                auc_dropped=t.failures_dropped,
                amn=average_match_number([r.inliers for r in records]),
                correct=mean("correct"), matches=mean("matches"), keypoints0=mean("keypoints0"),
                keypoints1=mean("keypoints1"),
                time=float(np.mean(times)) if times else float("nan"),
                # pairs whose features came from the feature cache (another method's, or an
                # earlier run's): their time has no detection or descriptor stage in it
                features_reused=sum(1 for r in records
                                    if r.timings and "detection" not in r.timings),
                errors=errors,
                cached=sum(r.cached for r in records),
                precision=_mean_share(records, "matches"),
                recall=_mean_share([r for r in records if r.gt_pairs], "gt_pairs", "recalled"),
                matching_score=_mean_share(records, "keypoints0"),
                median_error=float(np.median(errors_px)) if records else float("nan"))


def _mean_share(records: list[PairRecord], of: str, part: str = "correct") -> float:
    """Mean over the pairs of 100 × ``part`` / ``of`` (GT-correct / matches: SuperGlue's
    precision; / keypoints0: its matching score; recalled / gt_pairs: recall). A pair with none
    of ``of`` scores 0, as SuperGlue's."""
    if not records:
        return float("nan")
    return float(np.mean([100.0 * getattr(r, part) / getattr(r, of) if getattr(r, of) else 0.0
                          for r in records]))


def paired_differences(records: dict[str, list[PairRecord]], baseline: str,
                       threshold: float) -> dict:
    """method -> metrics.AUCDifference of its AUC@threshold minus ``baseline``'s, on the pairs
    where both ran without an exception (failures count as infinite error)."""
    if baseline not in records:
        return {}
    base = {r.pair: r.corner_error for r in records[baseline] if not r.error}
    out = {}
    for method, recs in records.items():
        if method == baseline:
            continue
        mine = {r.pair: r.corner_error for r in recs if not r.error}
        shared = [p for p in base if p in mine]
        out[method] = paired_auc_difference([base[p] for p in shared],
                                            [mine[p] for p in shared], threshold)
    return out


# --- parameter analysis -----------------------------------------------------------------------
def parse_grid(name: str = "coarse", beta=None, alpha=None, theta=None) -> dict:
    """β/α/θ value lists: the coarse or full (paper: 21×11×11) grid, any axis overridden."""
    base = dict(COARSE_GRID if name == "coarse" else FULL_GRID)
    for key, values in (("beta", beta), ("alpha", alpha), ("theta", theta)):
        if values:
            base[key] = tuple(values)
    return base


def run_param_grid(spec: MethodSpec, pair: PairSpec, options: MatchOptions, grid: dict,
                   cache_root, protocol: Protocol = Protocol(), workers: int = 1,
                   overwrite: bool = False, progress: bool = True) -> list[dict]:
    """GIMS on one pair for every (β, α, θ); rows with matches and the time the graph,
    matching and RANSAC stages took (keypoints and descriptors are computed once and reused)."""
    settings = list(product(grid["beta"], grid["alpha"], grid["theta"]))
    tasks = [(pair, replace(options, method=spec.name, beta=float(b), alpha=float(a), theta=int(t)))
             for b, a, t in settings]
    records = run_tasks(spec, tasks, cache_root, protocol, workers, overwrite,
                        desc=f"{spec.name} β/α/θ grid", progress=progress)
    rows = []
    for (b, a, t), r in zip(settings, records):
        stage = sum(r.timings.get(k, 0.0) for k in ("graph", "matching", "ransac"))
        rows.append(dict(beta=b, alpha=a, theta=t, inliers=r.inliers, correct=r.correct,
                         matches=r.matches, kept0=r.kept0, kept1=r.kept1,
                         keypoints0=r.keypoints0, keypoints1=r.keypoints1,
                         graph_s=r.timings.get("graph", float("nan")),
                         matching_s=r.timings.get("matching", float("nan")),
                         time_s=stage if r.timings else float("nan"), cached=r.cached,
                         features_cached=r.feature_hits, error=r.error))
    return rows


def find_pair(pairs: list[PairSpec], name: str | None) -> PairSpec:
    """The pair called ``name`` (default: the first)."""
    if not name:
        return pairs[0]
    for p in pairs:
        if p.name == name or p.file_stem == name:
            return p
    raise DatasetError(f"no pair named {name!r} in this set (first ones: "
                       f"{', '.join(p.name for p in pairs[:5])})")


def read_prediction(record: PairRecord) -> dict | None:
    return load_npz(Path(record.path)) if record.path else None
