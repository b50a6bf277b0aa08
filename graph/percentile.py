"""Exact γ of Eq. (2) over all n(n−1)/2 pairs without holding them in memory.

γ is the linear interpolation at rank r = α/100·(k−1) of the sorted similarities
(numpy.percentile's "linear" method). Only the two order statistics at ⌊r⌋ and
⌊r⌋+1 are needed, so the values are streamed block by block:

1. A random sample brackets the two ranks by a value interval [lo, hi). The sample
   may come in clusters (rows: all pairs of a few random points, which one small
   GEMM gives); the bracket's width then follows the spread between the rows.
2. One pass over the blocks counts the values below lo and keeps those inside.
3. If the inside set is too large to keep, the pass histograms it instead over its
   float32 bit patterns (an order-preserving integer key), and the next pass narrows
   to the bins holding the ranks; bins of width one key hold a single value, so at
   most a few passes are ever needed. If the bracket missed a rank it is widened.

The answer is exact; the sample only decides how many passes it takes (usually one).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable

import numpy as np

_KEY_MIN = -(2**31)  # below every float32 key
_KEY_MAX = 2**31  # exclusive, above every float32 key
_NUM_BINS = 1 << 16
_Z = 5.0  # sampling bracket half-width in standard errors
_SAMPLE_SIZE = 1 << 18  # sample values asked for (fewer when there are fewer pairs)
_SAMPLE_ABOVE = 1 << 18  # sample only when there are more pairs than this (or cap)


def percentile_ranks(num_values: int, alpha: float) -> tuple[int, int, float]:
    """Ranks (⌊r⌋, ⌊r⌋+1 clipped) and fractional part of r = α/100·(k−1).

    The arithmetic mirrors numpy.percentile (q/100 first, then (k−1)·q), so the
    interpolation weight is the same float.
    """
    virtual = (num_values - 1) * float(np.true_divide(alpha, 100))
    if virtual >= num_values - 1:
        return num_values - 1, num_values - 1, 0.0
    r0 = int(math.floor(virtual))
    return r0, r0 + 1, virtual - r0


def interpolate(lo_value: np.floating, hi_value: np.floating, frac: float) -> float:
    """Eq. (2): (1−{r})·c_⌊r⌋ + {r}·c_⌊r⌋+1, rounded exactly as numpy.percentile does.

    numpy.quantile of the two-element array at q = {r} runs numpy's own lerp on the
    same operands and weight, so the result equals numpy.percentile over all values.
    """
    pair = np.array([lo_value, hi_value])
    return float(np.quantile(pair, frac))


def float_keys(values: np.ndarray) -> np.ndarray:
    """Order-preserving int64 keys of float32 values (−0 is folded onto +0)."""
    bits = (values.astype(np.float32) + np.float32(0.0)).view(np.int32)
    return (bits ^ ((bits >> 31) & np.int32(0x7FFFFFFF))).astype(np.int64)


def key_to_float(key: int) -> float:
    """Float bound equivalent to key bound ``key`` (±inf beyond the finite floats)."""
    inf_key = int(float_keys(np.array([np.inf], np.float32))[0])
    if key > inf_key:
        return math.inf
    if key < -inf_key - 1:
        return -math.inf
    k = np.array([key], dtype=np.int64).astype(np.int32)
    bits = k ^ ((k >> 31) & np.int32(0x7FFFFFFF))
    return float(bits.view(np.float32)[0])


_buffers = threading.local()  # per-thread comparison masks, reused across blocks


def _masks(shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    size = math.prod(shape)
    store = getattr(_buffers, "masks", None)
    if store is None or store.shape[1] < size:
        store = _buffers.masks = np.empty((2, size), dtype=bool)
    return store[0, :size].reshape(shape), store[1, :size].reshape(shape)


def _scan(values: np.ndarray, lo: float, hi: float) -> tuple[int, np.ndarray]:
    """Count of ``values`` below lo and the values in [lo, hi) (nan is neither).

    Two comparisons and one sparse selection: the inside set is a thin slice, so
    selecting it is much cheaper than selecting everything below hi first.
    """
    below_lo, inside = _masks(values.shape)
    np.less(values, lo, out=below_lo)
    np.less(values, hi, out=inside)
    np.logical_xor(inside, below_lo, out=inside)  # lo ≤ hi: below lo ⊂ below hi
    return int(np.count_nonzero(below_lo)), values[inside]


class _Pass:
    """One streaming pass: count values below [lo, hi); keep or histogram the inside."""

    def __init__(self, key_lo: int, key_hi: int, cap: int):
        self.key_lo, self.key_hi = key_lo, key_hi
        self.lo = key_to_float(key_lo)
        self.hi = key_to_float(key_hi)
        self.width = max(1, -(-(key_hi - key_lo) // _NUM_BINS))  # ceil division
        self.cap = cap
        self.below = 0
        self.inside = 0
        self.kept: list[np.ndarray] | None = []
        self.hist: np.ndarray | None = None

    def scan(self, block: np.ndarray) -> tuple[int, np.ndarray]:
        """What one block adds to the pass; safe to call from several threads."""
        return _scan(block, self.lo, self.hi)

    def merge(self, result: tuple[int, np.ndarray]) -> None:
        """Account for one :meth:`scan` result (one thread at a time)."""
        below, inside = result
        self.below += below
        self.inside += inside.size
        if self.kept is not None:
            self.kept.append(inside)
            if self.inside > self.cap:
                self._switch_to_histogram()
        else:
            self._histogram(inside)

    def _switch_to_histogram(self) -> None:
        kept, self.kept = self.kept, None
        self.hist = np.zeros(_NUM_BINS, dtype=np.int64)
        for values in kept:
            self._histogram(values)

    def _histogram(self, values: np.ndarray) -> None:
        bins = (float_keys(values) - self.key_lo) // self.width
        self.hist += np.bincount(bins, minlength=_NUM_BINS)[:_NUM_BINS]


class PairPercentile:
    """Drive the passes that find γ over k pairs whose values arrive in blocks.

    Args:
        num_values: k, the number of pairs.
        alpha: percentile α in [0, 100].
        sample: callable m → about m approximate values of random pairs, or None
            to start from the whole value range. A 1-D result is m independent
            pairs; a 2-D result is clusters, one per row (e.g. all pairs of a few
            random points), each row a uniform draw, nan where there is no pair.
        cap: most values kept in memory during a pass.

    Blocks are fed with :meth:`add`, or scanned in parallel with :meth:`scan` and
    then passed to :meth:`merge` in any order.
    """

    def __init__(
        self,
        num_values: int,
        alpha: float,
        sample: Callable[[int], np.ndarray] | None,
        cap: int = 1 << 21,
    ):
        self.k = num_values
        self.r0, self.r1, self.frac = percentile_ranks(num_values, alpha)
        self.cap = cap
        self.values: dict[int, np.float32] = {}
        self.passes = 0
        key_lo, key_hi = _KEY_MIN, _KEY_MAX
        if sample is not None and num_values > min(cap, _SAMPLE_ABOVE):
            key_lo, key_hi = self._sample_bracket(sample)
        self.current = _Pass(key_lo, key_hi, cap)

    @property
    def done(self) -> bool:
        return self.r0 in self.values and self.r1 in self.values

    @property
    def gamma(self) -> float:
        """γ of Eq. (2); call once :attr:`done` is True."""
        return interpolate(self.values[self.r0], self.values[self.r1], self.frac)

    def add(self, block: np.ndarray) -> None:
        """Feed one block of values of the current pass (nan = not a pair)."""
        self.current.merge(self.current.scan(block))

    def scan(self, block: np.ndarray) -> tuple[int, np.ndarray]:
        """Thread-safe part of :meth:`add` for one block of the current pass."""
        return self.current.scan(block)

    def merge(self, result: tuple[int, np.ndarray]) -> None:
        """Account for a :meth:`scan` result of the current pass."""
        self.current.merge(result)

    def finish_pass(self) -> None:
        """Resolve what the pass found and set up the next pass if needed."""
        self.passes += 1
        p = self.current
        ranks = [r for r in (self.r0, self.r1) if r not in self.values]
        missed_low = any(r < p.below for r in ranks)
        missed_high = any(r >= p.below + p.inside for r in ranks)
        if missed_low or missed_high:
            # The bracket missed: widen it on the side of the missing rank.
            key_lo = _KEY_MIN if missed_low else p.key_lo
            key_hi = _KEY_MAX if missed_high else p.key_hi
            self.current = _Pass(key_lo, key_hi, self.cap)
            return
        if p.kept is not None:
            self._select_from_kept(p, ranks)
        else:
            self._narrow(p, ranks)

    def _select_from_kept(self, p: _Pass, ranks: list[int]) -> None:
        inside = np.concatenate(p.kept) if p.kept else np.zeros(0, np.float32)
        local = [r - p.below for r in ranks]
        part = np.partition(inside, local)
        for r, t in zip(ranks, local):
            self.values[r] = part[t]

    def _narrow(self, p: _Pass, ranks: list[int]) -> None:
        cum = np.cumsum(p.hist)
        bins = [int(np.searchsorted(cum, r - p.below, side="right")) for r in ranks]
        if p.width == 1:
            # Each bin is one key, i.e. one float value: read the ranks off directly.
            for r, b in zip(ranks, bins):
                self.values[r] = np.float32(key_to_float(p.key_lo + b))
            return
        key_lo = p.key_lo + min(bins) * p.width
        key_hi = min(p.key_hi, p.key_lo + (max(bins) + 1) * p.width)
        self.current = _Pass(key_lo, key_hi, self.cap)

    def _sample_bracket(self, sample: Callable[[int], np.ndarray]) -> tuple[int, int]:
        """Key interval that holds ranks r0..r1 with high probability.

        The sample fraction below a value is a mean over the sample's rows, so its
        standard error is the spread of the per-row fractions over √rows (for one
        pair per row that is the binomial √(p(1−p)/m)). The bracket reaches _Z
        standard errors past each rank's sample quantile.
        """
        rows = np.asarray(sample(min(self.k, _SAMPLE_SIZE)), dtype=np.float32)
        rows = rows.reshape(rows.shape[0], -1)
        values = rows[~np.isnan(rows)]
        m = values.size
        if m == 0:
            return _KEY_MIN, _KEY_MAX
        p0, p1 = self.r0 / self.k, (self.r1 + 1) / self.k
        i0, i1 = (min(m - 1, int(p * m)) for p in (p0, p1))
        part = np.partition(values, [i0, i1])
        q0, q1 = part[i0], part[i1]
        lo_p = p0 - _Z * self._std_error(rows, q0, p0, m)
        hi_p = p1 + _Z * self._std_error(rows, q1, p1, m)
        lo_idx = math.floor(m * lo_p) - 2
        hi_idx = math.ceil(m * hi_p) + 2
        picks = [i for i in (lo_idx, hi_idx) if 0 <= i < m]
        if picks:
            part = np.partition(part, picks)
        key_lo, key_hi = _KEY_MIN, _KEY_MAX
        if 0 <= lo_idx < m:
            key_lo = int(float_keys(part[lo_idx : lo_idx + 1])[0])
        if 0 <= hi_idx < m:
            key_hi = int(float_keys(part[hi_idx : hi_idx + 1])[0]) + 1
        return key_lo, key_hi

    @staticmethod
    def _std_error(rows: np.ndarray, q: np.float32, p: float, m: int) -> float:
        """Standard error of the sample fraction below q (at least the binomial)."""
        valid = ~np.isnan(rows)
        counts = valid.sum(axis=1)
        used = counts > 0
        frac = (rows < q).sum(axis=1)[used] / counts[used]
        binomial = math.sqrt(max(p * (1 - p), 1.0 / m) / m)
        if frac.size < 2:
            return binomial
        return max(binomial, float(np.std(frac, ddof=1)) / math.sqrt(frac.size))


def run_passes(
    tracker: PairPercentile, blocks: Callable[[], Iterable[np.ndarray]]
) -> int:
    """Run passes until γ is resolved; each ``blocks()`` call yields the same values.

    Returns:
        Number of passes made.
    """
    while not tracker.done:
        for block in blocks():
            tracker.add(block)
        tracker.finish_pass()
    return tracker.passes
