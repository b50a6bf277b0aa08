"""Validation of the matcher under the evaluation protocol, on the split's validation images.

The pairs are those of ``evaluate.py --set heldout`` but drawn from the 50 validation images
(``evaluation.sets.heldout_set(part='val')``): a TEST-preset homography per image, 800x600, the
inference AGC (β 15, α 2, θ 7) or Delaunay, RANSAC 3 px, scored like the evaluation (AUC of the
corner error, failures count; GT-correct matches). So the checkpoint that validation picks is
picked by the figure the project's bar is stated in, on images training never uses.

The frozen front end (SIFT + CAR-HyNet) runs once; each validation runs graphs, the matcher and
RANSAC. The matcher runs once per pair at the lowest candidate threshold; the matches at a higher
threshold t are exactly those with confidence > t (``extract_matches`` keeps mutual pairs above
the threshold), so every candidate threshold is scored from one forward pass.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

THRESHOLDS = (0.02, 0.05, 0.1, 0.2)
PRECISE_PX = 1.0     # "precise": the partner within 1 px of the true projection (the matches
                     # RANSAC's final fit needs; GT-correct counts those within 3 px)


class MatcherValidation:
    """Scores a GNN matcher on fixed validation pairs.

    data_root: the training image folder (the split of train.py, seed 0); count: pairs per
    warp seed; seeds: the warp seeds (``evaluate.py --set val --seed S``), so 50 images under
    three seeds give 150 pairs: one warp of 50 images is too noisy to pick a checkpoint by (its
    AUC@5 swings by ±4 between checkpoints that differ by chance); max_keypoints: per image;
    graph_method: 'gims' (AGC) or 'dgims' (Delaunay);
    cache_root: folder for the per-image feature cache (``evaluation.cache.FeatureCache``);
    refine: score with the sub-pixel refinement of the matched points (``evaluate.py
    --refine``; each validation image is then also held in grey, 1.9 MB at 800x600).
    """

    def __init__(self, data_root, carhynet, carhynet_fingerprint: str, count: int = 50,
                 max_keypoints: int = 1024, graph_method: str = "gims",
                 cache_root: str | Path = "cache", thresholds=THRESHOLDS, seeds=(0,),
                 heldout: int = 200, val: int = 50, split_seed: int = 0,
                 refine: bool = False):
        from evaluation.cache import FeatureCache
        from evaluation.sets import heldout_set
        from matching.pipeline import Matcher, MatchOptions
        self.thresholds = tuple(sorted(thresholds))
        self.pairs, self.names = [], []      # names: 'seed/image', unique across seeds
        for seed in seeds:
            drawn = heldout_set(data_root, seed, count, part="val", heldout=heldout, val=val,
                                split_seed=split_seed).pairs
            self.pairs += drawn
            self.names += [f"{seed}/{pair.name}" for pair in drawn]
        self.options = MatchOptions(method=graph_method, max_keypoints=max_keypoints,
                                    match_threshold=self.thresholds[0], refine=refine)
        front = Matcher(replace(self.options, method="scn"), carhynet=carhynet,
                        feature_cache=FeatureCache(cache_root, carhynet_fingerprint))
        self.carhynet = carhynet
        self.items = []          # (pair spec, features0, features1, image shapes)
        for pair in self.pairs:
            image0, image1, H = pair.load()
            f0 = front.features(image0, {}, [], "image0")
            f1 = front.features(image1, {}, [], "image1")
            self.items.append((pair, f0, f1, H, image0.shape, image1.shape))

    def __call__(self, model) -> dict:
        """Metrics of ``model`` (eval mode inside; the caller restores train mode)."""
        from datasets.ground_truth import correct_ends
        from evaluation.harness import Protocol, evaluate_prediction, prediction_arrays
        from evaluation.metrics import pose_auc
        from matching.pipeline import Matcher
        matcher = Matcher(self.options, carhynet=self.carhynet, gnn=model)
        model.eval()
        protocol = Protocol()
        errors = {t: [] for t in self.thresholds}
        correct = {t: [] for t in self.thresholds}
        precise = {t: [] for t in self.thresholds}
        for pair, f0, f1, H, shape0, shape1 in self.items:
            f0, f1 = matcher.with_graph(f0), matcher.with_graph(f1)
            matches, conf = matcher.raw_matches(f0, f1)
            for t in self.thresholds:
                kept = np.where(conf > t, matches, -1)
                result = matcher.verify(f0, f1, kept, np.where(kept >= 0, conf, 0.0))
                z = prediction_arrays(result, H, shape0, shape1)
                record = evaluate_prediction(z, pair, self.options.method, protocol)
                errors[t].append(record.corner_error)
                correct[t].append(record.correct)
                precise[t].append(int(correct_ends(z["keypoints0"], result.endpoints1,
                                                   z["H_true"], PRECISE_PX).sum()))
        out, per_pair = {}, {"names": list(self.names)}
        for t in self.thresholds:
            auc5, auc10, auc25 = pose_auc(np.array(errors[t]), (5, 10, 25))
            out[f"t{t:g}"] = {"auc5": auc5, "auc10": auc10, "auc25": auc25,
                              "correct": float(np.mean(correct[t])),
                              "precise": float(np.mean(precise[t]))}
            # Per pair (inf: failed), so two checkpoints compare with paired intervals
            # (benchmarks/compare_evaluations.py RUN/log.jsonl:STEP) without a rerun.
            per_pair[f"t{t:g}"] = {"corner_error": [_finite_or_none(e) for e in errors[t]],
                                   "correct": [int(c) for c in correct[t]],
                                   "precise": precise[t]}
        best = max(self.thresholds, key=lambda t: (out[f"t{t:g}"]["auc5"],
                                                    out[f"t{t:g}"]["correct"]))
        chosen = out[f"t{best:g}"]
        # AUC@5 decides; GT-correct matches only break ties (they are < 1e6 per pair).
        score = chosen["auc5"] + 1e-6 * chosen["correct"]
        return {"score": score, "auc5": chosen["auc5"], "auc10": chosen["auc10"],
                "correct": chosen["correct"], "precise": chosen["precise"],
                "match_threshold": best, "by_threshold": out,
                "per_pair": per_pair}


def _finite_or_none(error: float) -> float | None:
    """A corner error for JSON: None for a failed pair (inf / nan are not JSON)."""
    error = float(error)
    return error if np.isfinite(error) else None
