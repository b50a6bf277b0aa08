"""What is trained: CAR-HyNet on patch pairs, or the GNN matcher on keypoint pairs.

Both make their pairs on the fly from the training images (``--pairs online``, the default)
or read the precomputed ones of ``datasets.pair_cache`` (``--pairs cache``). A task yields
batches for one process of a (possibly distributed) run, computes the loss of a batch, and
validates a model on held-out pairs (returning metrics with a ``score``: higher is better, used
to pick the best checkpoint). ``Task`` below is what ``training/loop.py`` and ``train.py`` use.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator, Protocol

import numpy as np
import torch

from datasets.errors import DatasetError
from datasets.online_pairs import shard_indices
from datasets.pair_cache import (add_descriptors, cached_pairs, carhynet_fingerprint,
                                 has_descriptors, read_record)


class Task(Protocol):
    """The interface of a training task (CARHyNetTask, MatcherTask).

    A batch is CARHyNetTask's tuple of uint8 (P,3,32,32) patch tensors (anchors, partners and,
    with --shift_negatives, shifted partners; row i of each belongs together), or
    MatcherTask's one pair: ``build_training_pair``'s dict (kpts0/1, desc0/1, graph0/1,
    size, gt0/1 over the kept vertices, ...), which ``matcher_inputs`` turns into the model's.
    """

    model_name: str          # "carhynet" or "gims": checkpoints record it, loaders check it

    def build_model(self) -> torch.nn.Module: ...

    def steps_per_epoch(self, world: int) -> int:
        """Batches one process draws per epoch (the same in every process)."""

    def batches(self, epoch: int, rank: int, world: int, start: int = 0) -> Iterator:
        """This process's batches of ``epoch``, from the ``start``-th on (a resume's)."""

    def loss(self, model, batch, device: str) -> tuple[torch.Tensor, dict[str, float]]:
        """(scalar loss to minimise, scalars to log) of one batch."""

    def validate(self, model, device: str) -> dict:
        """Metrics on the held-out pairs, with ``score`` (higher is better)."""

    def export(self, model, path: Path, meta: dict) -> None:
        """Write the model as a shipped weight file (models/weights.py's format)."""


def _shard(items: list, epoch: int, seed: int, rank: int, world: int) -> list:
    """Seeded per-epoch shuffle, cut so that every process gets the same number of items
    (the same order as the online pairs: ``datasets.online_pairs.shard_indices``)."""
    return [items[i] for i in shard_indices(len(items), epoch, seed, rank, world)]


def _load(path: Path) -> dict:
    return read_record(path)


def _load_gt0(path: Path) -> np.ndarray:
    return read_record(path, ("gt0",))["gt0"]


def skipped_step(model) -> tuple[torch.Tensor, dict]:
    """A zero loss that still touches every parameter, for a batch with nothing to learn
    from: DDP's gradient exchange then stays in step across processes."""
    return sum(p.sum() * 0.0 for p in model.parameters()), {"skipped": 1.0}


# Sinkhorn iterations of the matching term: the evaluation's (sinkhorn_iterations_eval)
MATCH_SINKHORN_ITERATIONS = 20


class CARHyNetTask:
    """Positive patch pairs (a keypoint and its true correspondence) with HyNet's loss.

    Pairs: ``args.pairs == 'online'`` (default) cuts every batch from fresh homography pairs of
    ``pairs_per_batch`` training images in a worker process (``datasets.online_patches``);
    'cache' reads the one fixed pair per image of ``train_dir``. Validation reads the cached
    pairs of ``val_dir`` and reports SIFT's top-1 on the same keypoints beside CAR-HyNet's.
    """

    model_name = "carhynet"

    def __init__(self, args, train_dir: Path | None = None, val_dir: Path | None = None):
        self.args, self.train_dir, self.val_dir = args, train_dir, val_dir
        self.online = getattr(args, "pairs", "online") == "online"
        self.train_paths = list(getattr(args, "train_paths", []))
        # No folders: a task that only builds and exports models (train.py --export_only).
        self.files = cached_pairs(self.train_dir) if train_dir is not None else []
        if val_dir is not None:
            cached_pairs(val_dir)            # an empty validation cache stops before training
        self.pairs_per_batch = args.pairs_per_batch
        # --match_weight: batches of whole pairs, for the matching term (models.hynet_loss)
        self.whole_pairs = getattr(args, "match_weight", 0.0) > 0
        self._sift_top1 = None

    def build_model(self):
        from models.carhynet import CARHyNet
        return CARHyNet()

    def steps_per_epoch(self, world: int) -> int:
        count = len(self.train_paths) if self.online else len(self.files)
        return max(1, count // (self.pairs_per_batch * world))

    def batches(self, epoch: int, rank: int, world: int, start: int = 0):
        """This rank's batches of ``epoch``; the first ``start`` are drawn but not loaded, so
        a resumed run continues with the very batches (and random draws) it would have had."""
        if self.online:
            yield from self._online_batches(epoch, rank, world, start)
            return
        self.files = cached_pairs(self.train_dir)        # a cache still being filled grows
        files = _shard(self.files, epoch, self.args.seed, rank, world)
        rng = np.random.default_rng([self.args.seed, epoch, rank, 7])
        per = self.args.batch_size // self.pairs_per_batch
        for number, first in enumerate(range(0, len(files) - self.pairs_per_batch + 1,
                                              self.pairs_per_batch)):
            if number < start:
                for path in files[first:first + self.pairs_per_batch]:
                    count = int((_load_gt0(path) >= 0).sum())
                    if count:
                        rng.choice(count, min(per, count), replace=False)
                continue
            a, p = [], []
            for path in files[first:first + self.pairs_per_batch]:
                z = _load(path)
                idx = np.flatnonzero(z["gt0"] >= 0)
                idx = rng.choice(idx, min(per, len(idx)), replace=False) if len(idx) else idx
                a.append(z["patches0"][idx])
                p.append(z["patches1"][z["gt0"][idx]])
            yield torch.from_numpy(np.concatenate(a)), torch.from_numpy(np.concatenate(p))

    def _online_batches(self, epoch: int, rank: int, world: int, start: int):
        from datasets.online_pairs import online_loader
        from datasets.online_patches import OnlinePatchPairs
        a = self.args
        dataset = OnlinePatchPairs(
            self.train_paths, size=tuple(a.size), max_keypoints=a.max_keypoints,
            photometric=not a.no_photometric, images_per_batch=self.pairs_per_batch,
            pairs_per_image=a.batch_size // self.pairs_per_batch, seed=a.seed, epoch=epoch,
            rank=rank, world=world, start=start, positive_px=a.positive_px,
            shift_px=getattr(a, "shift_negatives", None), whole_pairs=self.whole_pairs)
        yield from online_loader(dataset, a.pair_workers)

    def loss(self, model, batch, device):
        """HyNet's loss of (anchors, positives[, shifted]) uint8 (B,3,32,32) patches; with the
        shifted patches (``--shift_negatives``) plus ``shift_weight`` x ``shift_loss``; for a
        batch of whole pairs (``--match_weight``) see ``whole_pair_loss``."""
        from models.hynet_loss import hynet_loss, shift_loss
        if self.whole_pairs:
            return self.whole_pair_loss(model, batch, device)
        if len(batch[0]) < 2:
            # Its images gave fewer than 2 true correspondences (blank or tiny images): no
            # in-batch negative exists.
            return skipped_step(model)
        parts = [b.to(device).float() / 255.0 for b in batch]
        raw = model(torch.cat(parts), raw=True)      # through DDP, so gradients are shared
        raw = raw.split(len(parts[0]))
        loss, scalars = hynet_loss(raw[0], raw[1], self.args.margin,
                                   form=getattr(self.args, "hynet_form", "reference"))
        if len(parts) == 3:
            extra, more = shift_loss(raw[0], raw[1], raw[2], self.args.shift_margin)
            loss = loss + self.args.shift_weight * extra
            scalars.update(more)
        return loss, scalars

    def whole_pair_loss(self, model, batch, device):
        """HyNet's loss on every true pair of the batch, plus
        ``match_weight`` x the mean over its image pairs of ``matching_loss``.

        batch: patches0 (N,3,32,32), patches1 (M,3,32,32) uint8, gt0 (N,), gt1 (M,) int64
        (partner within its own pair), counts (I,2) (datasets.online_patches, whole_pairs)."""
        from models.hynet_loss import hynet_loss, matching_loss
        from models.gnn_matcher import GNNMatcherConfig
        from models.matcher_init import BIN_SCORE, DEFAULT_SCALE, init_score_factor
        patches0, patches1, gt0, gt1, counts = batch
        n0 = counts[:, 0].tolist()
        offsets1 = torch.cumsum(counts[:, 1], 0) - counts[:, 1]
        # partner index within the whole batch, for HyNet's positives
        owner = torch.repeat_interleave(torch.arange(len(counts)), counts[:, 0])
        rows = (gt0 >= 0).nonzero().squeeze(1)
        if len(rows) < 2:
            return skipped_step(model)
        raw = model(torch.cat([patches0, patches1]).to(device).float() / 255.0, raw=True)
        raw0, raw1 = raw[:len(patches0)], raw[len(patches0):]
        # indices built on the CPU, moved to the descriptors' device before they index them
        partners = (gt0[rows] + offsets1[owner[rows]]).to(raw.device)
        loss, scalars = hynet_loss(raw0[rows.to(raw.device)], raw1[partners], self.args.margin,
                                   form=getattr(self.args, "hynet_form", "reference"))
        terms = []
        factor = init_score_factor(GNNMatcherConfig(), DEFAULT_SCALE)     # the shipped start's
        n1 = counts[:, 1].tolist()
        for d0, d1, g0, g1 in zip(raw0.split(n0), raw1.split(n1), gt0.to(device).split(n0),
                                  gt1.to(device).split(n1)):
            if len(d0) and len(d1):
                terms.append(matching_loss(d0, d1, g0, g1, factor, BIN_SCORE,
                                           MATCH_SINKHORN_ITERATIONS))
        if terms:
            match = torch.stack([t[0] for t in terms]).mean()
            loss = loss + self.args.match_weight * match
            scalars.update(match=float(match),
                           **{k: float(np.mean([t[1][k] for t in terms])) for k in terms[0][1]})
        return loss, scalars

    def _val_queries(self):
        """(cached pair, indices of its image-0 keypoints that have a true partner) per
        validation pair with at least one."""
        for path in cached_pairs(self.val_dir)[: self.args.val_pairs]:
            z = _load(path)
            idx = np.flatnonzero(z["gt0"] >= 0)
            if len(idx):
                yield z, idx

    @torch.no_grad()
    def validate(self, model, device) -> dict:
        """Top-1 accuracy: share of GT-matched keypoints whose nearest descriptor is the partner,
        with SIFT's top-1 on the very same keypoints (``sift_top1``) for comparison."""
        from models.carhynet import describe_patches
        was_training = model.training
        hits = total = 0
        for z, idx in self._val_queries():
            # Only the matched keypoints of image 0 are queries: describe just those.
            d0 = describe_patches(model, z["patches0"][idx].astype(np.float32) / 255, device)
            d1 = describe_patches(model, z["patches1"].astype(np.float32) / 255, device)
            hits += int((np.argmax(d0 @ d1.T, axis=1) == z["gt0"][idx]).sum())
            total += len(idx)
        model.train(was_training)
        acc = hits / max(1, total)
        return {"score": acc, "top1_accuracy": acc, "sift_top1": self.sift_top1(),
                "val_positives": total}

    def sift_top1(self) -> float:
        """SIFT's top-1 (L2 nearest neighbour) on the validation keypoints; computed once."""
        if self._sift_top1 is None:
            hits = total = 0
            for z, idx in self._val_queries():
                s0, s1 = z["sift0"][idx].astype(np.float32), z["sift1"].astype(np.float32)
                # argmin |s0 - s1|^2 = argmax (2 s0.s1 - |s1|^2)
                nn = np.argmax(2 * s0 @ s1.T - (s1 ** 2).sum(1)[None], axis=1)
                hits += int((nn == z["gt0"][idx]).sum())
                total += len(idx)
            self._sift_top1 = hits / max(1, total)
        return self._sift_top1

    def export(self, model, path: Path, meta: dict) -> None:
        from models.weights import save_carhynet
        save_carhynet(model, path, meta)


def matcher_inputs(pair: dict, device: str) -> dict:
    """The matcher's input dict of a training pair (``build_training_pair``): keypoints,
    descriptors and local edges of the kept vertices of each side, and their SIFT sizes where
    the pair has them (online pairs do; the fixed pair cache does not)."""
    data = {}
    for s in ("0", "1"):
        g = pair[f"graph{s}"]
        data[f"keypoints{s}"] = torch.from_numpy(pair[f"kpts{s}"][g.kept]).to(device)
        data[f"descriptors{s}"] = torch.from_numpy(pair[f"desc{s}"][g.kept]).to(device)
        data[f"edges{s}"] = torch.from_numpy(g.local_edges()).to(device)
        data[f"image_size{s}"] = pair["size"]
        if f"ksize{s}" in pair:
            data[f"sizes{s}"] = torch.from_numpy(pair[f"ksize{s}"][g.kept]).to(device)
    return data


def matcher_pair_loss(model, pair: dict, device: str, near_miss_weight: float = 0.0,
                      near_miss_target: str = "pair", pos_weight: float | None = None,
                      neg_weight: float | None = None):
    """(assignment NLL of one training pair, its scalars for the log), its two terms weighted
    by ``pos_weight`` and ``neg_weight`` (None: ``losses``' defaults). With
    ``near_miss_weight`` > 0 the pair's imprecise partners (``pair['near0']``,
    ``build_training_pair(near_px=...)``) add that weight x ``losses.near_miss_nll`` (towards
    ``near_miss_target``)."""
    from models.losses import assignment_nll, near_miss_nll
    out = model(matcher_inputs(pair, device))
    la = out["log_assignment"]
    if min(la.shape) < 3:
        # Fewer than 2 vertices on a side: the matcher returns the all-unmatched assignment
        # without touching its parameters.
        return skipped_step(model)
    gt0 = torch.from_numpy(pair["gt0"]).to(device)
    gt1 = torch.from_numpy(pair["gt1"]).to(device)
    weights = {k: v for k, v in (("pos_weight", pos_weight), ("neg_weight", neg_weight))
               if v is not None}
    result = assignment_nll(la, gt0, gt1, **weights)
    scalars = {k: float(v) for k, v in result.items() if k != "total"}
    scalars["gt_matches"] = float((gt0 >= 0).sum())
    total = result["total"]
    if near_miss_weight > 0:
        near0 = torch.from_numpy(pair["near0"]).to(device)
        near = near_miss_nll(la, near0, near_miss_target)
        scalars["near_miss"], scalars["near_pairs"] = float(near), float((near0 >= 0).sum())
        total = total + near_miss_weight * near
    return total, scalars


class MatcherTask:
    """One image pair per step: training graphs on both sides, GNN matcher, assignment NLL.

    Pairs: ``args.pairs == 'online'`` (default) makes a fresh pair from every visit of a
    training image in a worker process (``datasets.online_pairs``); 'cache' reads the pairs of
    ``train_dir`` (one per image, built by ``build_cache``). Validation always follows the
    evaluation protocol on the split's validation images (``training.matcher_validation``).
    """

    model_name = "gims"

    def __init__(self, args, train_dir: Path | None = None, val_dir: Path | None = None):
        self.args = args
        self.online = getattr(args, "pairs", "online") == "online"
        if self.online or train_dir is None:   # None: only builds and exports models
            self.train_paths = list(getattr(args, "train_paths", []))
            self.files = []
        else:
            self.train_dir = Path(train_dir)
            self.files = cached_pairs(self.train_dir)[: args.limit or None]
        self._validation = None

    def prepare(self, device: str) -> None:
        """Describe the cached patches once with the frozen CAR-HyNet (main process only).

        Online pairs are described as they are made, so there is nothing to do for them. Each
        cached pair carries a stamp of the network and keypoint count its descriptors came
        from (``pair_cache.has_descriptors``); the pairs without this network's are
        described, the rest are kept, so an interrupted description resumes where it stopped.
        """
        if self.online:
            return
        fp = carhynet_fingerprint(self.args.carhynet_weights)
        k = self.args.max_keypoints
        todo = [f for f in self.files if not has_descriptors(f, fp, k)]
        if todo:
            add_descriptors(todo, self.args.carhynet_weights, device, max_keypoints=k,
                            workers=self.args.cache_workers)

    def build_model(self):
        """The matcher, in the descriptor-preserving initialisation unless --matcher_init random
        (a checkpoint given with --init / --resume then overwrites every value)."""
        from models.gnn_matcher import GNNMatcher
        from models.matcher_init import descriptor_preserving_init_
        model = GNNMatcher({"aggregator": self.args.aggregator,
                            "match_threshold": self.args.match_threshold,
                            "keypoint_inputs": getattr(self.args, "keypoint_inputs", "xy")})
        if getattr(self.args, "matcher_init", "descriptor") == "descriptor":
            descriptor_preserving_init_(model, self.args.init_scale)
        return model

    def steps_per_epoch(self, world: int) -> int:
        count = len(self.train_paths) if self.online else len(self.files)
        return max(1, count // world)

    def batches(self, epoch: int, rank: int, world: int, start: int = 0):
        """This rank's pairs of ``epoch``, from its ``start``-th on (resume inside an epoch)."""
        if self.online:
            from datasets.online_pairs import OnlineMatcherPairs, online_loader
            dataset = OnlineMatcherPairs(
                self.train_paths, self.args.carhynet_weights, size=tuple(self.args.size),
                max_keypoints=self.args.max_keypoints, photometric=not self.args.no_photometric,
                graph=self.args.graph, graph_params=self._graph_params(), seed=self.args.seed,
                epoch=epoch, rank=rank, world=world, start=start,
                positive_px=self.args.positive_px, near_px=self._near_px(),
                perspective=getattr(self.args, "perspective", 0.0))
            yield from online_loader(dataset, self.args.pair_workers)
            return
        # A cache still being filled (datasets.grow_pair_cache) grows between epochs. Resuming
        # inside an epoch of a grown cache then starts from the same position in a longer
        # shuffle: other pairs, the same count.
        self.files = cached_pairs(self.train_dir)[: self.args.limit or None]
        fp = carhynet_fingerprint(self.args.carhynet_weights)
        for path in _shard(self.files, epoch, self.args.seed, rank, world)[start:]:
            z = _load(path)
            if str(z.get("desc_carhynet", "")) != fp:
                raise DatasetError(f"{path}: its descriptors are not from "
                                   f"{self.args.carhynet_weights}/car_hynet.pt (added to the "
                                   "cache after training started?)")
            yield self.pair_inputs(z)

    def pair_inputs(self, z: dict) -> dict:
        """Strongest K keypoints per side, training graphs, GT on the kept vertices."""
        from datasets.online_pairs import build_training_pair
        return build_training_pair(z, self.args.max_keypoints, self.args.graph,
                                   self._graph_params(), self.args.positive_px,
                                   self._near_px())

    def _near_px(self) -> float:
        """Radius of the imprecise partners (``--near_miss_px``); 0 when the term is off."""
        if getattr(self.args, "near_miss_weight", 0.0) > 0:
            return self.args.near_miss_px
        return 0.0

    def _graph_params(self) -> dict:
        if self.args.graph == "agc":
            return dict(beta=self.args.beta, alpha=self.args.alpha, theta=self.args.theta)
        return {}

    def loss(self, model, pair, device):
        a = self.args
        return matcher_pair_loss(model, pair, device, getattr(a, "near_miss_weight", 0.0),
                                 getattr(a, "near_miss_target", "pair"),
                                 getattr(a, "pos_weight", None), getattr(a, "neg_weight", None))

    def validation(self):
        """The validation pairs with their frozen features (built on first use)."""
        if self._validation is None:
            from models.weights import load_carhynet
            from training.matcher_validation import MatcherValidation
            a = self.args
            fp = carhynet_fingerprint(a.carhynet_weights)
            graph_method = "gims" if a.graph == "agc" else "dgims"
            self._validation = MatcherValidation(
                a.data, load_carhynet(a.carhynet_weights), fp, count=a.val_pairs,
                max_keypoints=a.val_keypoints or a.max_keypoints, graph_method=graph_method,
                cache_root=a.cache, seeds=tuple(getattr(a, "val_seeds", None) or (0,)),
                heldout=a.heldout, val=a.val, split_seed=a.split_seed,
                refine=getattr(a, "val_refine", False),
                ransac_seeds=tuple(getattr(a, "val_ransac_seeds", None) or (0,)))
        return self._validation

    @torch.no_grad()
    def validate(self, model, device) -> dict:
        """AUC@5 (score), AUC@10, GT-correct matches at the best of the candidate thresholds."""
        was_training = model.training
        try:
            return self.validation()(model)
        finally:
            model.train(was_training)

    def export(self, model, path: Path, meta: dict) -> None:
        from common.fingerprints import file_sha1
        from models.gnn_matcher import save_gnn_matcher
        from models.weights import CARHYNET_FILE
        current = Path(self.args.carhynet_weights) / CARHYNET_FILE
        meta = dict(meta)
        if "carhynet_sha1" not in meta:        # a run from before the runs recorded theirs
            meta["carhynet_sha1"] = file_sha1(current)
        elif current.is_file() and file_sha1(current) != meta["carhynet_sha1"]:
            print(f"note: the run trained on another CAR-HyNet ({meta['carhynet_sha1'][:12]}) "
                  f"than {current} holds now; {path} records the one it trained on, so loading "
                  f"it beside this one warns")
        save_gnn_matcher(model, path, meta, half=True)


TASKS = {"carhynet": CARHyNetTask, "gims": MatcherTask}
