"""Where the network's signed distance is a distance, and a lower bound beyond it.

The decoder was trained on queries inside the model cube [-1, 1]^3 (the cloud's bounding box,
centred, largest side 1.8, grown by 1/0.9 per side: ``surfr.core.features.MODEL_EXTENT``). Outside
it the network answers numbers that are not distances (0.3–0.45 model units whatever the
distance), and far enough out the float32 model frame overflows. So queries outside the cube
are not sent to the decoder: they get the distance to the cloud's bounding box, in input units,
positive (outside). Every point of the cloud lies in that box, so it is a lower bound of the
distance to the cloud and to the surface it samples, and it is finite for every finite query.
"""
from __future__ import annotations

import numpy as np

from surfr.core.features import Normalisation

MODEL_CUBE_HALF_SIDE = 1.0
"""Half side of the cube (model frame) inside which the decoder's SDF is used."""


def in_model_cube(normalisation: Normalisation, queries: np.ndarray) -> np.ndarray:
    """Boolean [Q]: the input-frame queries inside the model cube (computed in float64)."""
    with np.errstate(over="ignore", invalid="ignore"):
        model = (np.asarray(queries, dtype=np.float64) - normalisation.centre) * normalisation.scale
        return np.abs(model).max(axis=1) <= MODEL_CUBE_HALF_SIDE


def model_cube_bounds(normalisation: Normalisation) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) input-frame corners of the model cube."""
    half = MODEL_CUBE_HALF_SIDE / normalisation.scale
    return normalisation.centre - half, normalisation.centre + half


def box_distance(lo: np.ndarray, hi: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Euclidean distance [Q] from each query to the box [lo, hi] (0 inside), without overflow:
    coordinates up to float64's maximum give a finite answer (capped at that maximum)."""
    queries = np.asarray(queries, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        gap = np.maximum(np.maximum(lo - queries, queries - hi), 0.0)
        gap = np.where(np.isfinite(gap), gap, np.finfo(np.float64).max)
        largest = gap.max(axis=1, keepdims=True)
        scaled = np.divide(gap, largest, out=np.zeros_like(gap), where=largest > 0)
        distance = largest[:, 0] * np.sqrt((scaled ** 2).sum(axis=1))
    return np.minimum(distance, np.finfo(np.float64).max)
