"""Order-independent samples of a cloud: the same points whatever order the cloud came in."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from surfr.core.features import bounds

HASH_CHUNK = 1 << 20
"""Points hashed at a time."""
FAR_FROM_ORIGIN = 16.0
"""A cloud whose coordinates reach beyond this many times its extent is hashed relative to its
low corner (``hash_offset``)."""
_HASH_MULTIPLIERS = np.array([0x9E3779B1, 0x85EBCA77, 0xC2B2AE3D], dtype=np.uint32)


def hashed_sample(points: np.ndarray, count: int) -> np.ndarray:
    """Sorted indices of ``count`` points (all, when fewer): those of the smallest hashes of
    their float32 coordinates, so the same cloud uploaded in any order gives the same points (in
    the order of their coordinates, so a decoder sees the same batches too)."""
    offset = hash_offset(points)
    if len(points) <= count:
        chosen = np.arange(len(points))
    else:
        hashed = np.empty(len(points), dtype=np.uint32)
        for begin in range(0, len(points), HASH_CHUNK):  # bounded temporaries on a survey
            bits = np.ascontiguousarray(points[begin:begin + HASH_CHUNK] - offset,
                                        dtype=np.float32).view(np.uint32)
            mixed = bits * _HASH_MULTIPLIERS  # wraps modulo 2³²: a multiplicative hash per axis
            hashed[begin:begin + HASH_CHUNK] = (mixed[:, 0] ^ (mixed[:, 1] >> np.uint32(7))
                                                ^ (mixed[:, 2] << np.uint32(5)))
        chosen = np.argpartition(hashed, count)[:count]
    chosen_points = np.asarray(points[chosen] - offset, dtype=np.float32)
    return chosen[np.lexsort(chosen_points.T[::-1])].astype(np.int64)


def hash_offset(points: np.ndarray) -> np.ndarray | float:
    """What the coordinates are hashed relative to: 0 for a cloud near the origin, its bounding
    box's low corner for one far from it (georeferenced: at a UTM northing float32 steps by
    half a metre, so millions of points would share one hash)."""
    if not len(points):
        return 0.0
    lo, hi = (np.asarray(corner, dtype=np.float64) for corner in bounds(points))
    extent = float((hi - lo).max())
    if max(float(np.abs(lo).max()), float(np.abs(hi).max())) <= FAR_FROM_ORIGIN * extent:
        return 0.0
    return lo


def neighbour_spacing(points: np.ndarray, neighbour: int, sample_size: int, workers: int = 1,
                      quantiles: tuple[float, ...] = (0.5,)) -> list[float]:
    """A cloud's point spacing: the distances (the points' units) to the ``neighbour``-th
    nearest point at ``quantiles`` (the median by default), measured on ``hashed_sample``'s
    ``sample_size`` points against the whole cloud (``workers`` threads)."""
    sample = points[hashed_sample(points, sample_size)]
    # unbalanced and with big leaves: built in half the time, a third of the memory on a
    # survey, the same distances
    tree = cKDTree(points, leafsize=64, balanced_tree=False)
    distance, _ = tree.query(sample, neighbour + 1, workers=workers)
    return [float(np.median(distance[:, -1]) if q == 0.5 else np.quantile(distance[:, -1], q))
            for q in quantiles]
