"""The level of the decoder's SDF that meshes are made at: where the surface passes the points.

The surface passes through the points, so a decoder whose zero set does has a median of 0 there
(on noisy clouds too: noise along the rays is symmetric about the surface). The network's is
negative: it calls a little more than half of a noisy cloud's points inside (about a quarter of
a 128-voxel on σ 0.01 scans, two thirds under σ 0.05); meshing that level instead of 0 keeps the
mesh through the points (docs/results.md, "Surface level").
"""
from __future__ import annotations

import numpy as np

from surfr.core.sampling import hashed_sample
from surfr.mesh.grid import Evaluate
from surfr.options import MeshOptions


def surface_level_sample(points: np.ndarray, options: MeshOptions) -> np.ndarray:
    """Indices of the ``options.surface_level_points`` points (``hashed_sample``: any upload
    order reads the same) the surface level is read at."""
    return hashed_sample(points, options.surface_level_points)


def surface_level(sdf_at_points: np.ndarray, options: MeshOptions) -> float:
    """The level (model units) to mesh at: the median of the decoder's SDF at the cloud's own
    points (``surface_level_sample``), within ±``options.max_surface_level`` (0 with
    ``options.mesh_surface_level`` off)."""
    values = np.asarray(sdf_at_points, dtype=np.float64)
    if not len(values) or not options.mesh_surface_level:
        return 0.0
    return float(np.clip(np.median(values), -options.max_surface_level,
                         options.max_surface_level))


def surface_level_of(points: np.ndarray, field, options: MeshOptions) -> float:
    """The cloud's surface level (model units) under ``field`` (a ``CachedEvaluator`` or
    ``MeanEvaluator``): the same for a whole mesh, a region and the SDF queries of one cloud."""
    sample = surface_level_sample(points, options)
    return surface_level(field.at_points(sample, points[sample]), options)


def relative_to_level(evaluate: Evaluate, level: float) -> Evaluate:
    """``evaluate`` less ``level`` (model units): meshing, sign propagation and lines of sight
    all run on the SDF relative to the surface level."""
    level = np.float32(level)

    def relative(grid, flat_index: np.ndarray) -> np.ndarray:
        values = evaluate(grid, flat_index)
        return values - level if level else values
    return relative
