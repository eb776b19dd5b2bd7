"""Colours: the conventions for a cloud's colours and a mesh's, and the step that gives a mesh
the colours of the points it was made from.

A cloud's colours are float32 [P, 3] in 0..1 (what every reader returns, whatever the file
stored); a mesh's are uint8 [V, 3] (what GLB, PLY and OBJ store, a quarter of the bytes).
A vertex takes the inverse-distance-weighted mean of its :data:`COLOUR_NEIGHBOURS` nearest input
points' colours: a mesh vertex lies between the points (on the smoothed surface), so one
nearest point would give speckle where neighbours differ, and a few weighted ones blend as a
texture lookup would.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from surfr.errors import InputError

COLOUR_NEIGHBOURS = 4
"""Input points whose colours a mesh vertex blends, weighted by the inverse of their distance."""

DISTANCE_FLOOR = 1e-12
"""Shares of the cloud's bounding-box diagonal below which a vertex counts as on a point (its
weight is then that of this distance, not infinite)."""


def unit_colours(values: np.ndarray, integer_max: int | None = None) -> np.ndarray:
    """Colours as float32 [P, 3] in 0..1 from a file's stored values.

    ``integer_max`` is the largest value of the stored integer type (255 for uchar, 65535 for
    16-bit); None for values whose range says their scale: up to 1 are fractions, up to 255
    8-bit, up to 65535 16-bit. A 16-bit field holding only values up to 255 is read as 8-bit:
    many LAS writers store 8-bit colours in LAS's 16-bit fields. InputError for values that are
    negative, not finite or above the scale.
    """
    values = np.asarray(values)
    if values.size == 0:
        return np.zeros(values.shape, dtype=np.float32)
    top, bottom = float(values.max()), float(values.min())
    if not (np.isfinite(top) and np.isfinite(bottom)) or bottom < 0:
        raise InputError("colours must be finite and not negative")
    if integer_max is not None and integer_max > 255 and top <= 255:
        integer_max = 255
    scale = integer_max or next((limit for limit in (1, 255, 65535) if top <= limit), None)
    if scale is None or top > scale:
        raise InputError(f"colour values go up to {top:g}: use 0..1, 0..255 or 0..65535")
    colours = values.astype(np.float32)
    colours /= np.float32(scale)  # in place: a survey's colours are held once
    return colours


def check_colors(colors: object, count: int) -> np.ndarray:
    """A caller's colours for ``count`` points as float32 [P, 3] in 0..1: floats in 0..1, or
    integers (uint8 0..255; uint16 0..65535, or 0..255 when no value is larger; any other
    integer type by its range). InputError for another shape or range."""
    array = np.asarray(colors)
    if array.ndim != 2 or array.shape[1] != 3 or len(array) != count:
        raise InputError(f"colors must be [P, 3] with one row per point ({count}), got shape "
                         f"{array.shape}")
    if array.dtype.kind == "f":
        if array.size and float(np.nanmax(array)) > 1.0:
            raise InputError("float colors must lie in 0..1 (pass integers for 0..255)")
        return unit_colours(array, 1)
    if array.dtype.kind not in "ui":
        raise InputError(f"colors must be numbers, got dtype {array.dtype}")
    if array.dtype.itemsize <= 2:
        return unit_colours(array, int(np.iinfo(array.dtype).max))
    top = int(array.max()) if array.size else 0
    return unit_colours(array, 255 if top <= 255 else 65535)


def to_uint8(colours: np.ndarray) -> np.ndarray:
    """Float colours in 0..1 as uint8 [N, 3] (rounded to the nearest step)."""
    return np.round(np.clip(colours, 0.0, 1.0) * 255.0).astype(np.uint8)


def vertex_colours(vertices: np.ndarray, points: np.ndarray, colours: np.ndarray,
                   workers: int = -1) -> np.ndarray:
    """uint8 [V, 3] colours of mesh ``vertices`` from the cloud's ``points`` [P, 3] and their
    ``colours`` (float 0..1, :func:`check_colors`), both in the input frame:
    the inverse-distance-weighted mean of the :data:`COLOUR_NEIGHBOURS` nearest points.
    ``workers`` is scipy's (threads of the neighbour search; -1: all cores)."""
    points = np.asarray(points, dtype=np.float64)
    k = min(COLOUR_NEIGHBOURS, len(points))
    centre = points.min(axis=0)  # distances in a frame near the points: no large offsets
    distances, index = cKDTree(points - centre).query(
        np.asarray(vertices, dtype=np.float64) - centre, k=k, workers=workers)
    distances, index = distances.reshape(len(vertices), k), index.reshape(len(vertices), k)
    return blend(distances, np.asarray(colours)[index], float(np.ptp(points, axis=0).max()))


BLEND_ROWS = 1 << 20
"""Vertices blended at a time (bounded temporaries on a survey's mesh)."""


def blend(distances: np.ndarray, neighbour_colours: np.ndarray, extent: float) -> np.ndarray:
    """uint8 [V, 3]: each vertex's inverse-distance-weighted mean of its neighbours' colours
    (``distances`` [V, k], ``neighbour_colours`` [V, k, 3] float 0..1); distances below
    ``DISTANCE_FLOOR`` of the cloud's ``extent`` count as that floor."""
    weights = 1.0 / np.maximum(distances, DISTANCE_FLOOR * max(extent, 1e-300))
    weights /= weights.sum(axis=1, keepdims=True)
    out = np.empty((len(distances), 3), dtype=np.uint8)
    for begin in range(0, len(distances), BLEND_ROWS):
        part = slice(begin, begin + BLEND_ROWS)
        out[part] = to_uint8(np.einsum("vk,vkc->vc", weights[part],
                                       neighbour_colours[part].astype(np.float64)))
    return out
