"""Normalisation, cell coordinates and in-cell kNN: the feature steps shared by training and serving.

Everything here is numpy (and scipy for the kNN), so the runtime never needs torch. The cell
functions use only operators that numpy arrays and torch tensors both support (``//``, ``clip``),
so the network (``training/model.py``) and the exported graphs call the very same code.

Frames and units:
- *input frame*: the cloud's own coordinates and units, as uploaded.
- *model frame*: the input's bounding-box centre moved to the origin and its largest side scaled to
  ``MODEL_EXTENT`` (1.8), so the cloud lies in [-0.9, 0.9]^3 inside the network's cube [-1, 1]^3.
- *cell-local frame* at scale s: T_s(x) = (x + 1)·s − 2c − 1 ∈ [-1, 1]^3 for x in cell c.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from surfr.core.contract import K as DEFAULT_K  # the model contract's K, under its old name
from surfr.core.contract import SCALES  # noqa: F401  (re-exported for training/)

MODEL_EXTENT: float = 1.8
"""Largest side of the cloud's bounding box in the model frame."""

CELL_OFFSET: float = 6.0
"""Cell-local coordinates are shifted by CELL_OFFSET·c so in-cell pairs (≤ 2√3) are nearer than
cross-cell pairs (≥ 4); one kd-tree per scale then answers in-cell queries."""

IN_CELL_RADIUS: float = 3.5
"""kd-tree distance bound (cell-local units): admits every in-cell pair and no cross-cell pair."""


def bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis minimum and maximum [3] of points [N, 3] (in their own frame and dtype), taken
    column by column: numpy's axis-0 reduction of an [N, 3] array runs its inner loop over the
    3 columns and is ~18× slower (16 ms against 0.9 ms at 200k points)."""
    columns = [points[:, axis] for axis in range(points.shape[1])]
    return (np.array([c.min() for c in columns]), np.array([c.max() for c in columns]))


@dataclass(frozen=True)
class Normalisation:
    """Maps the input frame to the model frame: ``model = (input - centre) * scale``."""

    centre: np.ndarray
    scale: float

    def to_model(self, points: np.ndarray) -> np.ndarray:
        """Input-frame points [N, 3] to float32 model-frame points."""
        return ((np.asarray(points, dtype=np.float64) - self.centre) * self.scale).astype(np.float32)

    def to_input(self, points: np.ndarray) -> np.ndarray:
        """Model-frame points [N, 3] back to float64 input-frame points."""
        return np.asarray(points, dtype=np.float64) / self.scale + self.centre

    @classmethod
    def fit(cls, points: np.ndarray) -> "Normalisation":
        """The normalisation that puts ``points``' bounding box centred in the model cube.

        Raises ``ValueError`` on a cloud with zero extent (all points equal).
        """
        points = np.asarray(points, dtype=np.float64)
        lo, hi = bounds(points)
        largest = float((hi - lo).max())
        if not largest > 0.0:
            raise ValueError("the cloud has zero extent: all points are equal")
        return cls(centre=(lo + hi) / 2.0, scale=MODEL_EXTENT / largest)


def cell_index(x: Any, s: int) -> Any:
    """Integer-valued cell coordinates c = clamp(floor((x + 1)/2 · s), 0, s − 1), per axis.

    ``x`` is a numpy array or a torch tensor in the model frame, shape [..., 3]; the result has the
    same type and float dtype (cast it where an index is needed).
    """
    return (((x + 1.0) * (s / 2.0)) // 1.0).clip(0, s - 1)


def cell_local(x: Any, s: int, cell: Any | None = None) -> Any:
    """Cell-local coordinates T_s(x) = (x + 1)·s − 2c − 1, in [-1, 1]^3 inside the cube."""
    if cell is None:
        cell = cell_index(x, s)
    return (x + 1.0) * s - 2.0 * cell - 1.0


def flat_cell_id(cell: Any, s: int) -> Any:
    """Row-major id of integer-valued cell coordinates [..., 3] in an s×s×s grid."""
    return (cell[..., 0] * s + cell[..., 1]) * s + cell[..., 2]


def cell_ids(points: np.ndarray, s: int) -> np.ndarray:
    """int64 row-major cell id [P] of model-frame float32 ``points`` at scale ``s``: the same
    float32 arithmetic the graphs run (``cell_index``)."""
    return flat_cell_id(cell_index(np.asarray(points, dtype=np.float32), s), s).astype(np.int64)


@dataclass(frozen=True)
class NeighbourWeights:
    """In-cell K nearest input points of each query at one scale.

    ``index`` [Q, K] int64 rows into the cloud; ``weight`` [Q, K] float32, InterpNN weights
    w ∝ 1/‖q − p‖², summing to 1 over the found neighbours and 0 where the cell has fewer than K
    points (the padded index is then 0 and contributes nothing).
    """

    index: np.ndarray
    weight: np.ndarray


class InCellKNN:
    """One kd-tree per scale over the cloud's offset cell-local coordinates (model frame).

    The scales' cells nest (each cell of a scale that is a multiple of the one before lies in
    one cell of that one), so a query whose K neighbours at a scale all lie in its cell of the
    next scale has those very neighbours there: the next cell's points are among the previous
    cell's, and no nearer one can be missing. Its weights are the same too (1/d² normalised does
    not change when every distance is scaled by the same s). Only the other queries search the
    next tree: at 128 about 75 % of a mesh's queries skip the second tree and 37 % the third.
    """

    def __init__(self, points: np.ndarray, k: int = DEFAULT_K, scales: tuple[int, ...] = SCALES):
        points = np.asarray(points, dtype=np.float32)
        self.k = k
        self.scales = scales
        self.num_points = len(points)
        self._trees = [cKDTree(self._offset_coords(points, s)) for s in scales]
        # each point's cell at the scales that can keep the scale before's neighbours
        self._point_cells = [cell_ids(points, s) if i and s % scales[i - 1] == 0 else None
                             for i, s in enumerate(scales)]

    @staticmethod
    def _offset_coords(x: np.ndarray, s: int) -> np.ndarray:
        cell = cell_index(x, s)
        return (cell_local(x, s, cell) + CELL_OFFSET * cell).astype(np.float64)

    def _search(self, scale_index: int, queries: np.ndarray, workers: int) -> NeighbourWeights:
        s, tree = self.scales[scale_index], self._trees[scale_index]
        dist, index = tree.query(self._offset_coords(queries, s), k=self.k,
                                 distance_upper_bound=IN_CELL_RADIUS, workers=workers)
        dist = dist.reshape(len(queries), self.k)
        index = index.reshape(len(queries), self.k)
        found = index < self.num_points
        inverse_sq = np.where(found, 1.0 / np.maximum(dist, 1e-6) ** 2, 0.0)
        total = inverse_sq.sum(axis=1, keepdims=True)
        weight = np.divide(inverse_sq, total, out=np.zeros_like(inverse_sq), where=total > 0)
        return NeighbourWeights(index=np.where(found, index, 0).astype(np.int64),
                                weight=weight.astype(np.float32))

    def query(self, queries: np.ndarray, workers: int = 1) -> list[NeighbourWeights]:
        """Neighbours and weights of model-frame ``queries`` [Q, 3], one entry per scale."""
        queries = np.asarray(queries, dtype=np.float32)
        result: list[NeighbourWeights] = []
        for i, s in enumerate(self.scales):
            if self._point_cells[i] is None:
                result.append(self._search(i, queries, workers))
                continue
            previous = result[-1]
            cell = cell_ids(queries, s)
            kept = (np.all(self._point_cells[i][previous.index] == cell[:, None], axis=1)
                    & np.all(previous.weight > 0, axis=1))
            if kept.all():
                result.append(previous)
                continue
            index, weight = previous.index.copy(), previous.weight.copy()
            searched = self._search(i, queries[~kept], workers)
            index[~kept], weight[~kept] = searched.index, searched.weight
            result.append(NeighbourWeights(index=index, weight=weight))
        return result
