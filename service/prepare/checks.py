"""Input checks: a cloud or a query set as float64 [N, 3], or an InputError saying what is wrong."""
from __future__ import annotations

import numpy as np

from surfr.core.features import bounds
from surfr.errors import InputError

MIN_POINTS = 16

COLLINEAR_RATIO = 1e-6
"""A cloud whose second principal standard deviation is below this share of the first is a line;
one whose third is below this share of the first is a plane (no closed surface: no_surface)."""

FLOAT32 = np.finfo(np.float32)
MIN_EXTENT = float(FLOAT32.tiny / FLOAT32.eps)
"""Smallest largest side of a cloud's bounding box (about 1e-31 units): below it the cloud's
coordinates, and its mesh's vertices (float32 in every mesh format), leave float32's normal
range, and squared distances between its points underflow even float64 (neighbour searches
then see every spacing as 0)."""

SPREAD_CHUNK = 1_000_000
"""Points per chunk of a large cloud's covariance (``principal_spread``)."""
MAX_COORDINATE = float(FLOAT32.max)
"""Largest coordinate magnitude (about 3.4e38): beyond it a point, and a mesh vertex, is not a
float32 number, and squared distances overflow."""


def as_xyz(values: object, what: str) -> np.ndarray:
    """``values`` as float64 [N, 3], or InputError naming ``what`` ("points", "queries")."""
    try:
        values = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise InputError(f"the {what} are not numbers: {error}") from error
    if values.ndim != 2 or values.shape[1] != 3:
        raise InputError(f"the {what} must be an array of shape [N, 3], got {values.shape}")
    return values


def principal_spread(points: np.ndarray) -> np.ndarray:
    """Standard deviations of the cloud along its principal axes, smallest first, in units of
    its largest bounding-box side."""
    points = np.asarray(points, dtype=np.float64)
    lo, hi = bounds(points)
    centre = np.array([points[:, axis].mean() for axis in range(3)])  # as ``bounds``: by column
    largest = float((hi - lo).max())
    if len(points) <= SPREAD_CHUNK:
        covariance = np.cov((points - centre) / largest, rowvar=False)
    else:  # a survey: the covariance summed chunk by chunk (bounded temporaries)
        covariance = np.zeros((3, 3))
        for begin in range(0, len(points), SPREAD_CHUNK):
            unit = (points[begin:begin + SPREAD_CHUNK] - centre) / largest
            covariance += unit.T @ unit
        covariance /= len(points) - 1
    return np.sqrt(np.maximum(np.linalg.eigvalsh(covariance), 0.0))


def check_points(points: object) -> np.ndarray:
    """The cloud as float64 [P, 3], or InputError saying what is wrong with it."""
    points = as_xyz(points, "points")
    if len(points) < MIN_POINTS:
        raise InputError(f"the cloud has {len(points)} points; at least {MIN_POINTS} are needed")
    if not all(np.isfinite(points[:, axis]).all() for axis in range(3)):
        bad = ~np.isfinite(points).all(axis=1)
        raise InputError(f"{int(bad.sum())} of {len(points)} points have NaN or infinite "
                         "coordinates: remove them")
    with np.errstate(over="ignore"):
        lo, hi = bounds(points)
        largest = float((hi - lo).max())
    if not largest > 0.0:
        raise InputError("the cloud has zero extent: all points are equal")
    if not np.isfinite(largest):
        raise InputError("the cloud's extent overflows float64: rescale its coordinates")
    if largest < MIN_EXTENT:
        raise InputError(f"the cloud's extent ({largest:.3g}) is below what float32 can mesh "
                         f"(at least {MIN_EXTENT:.3g}): rescale its coordinates, e.g. to metres")
    if max(float(np.abs(lo).max()), float(np.abs(hi).max())) > MAX_COORDINATE:
        raise InputError(f"the cloud has coordinates beyond float32's range ({MAX_COORDINATE:.3g}"
                         "), where no mesh can be written: rescale or shift its coordinates")
    spread = principal_spread(points)
    if spread[1] <= COLLINEAR_RATIO * spread[2]:
        raise InputError("the points are collinear: a line has no surface to reconstruct")
    return points


def check_queries(queries: object) -> np.ndarray:
    """Signed-distance queries as float64 [Q, 3], or InputError."""
    queries = as_xyz(queries, "queries")
    if not np.isfinite(queries).all():
        raise InputError("the queries contain NaN or infinite coordinates")
    return queries
