"""Sets of sequence numbers kept as sorted, disjoint, inclusive ranges ``[lo, hi]``.

A run's frames carry consecutive sequence numbers, so what a recorder holds, and
what it misses, is a handful of ranges however long the run: memory grows with
the number of gaps, not with the number of frames. Frames arrive nearly in
order, so :meth:`SeqRanges.add` is O(1) for the usual case (extend the last
range) and O(log n) otherwise.
"""

from __future__ import annotations

import bisect
from typing import Iterable

import numpy as np

__all__ = ["SeqRanges", "ranges_of", "missing_ranges", "count_in"]


class SeqRanges:
    """An incrementally built set of non-negative integers, as ranges."""

    __slots__ = ("_lo", "_hi", "count")

    def __init__(self) -> None:
        self._lo: list[int] = []
        self._hi: list[int] = []
        #: distinct members
        self.count = 0

    def add(self, s: int) -> bool:
        """Add ``s``; returns False if it was already a member."""
        lo, hi = self._lo, self._hi
        if hi and hi[-1] + 1 == s:  # the usual case: the next in order
            hi[-1] = s
            self.count += 1
            return True
        i = bisect.bisect_right(lo, s) - 1
        if i >= 0 and s <= hi[i]:
            return False
        left = i >= 0 and hi[i] + 1 == s
        right = i + 1 < len(lo) and lo[i + 1] - 1 == s
        if left and right:
            hi[i] = hi[i + 1]
            del lo[i + 1], hi[i + 1]
        elif left:
            hi[i] = s
        elif right:
            lo[i + 1] = s
        else:
            lo.insert(i + 1, s)
            hi.insert(i + 1, s)
        self.count += 1
        return True

    def ranges(self) -> list[list[int]]:
        """The members as ``[[lo, hi], ...]`` (inclusive, sorted, disjoint)."""
        return [[a, b] for a, b in zip(self._lo, self._hi)]


def ranges_of(seqs: Iterable[int] | np.ndarray) -> list[list[int]]:
    """The ranges of a collection of sequence numbers (duplicates ignored)."""
    a = np.unique(np.asarray(list(seqs) if not isinstance(seqs, np.ndarray) else seqs, dtype=np.int64))
    if a.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(a) != 1)
    starts = np.concatenate(([a[0]], a[breaks + 1]))
    ends = np.concatenate((a[breaks], [a[-1]]))
    return [[int(s), int(e)] for s, e in zip(starts, ends)]


def count_in(ranges: list[list[int]]) -> int:
    """Number of members of a range list."""
    return sum(b - a + 1 for a, b in ranges)


def missing_ranges(expected: list[list[int]], have: list[list[int]]) -> list[list[int]]:
    """``expected`` minus ``have``, as ranges (both inclusive range lists, sorted)."""
    out: list[list[int]] = []
    j = 0
    for lo, hi in expected:
        cur = lo
        while j < len(have) and have[j][1] < cur:
            j += 1
        k = j
        while cur <= hi:
            if k < len(have) and have[k][0] <= cur <= have[k][1]:
                cur = have[k][1] + 1
                k += 1
            elif k < len(have) and have[k][0] <= hi:
                out.append([cur, have[k][0] - 1])
                cur = have[k][1] + 1
                k += 1
            else:
                out.append([cur, hi])
                break
    return out
