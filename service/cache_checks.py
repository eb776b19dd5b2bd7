"""Checks of what a shared store (Redis) hands back: an encoding, or the decoded values beside it.

Redis is written by every replica and readable by whoever reaches it, so an entry may be
truncated, tampered with or written by a bug. Each read is checked against the contract the
engine relies on; the caller deletes what fails and encodes or decodes it again, so a bad entry
never outlives its first read (and never gets its TTL refreshed).
"""
from __future__ import annotations

import numpy as np

from surfr.core.features import MODEL_EXTENT
from surfr.errors import InputError
from surfr.model.encoding import Encoding
from surfr.model.lattice import POINTS_FAMILY, ValueLattice
from surfr.prepare.checks import MIN_POINTS

MIN_MODEL_EXTENT = 0.5 * MODEL_EXTENT
"""A real encoding's points span about MODEL_EXTENT along their largest side (the model frame is
fitted to them; stray removal and denoising move them a little): far less is not an encoding
(all-zero points, say, which the meshing steps cannot fit a plane to)."""

MAX_MODEL_SDF = 8.0
"""Largest |SDF| a decoded value may have, model frame: the model cube [-1, 1]³ has a diagonal of
3.5, and the served field stays within a few units of it."""


def check_cached_encoding(encoding: Encoding, scales: tuple[int, ...] | None) -> None:
    """InputError unless an encoding read back from a shared store is one the engine can use:
    every array finite, at least MIN_POINTS points in the model cube spanning about its
    extent, one s³-row cell array per model scale. (A parseable but tampered entry would
    otherwise fail deep inside a mesh with a 500.)"""
    arrays = [value for value in vars(encoding).values() if isinstance(value, np.ndarray)]
    arrays += [item for value in vars(encoding).values() if isinstance(value, list)
               for item in value if isinstance(item, np.ndarray)]
    arrays.append(np.asarray(encoding.normalisation.centre))
    if not all(np.isfinite(array).all() for array in arrays if array.dtype.kind == "f"):
        raise InputError("corrupt SurfR encoding: NaN or infinite values")
    if not np.isfinite(encoding.normalisation.scale) or not np.all(np.abs(encoding.points) <= 1):
        raise InputError("corrupt SurfR encoding: points outside the model cube")
    points = getattr(encoding, "points", None)
    if points is not None and getattr(encoding, "cell_rows", None) is not None:
        if len(points) < MIN_POINTS:
            raise InputError(f"corrupt SurfR encoding: {len(points)} points")
        extent = float(np.ptp(points, axis=0).max())
        if extent < MIN_MODEL_EXTENT:
            raise InputError(f"corrupt SurfR encoding: the points span {extent:.3g}, not the "
                             f"model frame's {MODEL_EXTENT}")
    cells = getattr(encoding, "cell_rows", None) or getattr(encoding, "cell_features", None)
    if scales is not None and cells is not None and (
            len(cells) != len(scales) or any(len(c) != s ** 3 for c, s in zip(cells, scales))):
        raise InputError("corrupt SurfR encoding: cell arrays do not match the model's scales")


def check_cached_values(values: ValueLattice, num_points: int | None) -> None:
    """InputError unless decoded values read back from a shared store are ones a decoder could
    have returned: finite, within MAX_MODEL_SDF, and the cloud's own points' values keyed by
    indices of its ``num_points`` points."""
    for (_, family), table in list(values._tables.items()):  # noqa: SLF001 (read only)
        if table.values.size and not (np.isfinite(table.values).all()
                                      and np.abs(table.values).max() <= MAX_MODEL_SDF):
            raise InputError("corrupt decoded values: NaN, infinite or out-of-range SDF values")
        if (family == POINTS_FAMILY and num_points is not None and table.keys.size
                and (table.keys.min() < 0 or table.keys.max() >= num_points)):
            raise InputError("corrupt decoded values: point keys beyond the cloud's points")
