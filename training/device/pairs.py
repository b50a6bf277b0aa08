"""The device run's training pairs: a process pool makes them, in any order.

Each worker warps an image, runs SIFT, cuts patches and describes them with the frozen
CAR-HyNet (on the GPU there), and builds the training graphs and the ground truth;
``PairPipeline`` keeps the pool busy and hands back the finished pairs.
"""
from __future__ import annotations

import collections
import signal
import time

import numpy as np
import torch


_WORKER: dict = {}


def init_worker(paths: list[str], size, max_keypoints: int, carhynet_dir: str, device: str,
                 graph: str, graph_params: dict, seed: int) -> None:
    """Per-process front end: the pair maker, SIFT and CAR-HyNet (on ``device``).

    A failure is kept, not raised: a Pool replaces a worker whose initialiser raised, again
    and again, and its jobs then wait forever. Kept, it fails this worker's jobs
    (``make_pair``), which the pipeline counts and reports."""
    from datasets.online_pairs import make_front_end
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the main process' to handle
    torch.set_num_threads(1)
    try:
        pairs, sift, carhynet = make_front_end(paths, carhynet_dir, size, True, seed, device)
    except Exception as exc:
        _WORKER["error"] = f"pair worker could not start: {type(exc).__name__}: {exc}"
        return
    _WORKER.update(pairs=pairs, sift=sift, carhynet=carhynet, device=device, size=tuple(size),
                   max_keypoints=max_keypoints, graph=graph, graph_params=graph_params)


def make_pair(task: tuple[int, int]) -> dict:
    """(image index, visit) -> a training pair: a new homography and photometric change for
    every visit of an image (the visit is the pair maker's epoch)."""
    from datasets.online_pairs import build_training_pair, describe_pair
    index, visit = task
    w = _WORKER
    if "error" in w:       # a plain RuntimeError: the main process must be able to unpickle it
        raise RuntimeError(w["error"])
    w["pairs"].set_epoch(visit)
    record = describe_pair(w["pairs"][index], w["size"], w["max_keypoints"], w["sift"],
                           w["carhynet"], w["device"])
    pair = build_training_pair(record, w["max_keypoints"], w["graph"], w["graph_params"])
    pair.update(index=index, visit=visit)
    return pair


class PairError(RuntimeError):
    """The pool makes no usable pairs: too many failed, or none came before the deadline."""


class PairPipeline:
    """Keeps ``depth`` pair jobs in flight in a process pool; hands back the finished ones.

    Images are visited in a new seeded order every pass, each visit with a new warp.
    """

    def __init__(self, pool, count: int, depth: int, seed: int):
        self.pool, self.count, self.depth = pool, count, depth
        self.rng = np.random.default_rng(seed)
        self.pending: collections.deque = collections.deque()
        self.visit, self.order = -1, []
        self.made, self.failed, self.last_error = 0, 0, None

    def _next_task(self) -> tuple[int, int]:
        if not self.order:
            self.visit += 1
            self.order = list(self.rng.permutation(self.count))
        return int(self.order.pop()), self.visit

    def fill(self) -> None:
        while len(self.pending) < self.depth:
            self.pending.append(self.pool.apply_async(make_pair, (self._next_task(),)))

    def ready(self, block: bool = False, deadline: float | None = None) -> list[dict]:
        """Finished pairs, oldest first; with ``block`` waits for at least one, until
        ``deadline`` (perf_counter) at most: a worker that died takes its job with it, and
        waiting for that job must not outlive the device call."""
        self.fill()
        if block:
            timeout = None if deadline is None else max(0.0, deadline - time.perf_counter())
            self.pending[0].wait(timeout)
            if not self.pending[0].ready():
                raise PairError(f"no pair came before the deadline ({self.made} made, "
                                f"{self.failed} failed; last error: {self.last_error})")
        done = []
        while self.pending and self.pending[0].ready():
            try:
                done.append(self.pending.popleft().get())
            except Exception as exc:        # one bad image must not end a device call
                self.failed += 1
                self.last_error = repr(exc)
                if self.failed > max(10, self.made):
                    raise PairError(f"{self.failed} pairs failed, {self.made} made; "
                                    f"last: {self.last_error}") from exc
        self.made += len(done)
        self.fill()
        return done
