"""A fine level's values as int8 codes on a square-root scale: steps finest at the surface, where
marching cubes interpolates, and a quarter of float32's memory.

±127 spans ±``quantised_range`` voxels (``MeshOptions``): with 2 voxels, steps are 1/8000 voxel
next to 0, 1/64 at one voxel and 1/32 at two; values beyond are clipped, which moves a vertex
whose other edge end is that far by under 0.03 voxel.
"""
from __future__ import annotations

import numpy as np

_STEPS = np.arange(-128, 128, dtype=np.float32)
QUANTISED_SHARES = np.sign(_STEPS) * (_STEPS / 127) ** 2
"""Each int8 step (indexed by step + 128) as a signed share of the quantised range (float32)."""
_BYTE_TO_STEP = (np.arange(256) + 128) % 256
"""The index into ``QUANTISED_SHARES`` of each byte value of an int8 code (its uint8 view)."""


def one_voxel_code(quantised_range: float) -> int:
    """The int8 code of +1 voxel: what a voxel with a propagated sign, outside, holds."""
    return int(np.rint(127 * np.sqrt(1 / quantised_range)))


def quantise(sdf: np.ndarray, voxel: float, quantised_range: float) -> np.ndarray:
    """SDF values (model units) as int8 codes of a grid of ``voxel``, clipped to ±127 and never 0:
    a value nearer 0 than the first step becomes ±1 with its own sign (0 itself counts as
    outside, as ``values < 0`` does), so every voxel keeps its sign and marching cubes never
    places a vertex exactly on a voxel."""
    sdf = np.asarray(sdf, np.float32)
    scaled = np.sqrt(np.minimum(np.abs(sdf) / np.float32(quantised_range * voxel), 1.0))
    steps = np.rint(127 * scaled).astype(np.int8)
    steps = np.where(sdf < 0, -np.maximum(steps, 1), np.maximum(steps, 1)).astype(np.int8)
    return steps


def as_model_units(values: np.ndarray, voxel: float, quantised_range: float) -> np.ndarray:
    """A level's values as float32 model units: int8 codes are mapped back, float32 grids (the
    coarsest level's) are returned as they are."""
    if values.dtype == np.int8:
        # one gather from the 256 steps scaled once, indexed by the codes' bytes
        table = QUANTISED_SHARES * np.float32(quantised_range * voxel)
        return table[_BYTE_TO_STEP].take(values.view(np.uint8))
    return values


def is_below(values: np.ndarray, level: float, voxel: float, quantised_range: float) -> np.ndarray:
    """Boolean: whether ``values`` (float32 model units, or int8 codes of a grid of ``voxel``)
    lie below ``level`` (model units). For codes, one comparison with the first code at or above
    the level (the codes' values rise with the code), not a float copy."""
    if values.dtype != np.int8:
        return values < np.float32(level)
    code_values = as_model_units(_STEPS.astype(np.int8), voxel, quantised_range)
    first_not_below = int(np.searchsorted(code_values, np.float32(level), side="left")) - 128
    return values.astype(np.int16) < first_not_below
