"""What is trained: CAR-HyNet on patch pairs, or the GNN matcher on keypoint pairs.

Both read the precomputed pairs of ``datasets.feature_cache``. A task yields batches for one
process of a (possibly distributed) run, computes the loss of a batch, and validates a model on
held-out pairs (returning metrics with a ``score``: higher is better, used to pick the best
checkpoint).
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from datasets.feature_cache import add_descriptors, cached_pairs
from datasets.ground_truth import gt_matches


def _shard(items: list, epoch: int, seed: int, rank: int, world: int) -> list:
    """Seeded per-epoch shuffle, cut so that every process gets the same number of items."""
    order = np.random.default_rng([seed, epoch]).permutation(len(items))
    per_rank = len(items) // world
    return [items[i] for i in order[rank * per_rank:(rank + 1) * per_rank]]


def _load(path: Path) -> dict:
    with np.load(path) as z:
        return dict(z)


class CARHyNetTask:
    """Positive patch pairs (a keypoint and its true correspondence) with HyNet's loss."""

    model_name = "carhynet"

    def __init__(self, args, train_dir: Path, val_dir: Path):
        self.args, self.train_dir, self.val_dir = args, Path(train_dir), Path(val_dir)
        self.files = cached_pairs(self.train_dir)
        self.pairs_per_batch = args.pairs_per_batch

    def build_model(self):
        from models.carhynet import CARHyNet
        return CARHyNet()

    def steps_per_epoch(self, world: int) -> int:
        return max(1, len(self.files) // (self.pairs_per_batch * world))

    def batches(self, epoch: int, rank: int, world: int):
        self.files = cached_pairs(self.train_dir)        # a cache still being filled grows
        files = _shard(self.files, epoch, self.args.seed, rank, world)
        rng = np.random.default_rng([self.args.seed, epoch, rank, 7])
        per = self.args.batch_size // self.pairs_per_batch
        for start in range(0, len(files) - self.pairs_per_batch + 1, self.pairs_per_batch):
            a, p = [], []
            for path in files[start:start + self.pairs_per_batch]:
                z = _load(path)
                idx = np.flatnonzero(z["gt0"] >= 0)
                idx = rng.choice(idx, min(per, len(idx)), replace=False) if len(idx) else idx
                a.append(z["patches0"][idx])
                p.append(z["patches1"][z["gt0"][idx]])
            yield torch.from_numpy(np.concatenate(a)), torch.from_numpy(np.concatenate(p))

    def loss(self, model, batch, device):
        from models.hynet_loss import hynet_loss
        a, p = (b.to(device).float() / 255.0 for b in batch)
        raw = model(torch.cat([a, p]), raw=True)     # through DDP, so gradients are shared
        return hynet_loss(raw[:len(a)], raw[len(a):], self.args.margin)

    @torch.no_grad()
    def validate(self, model, device) -> dict:
        """Top-1 accuracy: share of GT-matched keypoints whose nearest descriptor is the partner."""
        from models.carhynet import describe_patches
        was_training = model.training
        hits = total = 0
        for path in cached_pairs(self.val_dir)[: self.args.val_pairs]:
            z = _load(path)
            d0 = describe_patches(model, z["patches0"].astype(np.float32) / 255, device)
            d1 = describe_patches(model, z["patches1"].astype(np.float32) / 255, device)
            idx = np.flatnonzero(z["gt0"] >= 0)
            if len(idx) == 0:
                continue
            nn = np.argmax(d0[idx] @ d1.T, axis=1)
            hits += int((nn == z["gt0"][idx]).sum())
            total += len(idx)
        model.train(was_training)
        acc = hits / max(1, total)
        return {"score": acc, "top1_accuracy": acc, "val_positives": total}

    def export(self, model, path: Path, meta: dict) -> None:
        from models.weights import save_carhynet
        save_carhynet(model, path, meta)


def _has_descriptors(path: Path) -> bool:
    with np.load(path) as z:
        return "desc0" in z.files and "desc1" in z.files


def weights_fingerprint(path: Path) -> str:
    return hashlib.sha1(Path(path).read_bytes()).hexdigest()[:12]


class MatcherTask:
    """One image pair per step: AGC graphs on both sides, GNN matcher, assignment NLL."""

    model_name = "gims"

    def __init__(self, args, train_dir: Path, val_dir: Path):
        self.args, self.train_dir, self.val_dir = args, Path(train_dir), Path(val_dir)
        self.files = cached_pairs(self.train_dir)[: args.limit or None]
        self.val_files = cached_pairs(self.val_dir)[: args.val_pairs]

    def prepare(self, device: str) -> None:
        """Describe the cached patches once with the frozen CAR-HyNet (main process only).

        A stamp file per cache folder records which CAR-HyNet and how many keypoints; with the
        same stamp only pairs that have no descriptors yet are described, otherwise all are.
        """
        fp = weights_fingerprint(Path(self.args.carhynet_weights) / "car_hynet.pt")
        want = {"carhynet": fp, "max_keypoints": self.args.max_keypoints}
        for folder, files in ((self.train_dir, self.files), (self.val_dir, self.val_files)):
            stamp = folder / "descriptors.json"
            same = stamp.exists() and {k: json.loads(stamp.read_text()).get(k) for k in want} == want
            todo = [f for f in files if not same or not _has_descriptors(f)]
            if todo:
                stamp.unlink(missing_ok=True)  # mixed descriptors must never look complete
                add_descriptors(todo, self.args.carhynet_weights, device,
                                max_keypoints=self.args.max_keypoints,
                                workers=self.args.cache_workers)
            stamp.write_text(json.dumps(want))

    def build_model(self):
        from models.gnn_matcher import GNNMatcher
        return GNNMatcher({"aggregator": self.args.aggregator,
                           "match_threshold": self.args.match_threshold})

    def steps_per_epoch(self, world: int) -> int:
        return max(1, len(self.files) // world)

    def batches(self, epoch: int, rank: int, world: int):
        for path in _shard(self.files, epoch, self.args.seed, rank, world):
            yield self.pair_inputs(_load(path))

    def pair_inputs(self, z: dict) -> dict:
        """Strongest K keypoints per side, AGC graphs, GT on the kept vertices."""
        from graph.builders import build_graph
        k = self.args.max_keypoints
        size = tuple(int(s) for s in z["size"])
        out = {"H": z["H"], "size": size}
        for s in ("0", "1"):
            kp = z[f"kpts{s}"][:k].astype(np.float32)
            desc = z[f"desc{s}"][:k].astype(np.float32)
            desc /= np.linalg.norm(desc, axis=1, keepdims=True).clip(1e-8)
            g = build_graph(self.args.graph, kp, desc, **self._graph_params())
            out[f"kpts{s}"], out[f"desc{s}"], out[f"graph{s}"] = kp, desc, g
        k0 = out["kpts0"][out["graph0"].kept]
        k1 = out["kpts1"][out["graph1"].kept]
        out["gt0"], out["gt1"] = gt_matches(k0, k1, z["H"], size, size)
        return out

    def _graph_params(self) -> dict:
        if self.args.graph == "agc":
            return dict(beta=self.args.beta, alpha=self.args.alpha, theta=self.args.theta)
        return {}

    @staticmethod
    def model_inputs(pair: dict, device: str) -> dict:
        data = {}
        for s in ("0", "1"):
            g = pair[f"graph{s}"]
            data[f"keypoints{s}"] = torch.from_numpy(pair[f"kpts{s}"][g.kept]).to(device)
            data[f"descriptors{s}"] = torch.from_numpy(pair[f"desc{s}"][g.kept]).to(device)
            data[f"edges{s}"] = torch.from_numpy(g.local_edges()).to(device)
            data[f"image_size{s}"] = pair["size"]
        return data

    def loss(self, model, pair, device):
        from models.losses import assignment_nll
        out = model(self.model_inputs(pair, device))
        la = out["log_assignment"]
        if not la.requires_grad:
            # Too few vertices for a match: a zero loss that still touches every parameter
            # keeps DDP's gradient exchange in step across processes.
            zero = sum(p.sum() * 0.0 for p in model.parameters())
            return zero, {"skipped": 1.0}
        gt0 = torch.from_numpy(pair["gt0"]).to(device)
        gt1 = torch.from_numpy(pair["gt1"]).to(device)
        result = assignment_nll(la, gt0, gt1)
        total = result["total"] if isinstance(result, dict) else result[0]
        scalars = {k: float(v) for k, v in result.items() if k != "total"} \
            if isinstance(result, dict) else {}
        scalars["gt_matches"] = float((gt0 >= 0).sum())
        return total, scalars

    @torch.no_grad()
    def validate(self, model, device) -> dict:
        from evaluation.metrics import corner_error, pose_auc
        from matching.ransac import ransac_homography
        was_training = model.training
        model.eval()
        errors, precisions, recalls = [], [], []
        for path in self.val_files:
            pair = self.pair_inputs(_load(path))
            out = model(self.model_inputs(pair, device))
            m = out["matches0"].cpu().numpy()
            ok = m >= 0
            k0 = pair["kpts0"][pair["graph0"].kept]
            k1 = pair["kpts1"][pair["graph1"].kept]
            r = ransac_homography(k0[ok], k1[m[ok]])
            errors.append(corner_error(r.H, pair["H"], *pair["size"]))
            correct = ok & (m == pair["gt0"])
            precisions.append(correct.sum() / max(1, ok.sum()))
            recalls.append(correct.sum() / max(1, (pair["gt0"] >= 0).sum()))
        model.train(was_training)
        auc = pose_auc(np.array(errors), (5, 10, 25))
        return {"score": auc[1], "auc5": auc[0], "auc10": auc[1], "auc25": auc[2],
                "precision": float(np.mean(precisions)), "recall": float(np.mean(recalls))}

    def export(self, model, path: Path, meta: dict) -> None:
        from models.gnn_matcher import save_gnn_matcher
        save_gnn_matcher(model, path, meta, half=True)


TASKS = {"carhynet": CARHyNetTask, "gims": MatcherTask}
