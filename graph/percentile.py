"""Exact γ of Eq. (2) over all n(n−1)/2 pairs without holding them in memory.

γ is the linear interpolation at rank r = α/100·(k−1) of the sorted similarities
(numpy.percentile's "linear" method). Only the two order statistics at ⌊r⌋ and
⌊r⌋+1 are needed, so the values are streamed block by block:

1. A random sample of pairs brackets the two ranks by a value interval [lo, hi).
2. One pass over the blocks counts the values below lo and keeps those inside.
3. If the inside set is too large to keep, the pass histograms it instead over its
   float32 bit patterns (an order-preserving integer key), and the next pass narrows
   to the bins holding the ranks; bins of width one key hold a single value, so at
   most a few passes are ever needed. If the bracket missed a rank it is widened.

The answer is exact; the sample only decides how many passes it takes (usually one).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import numpy as np

_KEY_MIN = -(2**31)  # below every float32 key
_KEY_MAX = 2**31  # exclusive, above every float32 key
_NUM_BINS = 1 << 16
_Z = 5.0  # sampling bracket half-width in standard deviations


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
        self._mask: np.ndarray | None = None  # reused comparison buffer

    def add(self, block: np.ndarray) -> None:
        """Account for one block (nan entries are ignored by every comparison)."""
        if self._mask is None or self._mask.size < block.size:
            self._mask = np.empty(block.size, dtype=bool)
        below_hi = np.less(block.ravel(), self.hi, out=self._mask[: block.size])
        small = block.ravel()[np.flatnonzero(below_hi)]
        if math.isinf(self.lo):
            inside = small
        else:
            self.below += int(np.count_nonzero(small < self.lo))
            inside = small[small >= self.lo]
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
        sample: callable m → (m,) approximate values of m random pairs, or None to
            start from the whole value range.
        cap: most values kept in memory during a pass.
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
        if sample is not None and num_values > cap:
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
        self.current.add(block)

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
        """Key interval that holds ranks r0..r1 with high probability."""
        p0, p1 = self.r0 / self.k, (self.r1 + 1) / self.k
        spread = max(p0 * (1 - p0), p1 * (1 - p1), 1.0 / self.k)
        # Enough samples that the bracket holds about cap/2 values.
        wanted = (4 * _Z * self.k / self.cap) ** 2 * spread
        m = int(min(self.k, 1 << 22, max(1 << 14, wanted)))
        values = np.sort(np.asarray(sample(m), dtype=np.float32))
        lo_idx = math.floor(m * p0 - _Z * math.sqrt(m * p0 * (1 - p0)) - 2)
        hi_idx = math.ceil(m * p1 + _Z * math.sqrt(m * p1 * (1 - p1)) + 2)
        key_lo, key_hi = _KEY_MIN, _KEY_MAX
        if lo_idx >= 0:
            key_lo = int(float_keys(values[lo_idx : lo_idx + 1])[0])
        if hi_idx < m:
            key_hi = int(float_keys(values[hi_idx : hi_idx + 1])[0]) + 1
        return key_lo, key_hi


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
