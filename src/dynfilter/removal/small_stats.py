"""Medians and a percentile of the small arrays removal works on, without NumPy's generic machinery.

``np.median`` and ``np.percentile`` cost 15-70 microseconds each on a few hundred
values, nearly all of it argument handling; removal calls them several times per
detection. These give the same numbers (bit for bit: the same partition and the
same arithmetic, in the array's dtype, as NumPy's ``median`` and ``linear`` percentile)
for finite input, which is what removal has (scans and depth images are
filtered to finite values before they get here). Also the integer keys that sort many segments'
values in one sort, and a membership test of such keys.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "column_medians",
    "sorted_percentile",
    "sortable_keys",
    "key_values",
    "segment_column_medians",
    "segment_medians",
    "segment_row_medians",
    "sorted_members",
    "sorted_with_order",
    "split_by_counts",
]


def column_medians(values: np.ndarray) -> np.ndarray:
    """``np.median(values, axis=0)`` of an N x D array (N >= 1, finite)."""
    # Each column contiguous (a transposed copy) is partitioned in place: the same order statistics as
    # partitioning along axis 0, at half the cost.
    return _row_medians(values.T.copy())


def _row_medians(columns: np.ndarray) -> np.ndarray:
    """The median of each row of a D x N array (N >= 1; each row contiguous), which is partitioned in place."""
    n = columns.shape[1]
    half = n // 2
    if n % 2:
        columns.partition(half, axis=1)
        return columns[:, half]
    columns.partition((half - 1, half), axis=1)
    # np.mean of the two middle rows: their sum in the array's dtype, divided by 2.
    return (columns[:, half - 1] + columns[:, half]) / 2


def sorted_percentile(ascending: np.ndarray, q: float) -> float:
    """``float(np.percentile(ascending, q))`` of an already sorted 1-D array (linear method, finite)."""
    n = len(ascending)
    virtual = n * (q / 100.0) + (1.0 + (q / 100.0) * -1.0) - 1.0  # NumPy's virtual index, alpha = beta = 1
    # (math.floor of a Python float: np.floor's value, as an int)
    previous = min(max(math.floor(virtual), 0), n - 1)
    following = min(previous + 1, n - 1)
    gamma = virtual - math.floor(virtual) if 0 <= virtual <= n - 1 else 0.0
    a, b = ascending[previous], ascending[following]
    # NumPy's _lerp, in the array's dtype (gamma is cast to it): from the nearer end.
    difference = b - a
    if gamma >= 0.5:
        return float(b - difference * ascending.dtype.type(1.0 - gamma))
    return float(a + difference * ascending.dtype.type(gamma))


def sortable_keys(values: np.ndarray, segments: np.ndarray | None = None) -> np.ndarray:
    """int64 keys ordering float32 ``values`` by (segment, value): the segment in the high 32 bits, the
    value's bits made monotone (IEEE order) in the low ones -- one integer sort sorts every segment.
    Without ``segments``: all in segment 0."""
    bits = np.ascontiguousarray(values, dtype=np.float32).view(np.uint32)
    # Negative values: all bits flipped; others: the sign bit set (an XOR with a per-value mask).
    flip = (np.uint32(0) - (bits >> np.uint32(31))) | np.uint32(0x80000000)
    monotone = (bits ^ flip).astype(np.int64)
    if segments is None:
        return monotone
    return (segments.astype(np.int64) << 32) | monotone


def key_values(keys: np.ndarray) -> np.ndarray:
    """The float32 values of :func:`sortable_keys`' keys."""
    monotone = (keys & 0xFFFFFFFF).astype(np.uint32)
    flip = ((monotone >> np.uint32(31)) - np.uint32(1)) | np.uint32(0x80000000)
    return (monotone ^ flip).view(np.float32)


def segment_column_medians(values: np.ndarray, segments: np.ndarray, count: int) -> np.ndarray:
    """:func:`column_medians` of the rows of each segment (``segments``: N ascending ids in [0, count)),
    count x D; rows of empty segments are NaN. (A partition per segment: on a few hundred rows each that
    costs less than one sort of all of them.)"""
    return segment_row_medians(values.T.copy(), segments, count)


def segment_medians(columns: tuple[np.ndarray, ...], segments: np.ndarray, count: int) -> np.ndarray:
    """:func:`segment_column_medians` of the N x D array whose columns are the D 1-D arrays ``columns``
    (one dtype), without that array: the callers gather the columns they need from the scan's contiguous
    x/y/z (a fraction of the cost of gathering N x 3 rows)."""
    return segment_row_medians(np.stack(columns), segments, count)


def segment_row_medians(rows: np.ndarray, segments: np.ndarray, count: int) -> np.ndarray:
    """:func:`segment_column_medians` of the N x D array whose transpose is ``rows`` (D x N, C-contiguous;
    partitioned in place): each segment's rows are partitioned as :func:`column_medians` partitions them
    (the same D x n array), so the same medians."""
    medians = np.full((count, len(rows)), np.nan, dtype=rows.dtype)
    ends = np.cumsum(np.bincount(segments, minlength=count)).tolist()
    start = 0
    for segment, end in enumerate(ends):
        if end > start:
            medians[segment] = _row_medians(rows[:, start:end])
        start = end
    return medians


#: Key spaces up to this size are searched through flags (a zeroed array is cheap), larger ones by bisection.
MAX_FLAG_KEYS = 4_000_000


def sorted_members(keys: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Bool per query: it is one of ``keys`` (sorted, non-negative int64)."""
    space = int(max(int(keys[-1]), int(queries.max(initial=0)))) + 1
    if space <= MAX_FLAG_KEYS:
        flags = np.zeros(space, dtype=bool)
        flags[keys] = True
        return flags.take(queries)
    return keys.take(np.minimum(np.searchsorted(keys, queries), len(keys) - 1)) == queries


def sorted_with_order(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``keys[order], order`` of 1-D int64 ``keys`` with ``order`` an ordering permutation, for callers to
    whom the order of equal keys makes no difference (here: by position; ``argsort``'s is unspecified).

    Each key, less the smallest, is packed with its position into one int64 and those are sorted: NumPy
    sorts int64 values (SIMD) about three times faster than it argsorts them. Keys spanning too many
    bits for that are argsorted."""
    count = len(keys)
    if count == 0:
        return keys, np.arange(0)
    low = int(keys.min())
    shift = count.bit_length()
    if (int(keys.max()) - low).bit_length() + shift > 62:
        order = keys.argsort()
        return keys.take(order), order
    packed = ((keys - low) << shift) | np.arange(count)
    packed.sort()
    return (packed >> shift) + low, packed & ((1 << shift) - 1)


def split_by_counts(values: np.ndarray, counts) -> list[np.ndarray]:
    """``np.split(values, np.cumsum(counts)[:-1])``: consecutive views of ``counts[k]`` elements each, by
    slicing (np.split's generic machinery costs several microseconds per part)."""
    parts, start = [], 0
    for count in np.asarray(counts).tolist():
        parts.append(values[start : start + count])
        start += count
    return parts
