"""Cosine similarities c_ij of keypoint descriptors (Eq. 1), computed block by block.

Every c_ij used anywhere in ``graph/`` — for γ and for the edge test — comes out of
:func:`similarity_blocks`, in both the fast AGC and the oracle. Reusing one routine
with the same block boundaries makes the values bit-identical between the two, which
a plain ``D @ D.T`` against a per-pair dot product would not guarantee (BLAS kernels
round differently for different shapes). Values are float32, as in the reference
(torch on CPU).

Every block is computed by one single-threaded GEMM (:func:`one_torch_thread`), so
its values cannot depend on the thread count either; the fast AGC gets its
parallelism by computing different blocks in different threads
(:func:`map_similarity_blocks`).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from functools import lru_cache
from typing import TypeVar

import numpy as np
import torch

T = TypeVar("T")
_thread_lock = threading.Lock()
_depth = 0  # active one_torch_thread() contexts
_saved_threads = 1

# Elements per similarity block (float32): 4 MB, whatever N is. Blocks this small keep
# the GEMM output in cache while it is scanned (measured fastest of 1-32 MB at N=10k).
BLOCK_ELEMENTS = 1 << 20
MIN_BLOCKS = 8
PARALLEL_PAIRS = 1 << 18  # below this many pairs, threads cost more than they save


def unit_descriptors(descriptors: np.ndarray) -> torch.Tensor:
    """L2-normalise descriptors; a zero descriptor stays zero (similarity 0 to all).

    Args:
        descriptors: (N, D) any real dtype.

    Returns:
        (N, D) float32 contiguous CPU tensor.
    """
    desc = np.asarray(descriptors, dtype=np.float64)
    norms = np.sqrt(np.einsum("ij,ij->i", desc, desc))[:, None]  # 2× np.linalg.norm
    # Zero rows divide by one and stay zero; float64 division, then one rounding.
    unit = desc / np.where(norms > 0, norms, 1.0)
    # torch's own allocator (64-byte aligned) receives the float32 copy, so every
    # caller hands the BLAS identically aligned rows (MKL may round differently).
    return torch.from_numpy(unit).to(torch.float32)


def block_rows(num_points: int) -> int:
    """Rows per similarity block for N points (a function of N only).

    At most BLOCK_ELEMENTS values per block. From PARALLEL_PAIRS pairs on, at least
    MIN_BLOCKS blocks, so that several threads have blocks to share even for a few
    thousand points; below that, as few blocks as possible (each costs a call).
    """
    n = max(num_points, 1)
    rows = min(n, BLOCK_ELEMENTS // n)
    if n * (n - 1) // 2 >= PARALLEL_PAIRS:
        rows = min(rows, -(-n // MIN_BLOCKS))
    return max(1, rows)


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run torch single-threaded inside (nested and concurrent uses are counted).

    torch's intra-op setting is process-wide: the first entry saves it, the last
    exit restores it. Threads that first use torch inside start single-threaded.
    """
    global _depth, _saved_threads
    with _thread_lock:
        if _depth == 0:
            _saved_threads = torch.get_num_threads()
            torch.set_num_threads(1)
        _depth += 1
    try:
        yield
    finally:
        with _thread_lock:
            _depth -= 1
            if _depth == 0:
                torch.set_num_threads(_saved_threads)


@lru_cache(maxsize=8)
def _lower_triangle(h: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices on and below the diagonal of an h×h square (cached: h takes ~2 values)."""
    return np.tril_indices(h)


def block_ranges(num_points: int) -> list[tuple[int, int]]:
    """Row ranges [a, b) of the similarity blocks (a function of N only)."""
    rows = block_rows(num_points)
    return [(a, min(num_points, a + rows)) for a in range(0, num_points, rows)]


def similarity_block(
    unit: torch.Tensor, columns: torch.Tensor, a: int, b: int, buffer: torch.Tensor
) -> np.ndarray:
    """Rows a..b−1 of the upper triangle; call with torch single-threaded.

    Args:
        unit: (N, D) float32 unit descriptors from :func:`unit_descriptors`.
        columns: (D, N) contiguous transpose of ``unit`` (a plain GEMM, ~12% faster
            than multiplying by ``unit.T``).
        buffer: float32 tensor of at least (b−a)·(N−a) elements, overwritten.

    Returns:
        S (b−a, N−a) float32, a view of ``buffer``: S[r, c] = c_{a+r, a+c} for c > r
        and nan on and below the diagonal (those are not pairs i < j).
    """
    n = unit.shape[0]
    h, w = b - a, n - a
    out = buffer[: h * w].view(h, w)
    with torch.no_grad():
        torch.mm(unit[a:b], columns[:, a:], out=out)
    block = out.numpy()
    block[_lower_triangle(h)] = np.nan
    return block


def similarity_blocks(unit: torch.Tensor) -> Iterator[tuple[int, int, np.ndarray]]:
    """Yield (a, b, S) for every block in order (see :func:`similarity_block`).

    One reused output buffer: a fresh array per block costs more in page faults
    than the masking itself. Each yielded block is valid until the next. torch runs
    single-threaded until the generator is exhausted or closed.
    """
    n = unit.shape[0]
    buffer = torch.empty(block_rows(n) * n, dtype=torch.float32)
    columns = unit.T.contiguous()
    with one_torch_thread():
        for a, b in block_ranges(n):
            yield a, b, similarity_block(unit, columns, a, b, buffer)


def map_similarity_blocks(
    unit: torch.Tensor,
    fn: Callable[[int, int, np.ndarray], T],
    workers: int,
) -> Iterator[T]:
    """fn(a, b, S) for every block, computed by ``workers`` threads, in block order.

    Each thread owns one buffer and works through every ``workers``-th block, so the
    GEMM and ``fn`` (numpy releases the GIL) of different blocks run in parallel.
    ``fn`` must be safe to call concurrently on different blocks.
    """
    n = unit.shape[0]
    ranges = block_ranges(n)
    workers = max(1, min(workers, len(ranges)))
    columns = unit.T.contiguous()

    def work(k: int) -> list[T]:
        buffer = torch.empty(block_rows(n) * n, dtype=torch.float32)
        return [
            fn(a, b, similarity_block(unit, columns, a, b, buffer))
            for a, b in ranges[k::workers]
        ]

    with one_torch_thread():
        if workers == 1:
            results = [work(0)]
        else:
            with ThreadPoolExecutor(workers) as pool:
                results = list(pool.map(work, range(workers)))
    for i in range(len(ranges)):
        yield results[i % workers][i // workers]


class CandidateGather:
    """Collect c_ij for given pairs while blocks stream past.

    Args:
        pairs: (C, 2) int64 pairs i < j sorted lexicographically.
    """

    def __init__(self, pairs: np.ndarray):
        self.pairs = pairs
        self.values = np.full(pairs.shape[0], np.nan, dtype=np.float32)

    def add(self, a: int, b: int, block: np.ndarray) -> None:
        """Take the values of the pairs whose first vertex lies in rows a..b−1."""
        lo, hi = np.searchsorted(self.pairs[:, 0], [a, b])
        if hi > lo:
            i, j = self.pairs[lo:hi, 0], self.pairs[lo:hi, 1]
            self.values[lo:hi] = block[i - a, j - a]
