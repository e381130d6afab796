"""Per-sample windows: the ring a service keeps when it runs until stopped.

Sample k lives at row ``k % len``; :func:`unroll` puts a ring back in sample
order after the loop (outside it: it allocates).
"""

from __future__ import annotations

import numpy as np

__all__ = ["unroll"]


def unroll(arr: np.ndarray, end: int) -> tuple[np.ndarray, int]:
    """A ring of per-sample rows (sample k at row k % len) in sample order.

    Parameters
    ----------
    arr : ndarray
        The ring, first axis the rows.
    end : int
        One past the newest sample written.

    Returns
    -------
    (ndarray, int)
        The rows in sample order and the sample of row 0. A ring that never wrapped
        (``end <= len``) is returned as it is, with row 0 = sample 0.
    """
    n = arr.shape[0]
    if end <= n:
        return arr, 0
    return np.roll(arr, -(end % n), axis=0), end - n
