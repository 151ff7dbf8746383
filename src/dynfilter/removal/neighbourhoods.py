"""The scan's points around several centres at once: one pass for the square around all of them, then
every centre's disc tested on that square's points in one array operation.

Per centre this is the test removal runs on one neighbourhood alone -- the x band ``|x - cx| <= r``,
then the disc ``dx * dx + dy * dy <= r * r``, both in float32, the radius a Python float compared in
float32 as NumPy compares it -- so the same points, in the same (ascending) order, without a pass over
the scan and a dozen NumPy calls per centre.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SQUARE_SLACK", "points_in_square", "in_discs", "disc_tests", "disc_neighbourhoods", "disc_matrix"]

#: The square searched for the neighbourhoods is this much (m) wider than their reach (float32 rounding of
#: x - centre may take a point just outside the radius in); the exact test follows.
SQUARE_SLACK = 0.01
#: Centres x points tested at once by :func:`in_discs` (more: the centres in groups).
MAX_DISC_TESTS = 1_000_000


def points_in_square(x: np.ndarray, y: np.ndarray, centres: np.ndarray, reaches: list[float]) -> np.ndarray:
    """Indices (ascending) of the points within the x/y box around every ``centres[k]`` +- ``reaches[k]``
    (widened by ``SQUARE_SLACK``): a superset of every neighbourhood."""
    reach = np.array(reaches) + SQUARE_SLACK
    low, high = (centres - reach[:, None]).min(axis=0), (centres + reach[:, None]).max(axis=0)
    inside = (x >= low[0]) & (x <= high[0])
    inside &= (y >= low[1]) & (y <= high[1])
    return inside.nonzero()[0]


def disc_tests(
    x: np.ndarray, y: np.ndarray, centres: np.ndarray, reaches: list[float]
) -> tuple[np.ndarray, np.ndarray]:
    """K x N: whether each float32 x/y point is within ``reaches[k]`` of ``centres[k]`` (float32, K x 2),
    and its squared x/y distance from it (float32, ``dx * dx + dy * dy``)."""
    reach = np.array(reaches, dtype=np.float32)[:, None]
    reach2 = np.array([r * r for r in reaches], dtype=np.float32)[:, None]
    dx, dy = x[None, :] - centres[:, :1], y[None, :] - centres[:, 1:2]
    distance2 = dx * dx + dy * dy
    return (np.abs(dx) <= reach) & (distance2 <= reach2), distance2


def in_discs(x: np.ndarray, y: np.ndarray, centres: np.ndarray, reaches: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """(centre, point) pairs of the float32 x/y points within ``reaches[k]`` of ``centres[k]`` (float32,
    K x 2), by centre, then point (each centre's points ascending)."""
    owners, found = [], []
    group = max(1, MAX_DISC_TESTS // max(len(x), 1))
    for start in range(0, len(centres), group):
        at = slice(start, start + group)
        inside, _ = disc_tests(x, y, centres[at], reaches[at])
        # (the flat positions, row-major: a 1-D nonzero costs a fraction of a 2-D one)
        flat = inside.reshape(-1).nonzero()[0]
        owner = flat // len(x)
        owners.append(owner + start if start else owner)
        found.append(flat - owner * len(x))
    if len(owners) == 1:
        return owners[0], found[0]
    return np.concatenate(owners), np.concatenate(found)


def disc_neighbourhoods(
    x: np.ndarray, y: np.ndarray, centres: np.ndarray, reaches: list[float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every centre's neighbourhood (the scan's points within its reach): the indices of all, centre after
    centre (each ascending), each one's centre, and the square's points (``pool``) they were found among
    with their positions in it: ``(indices, owner, pool, positions)``; ``indices = pool[positions]``."""
    pool = points_in_square(x, y, centres, reaches)
    owner, positions = in_discs(x.take(pool), y.take(pool), centres, reaches)
    return pool.take(positions), owner, pool, positions


def disc_matrix(
    x: np.ndarray, y: np.ndarray, centres: np.ndarray, reaches: list[float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The tests of :func:`disc_neighbourhoods` as K x P matrices over the square's points (``pool``, P
    ascending indices): ``(pool, inside, distance2)`` (:func:`disc_tests`). The neighbourhoods overlap
    (people a metre apart share most of their discs): what is computed per point of the pool and tested
    per centre on these matrices costs less than gathering it for every neighbourhood row. None when the
    matrices would exceed ``MAX_DISC_TESTS`` cells."""
    pool = points_in_square(x, y, centres, reaches)
    if len(centres) * len(pool) > MAX_DISC_TESTS:
        return None
    inside, distance2 = disc_tests(x.take(pool), y.take(pool), centres, reaches)
    return pool, inside, distance2
