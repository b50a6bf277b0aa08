"""Fresh matcher training pairs, made while training runs (one worker process).

Every visit of a training image draws a new homography and photometric change (the pair of
image i in epoch e depends only on (seed, e, i), see ``HomographyPairDataset``), so the matcher
never sees a fixed pair set. The worker runs the whole frozen front end: SIFT (strongest K),
32x32 patches, CAR-HyNet descriptors, then the training graphs and the ground truth on the kept
vertices, and hands the trainer a ready pair:

    kpts0 (N,2) float32, desc0 (N,128) float32 unit rows, graph0 (graph.types.Graph),
    kpts1 / desc1 / graph1 likewise, gt0 (K0,) int64 / gt1 (K1,) on the kept vertices,
    H (3,3) float64 image 0 -> image 1, size (W, H), index (int, the image's position)

Order: each (rank, epoch) walks its own seeded shard of the image list (``shard_indices``);
``start`` skips the first pairs of that walk without computing them, which is how a resumed
run continues inside an epoch.
"""
from __future__ import annotations

import signal
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch


def shard_indices(count: int, epoch: int, seed: int, rank: int, world: int) -> np.ndarray:
    """Seeded per-epoch shuffle of range(count), cut so that every rank gets as many items."""
    order = np.random.default_rng([seed, epoch]).permutation(count)
    per_rank = count // world
    return order[rank * per_rank:(rank + 1) * per_rank]


def build_training_pair(record: dict, max_keypoints: int, graph: str, graph_params: dict,
                        positive_px: float = 3.0, near_px: float = 0.0) -> dict:
    """Strongest K keypoints per side of a described pair, their graphs, GT on kept vertices.

    record: kpts{k} (N,2), desc{k} (N,128) (any float dtype), H (3,3), size (W, H); and
    ksize{k} (N,), the SIFT sizes in px, when the record has them (kept, cut to K like kpts).
    positive_px: a kept pair is a training match when its projection lies closer than this
    (the evaluation's GT-correct radius is 3 px; smaller labels send the imprecise partners to
    the dustbin).
    near_px: when above ``positive_px``, also ``near0`` (N,): for each kept vertex of image 0
    without a label, its mutual nearest partner within ``near_px`` (an imprecise partner,
    ``models.losses.near_miss_nll``), else -1.
    """
    from datasets.ground_truth import gt_matches
    from graph.builders import build_graph
    size = tuple(int(s) for s in record["size"])
    out = {"H": np.asarray(record["H"], np.float64), "size": size}
    for s in ("0", "1"):
        kp = np.asarray(record[f"kpts{s}"][:max_keypoints], np.float32)
        desc = np.asarray(record[f"desc{s}"][:max_keypoints], np.float32)
        desc = desc / np.linalg.norm(desc, axis=1, keepdims=True).clip(1e-8)
        out[f"kpts{s}"], out[f"desc{s}"] = kp, desc
        if f"ksize{s}" in record:
            out[f"ksize{s}"] = np.asarray(record[f"ksize{s}"][:max_keypoints], np.float32)
        out[f"graph{s}"] = build_graph(graph, kp, desc, **graph_params)
    k0 = out["kpts0"][out["graph0"].kept]
    k1 = out["kpts1"][out["graph1"].kept]
    out["gt0"], out["gt1"] = gt_matches(k0, k1, out["H"], size, size, thresh=positive_px)
    if near_px > positive_px:
        near0, _ = gt_matches(k0, k1, out["H"], size, size, thresh=near_px)
        out["near0"] = np.where(out["gt0"] < 0, near0, -1)
    return out


def make_front_end(paths: Sequence[Path], carhynet_dir, size, photometric: bool, seed: int,
                   device: str = "cpu", perspective: float = 0.0):
    """(pair maker over ``paths`` with the TRAIN preset, its perspective term set to
    ``perspective``, SIFT, CAR-HyNet on ``device``), made in the process that uses them; OpenCV
    limited to one thread (the pair makers run beside the trainer)."""
    from dataclasses import replace

    import cv2
    from datasets.homographies import TRAIN_PRESET
    from datasets.pairs import HomographyPairDataset
    from features.sift import create_sift
    from models.weights import load_carhynet
    cv2.setNumThreads(1)
    preset = replace(TRAIN_PRESET, perspective=perspective)
    pairs = HomographyPairDataset([Path(p) for p in paths], preset, tuple(size),
                                  photometric=photometric, seed=seed)
    return pairs, create_sift(), load_carhynet(carhynet_dir, device)


def describe_pair(item: dict, size, max_keypoints: int, sift, carhynet, device: str = "cpu"
                  ) -> dict:
    """SIFT (strongest K), patches and CAR-HyNet descriptors of both views of a pair item
    (``HomographyPairDataset``'s image0 / image1 / H_0to1); patches and descriptors are
    computed on ``device``. Returns the record ``build_training_pair`` takes (with the SIFT
    sizes, ksize{k})."""
    from features.patches import extract_patches
    from features.sift import detect_sift
    from models.carhynet import describe_patches
    record = {"H": item["H_0to1"].numpy(), "size": tuple(size)}
    for k in ("0", "1"):
        image = item[f"image{k}"].numpy()
        kp = detect_sift(image, max_keypoints, sift)
        patches = extract_patches(image, kp, device=device)
        record[f"kpts{k}"] = kp.xy.astype(np.float32)
        record[f"ksize{k}"] = kp.size.astype(np.float32)
        record[f"desc{k}"] = describe_patches(carhynet, patches, device)
    return record


class OnlineMatcherPairs(torch.utils.data.IterableDataset):
    """Iterate one rank's training pairs for one epoch, computing each from its image.

    paths: training images; carhynet_dir: folder with car_hynet.pt (loaded in the worker);
    graph / graph_params: the training graph (``graph.builders.build_graph`` name and kwargs);
    positive_px, near_px: the labels' radius and the imprecise partners' (``build_training_pair``);
    perspective: the homographies' perspective term (0: the TRAIN preset's, 0.0008: TEST's).
    """

    def __init__(self, paths: Sequence[Path], carhynet_dir, *, size=(640, 480),
                 max_keypoints: int = 1024, photometric: bool = True, graph: str = "agc",
                 graph_params: dict | None = None, seed: int = 0, epoch: int = 0,
                 rank: int = 0, world: int = 1, start: int = 0, positive_px: float = 3.0,
                 near_px: float = 0.0, perspective: float = 0.0):
        super().__init__()
        self.perspective = perspective
        self.paths = [Path(p) for p in paths]
        self.carhynet_dir = carhynet_dir
        self.size, self.max_keypoints, self.photometric = tuple(size), max_keypoints, photometric
        self.graph, self.graph_params = graph, dict(graph_params or {})
        self.positive_px, self.near_px = positive_px, near_px
        self.seed, self.epoch, self.rank, self.world, self.start = seed, epoch, rank, world, start
        self._front_end = None

    def __len__(self) -> int:
        return max(0, len(self.paths) // self.world - self.start)

    def _setup(self):
        """Heavy state, made in the process that iterates (the DataLoader worker)."""
        pairs, sift, carhynet = make_front_end(self.paths, self.carhynet_dir, self.size,
                                               self.photometric, self.seed,
                                               perspective=self.perspective)
        pairs.set_epoch(self.epoch)
        self._front_end = (pairs, sift, carhynet)

    def describe(self, index: int) -> dict:
        """The described pair of image ``index`` in this epoch (before graphs and GT)."""
        if self._front_end is None:
            self._setup()
        pairs, sift, carhynet = self._front_end
        return describe_pair(pairs[index], self.size, self.max_keypoints, sift, carhynet)

    def __iter__(self) -> Iterator[dict]:
        order = shard_indices(len(self.paths), self.epoch, self.seed, self.rank, self.world)
        for index in order[self.start:]:
            pair = build_training_pair(self.describe(int(index)), self.max_keypoints,
                                       self.graph, self.graph_params, self.positive_px,
                                       self.near_px)
            pair["index"] = int(index)
            yield pair


def online_loader(dataset: torch.utils.data.IterableDataset, workers: int = 1,
                  prefetch: int = 4):
    """DataLoader over ``dataset`` (matcher pairs, or CAR-HyNet batches of
    ``datasets.online_patches``): items are made in ``workers`` spawned processes (1 thread
    each, so the trainer keeps the cores), one item each, in the dataset's order."""
    if workers <= 0:
        return iter(dataset)
    if workers > 1:
        raise ValueError("online pairs use one worker per training process (order is exact)")
    # The loader's own generator seeds its worker: drawing that seed from the global torch
    # generator (the default) would shift the trainer's dropout masks by one draw per loader
    # made, and a resumed run makes one more loader than the run it continues.
    loader = torch.utils.data.DataLoader(dataset, batch_size=None, num_workers=workers,
                                         prefetch_factor=prefetch, multiprocessing_context="spawn",
                                         collate_fn=_as_is, worker_init_fn=_start_worker,
                                         generator=torch.Generator().manual_seed(0))
    return _iterate_with_a_quiet_worker(loader)


def _start_worker(worker_id: int) -> None:
    from matching.cli import one_line_warnings
    from common.interrupt import die_with_parent, leave_process_group
    one_line_warnings()                  # a skipped image: one line, not two
    leave_process_group()                # the trainer's Ctrl-C / SIGTERM are for it alone
    die_with_parent()                    # ... and a trainer killed outright takes it along


def _iterate_with_a_quiet_worker(loader) -> Iterator:
    """``loader``'s items. Its worker ignores Ctrl-C and SIGTERM from its start until it has
    left the trainer's process group (common/interrupt.py): the trainer stops it, saves its
    step, and the worker prints nothing."""
    from common.interrupt import signals_ignored
    with signals_ignored(signal.SIGINT, signal.SIGTERM):
        items = iter(loader)             # the worker process starts here
    try:
        yield from items
    except Exception as exc:             # noqa: BLE001 - re-raised, as its own type
        raise worker_error(exc) from None


def worker_error(exc: Exception) -> Exception:
    """The worker's own error, as one line: torch re-raises it in the trainer as its type
    with "Caught X in DataLoader worker process 0." and the worker's whole traceback as the
    message, which train.py's one-line report printed, 20 lines of it."""
    lines = [line for line in str(exc).splitlines() if line.strip()]
    if "Original Traceback (most recent call last):" not in lines:
        return exc
    message = lines[-1].partition(": ")[2] or lines[-1]     # "module.Type: message"
    try:
        return type(exc)(f"{message} (in the pair worker)")
    except Exception:                    # noqa: BLE001 - a type that takes other arguments
        return exc


def _as_is(item):
    """Keep the pair as the worker made it (the default collate would turn arrays to tensors)."""
    return item
