"""Medians and a percentile of the small arrays removal works on, without NumPy's generic machinery.

``np.median`` and ``np.percentile`` cost 15-70 microseconds each on a few hundred
values, nearly all of it argument handling; removal calls them several times per
detection. These give the same numbers (bit for bit: the same partition and the
same arithmetic, in the array's dtype, as NumPy's ``median`` and ``linear`` percentile)
for finite input, which is what removal has (scans and depth images are
filtered to finite values before they get here).
"""

from __future__ import annotations

import numpy as np

__all__ = ["column_medians", "sorted_percentile"]


def column_medians(values: np.ndarray) -> np.ndarray:
    """``np.median(values, axis=0)`` of an N x D array (N >= 1, finite)."""
    n = len(values)
    half = n // 2
    if n % 2:
        return np.partition(values, half, axis=0)[half]
    parted = np.partition(values, (half - 1, half), axis=0)
    # np.mean of the two middle rows: their sum in the array's dtype, divided by 2.
    return (parted[half - 1] + parted[half]) / 2


def sorted_percentile(ascending: np.ndarray, q: float) -> float:
    """``float(np.percentile(ascending, q))`` of an already sorted 1-D array (linear method, finite)."""
    n = len(ascending)
    virtual = n * (q / 100.0) + (1.0 + (q / 100.0) * -1.0) - 1.0  # NumPy's virtual index, alpha = beta = 1
    previous = int(np.floor(virtual))
    previous = min(max(previous, 0), n - 1)
    following = min(previous + 1, n - 1)
    gamma = virtual - np.floor(virtual) if 0 <= virtual <= n - 1 else 0.0
    a, b = ascending[previous], ascending[following]
    # NumPy's _lerp, in the array's dtype (gamma is cast to it): from the nearer end.
    difference = b - a
    if gamma >= 0.5:
        return float(b - difference * ascending.dtype.type(1.0 - gamma))
    return float(a + difference * ascending.dtype.type(gamma))
