"""Order-independent samples of a cloud: the same points whatever order the cloud came in."""
from __future__ import annotations

import numpy as np

_HASH_MULTIPLIERS = np.array([0x9E3779B1, 0x85EBCA77, 0xC2B2AE3D], dtype=np.uint32)


def hashed_sample(points: np.ndarray, count: int) -> np.ndarray:
    """Sorted indices of ``count`` points (all, when fewer): those of the smallest hashes of
    their float32 coordinates, so the same cloud uploaded in any order gives the same points (in
    the order of their coordinates, so a decoder sees the same batches too)."""
    points = np.ascontiguousarray(points, dtype=np.float32)
    if len(points) <= count:
        chosen = np.arange(len(points))
    else:
        bits = points.view(np.uint32)
        mixed = bits * _HASH_MULTIPLIERS  # wraps modulo 2³²: a multiplicative hash per axis
        hashed = mixed[:, 0] ^ (mixed[:, 1] >> np.uint32(7)) ^ (mixed[:, 2] << np.uint32(5))
        chosen = np.argpartition(hashed, count)[:count]
    return chosen[np.lexsort(points[chosen].T[::-1])].astype(np.int64)
