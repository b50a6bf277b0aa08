"""Cosine similarities c_ij of keypoint descriptors (Eq. 1), computed block by block.

Every c_ij used anywhere in ``graph/`` — for γ and for the edge test — comes out of
:func:`similarity_blocks`, in both the fast AGC and the oracle. Reusing one routine
with the same block boundaries makes the values bit-identical between the two, which
a plain ``D @ D.T`` against a per-pair dot product would not guarantee (BLAS kernels
round differently for different shapes). Values are float32, as in the reference
(torch on CPU).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

# Elements per similarity block (float32): ~16 MB, whatever N is.
BLOCK_ELEMENTS = 1 << 22


def unit_descriptors(descriptors: np.ndarray) -> torch.Tensor:
    """L2-normalise descriptors; a zero descriptor stays zero (similarity 0 to all).

    Args:
        descriptors: (N, D) any real dtype.

    Returns:
        (N, D) float32 contiguous CPU tensor.
    """
    desc = np.asarray(descriptors, dtype=np.float64)
    norms = np.linalg.norm(desc, axis=1, keepdims=True)
    unit = np.divide(desc, norms, out=np.zeros_like(desc), where=norms > 0)
    # clone() moves the data into torch's 64-byte-aligned allocator, so every caller
    # hands the BLAS identically aligned rows (MKL may round differently otherwise).
    return torch.from_numpy(np.ascontiguousarray(unit, dtype=np.float32)).clone()


def block_rows(num_points: int) -> int:
    """Rows per similarity block for N points (a function of N only)."""
    return max(1, min(num_points, BLOCK_ELEMENTS // max(num_points, 1)))


def similarity_blocks(unit: torch.Tensor) -> Iterator[tuple[int, int, np.ndarray]]:
    """Yield the upper triangle of the cosine-similarity matrix in row blocks.

    Args:
        unit: (N, D) float32 unit descriptors from :func:`unit_descriptors`.

    Yields:
        (a, b, S): rows a..b−1, with S (b−a, N−a) float32 where S[r, c] = c_{a+r, a+c}
        for c > r and nan on and below the diagonal (those are not pairs i < j).
    """
    n = unit.shape[0]
    rows = block_rows(n)
    lower = np.tril(np.ones((rows, rows), dtype=bool))
    # One reused output buffer: fresh 16 MB arrays per block cost more in page
    # faults than the masking itself. Each yielded block is valid until the next.
    buffer = torch.empty(rows * n, dtype=torch.float32)
    with torch.no_grad():
        for a in range(0, n, rows):
            b = min(n, a + rows)
            h, w = b - a, n - a
            out = buffer[: h * w].view(h, w)
            torch.mm(unit[a:b], unit[a:].T, out=out)
            block = out.numpy()
            block[:, :h][lower[:h, :h]] = np.nan
            yield a, b, block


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
