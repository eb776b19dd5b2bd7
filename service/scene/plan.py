"""The tile plan: whether a cloud is reconstructed in tiles, and where the tiles are.

Tiles are cubes of one size. A tile's *core* is what it meshes; its *span* adds a margin of
context on every side and is what its model frame is fitted to: the span's centre at the origin
and its side at ``MODEL_EXTENT``, as one cloud's bounding box is. All tiles share the scale and
their centres lie a whole number of voxels apart at every allowed resolution, so every tile's
meshing lattice is one global lattice, and each voxel belongs to the one core that holds it.
The size follows the cloud's point spacing, so a tile looks like the clouds the network was
trained on.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from surfr.core.features import MODEL_EXTENT, Normalisation, bounds
from surfr.core.sampling import hashed_sample
from surfr.prepare.checks import principal_spread
from surfr.options import TileOptions

TileIndex = tuple[int, int, int]


@dataclass(frozen=True)
class TilePlan:
    """Cubic tiles of core side ``core_side`` (input units), tile (0, 0, 0)'s core starting at
    ``origin``; ``tiles`` lists the tiles whose core holds points. A tile's span adds
    ``margin_share`` of the span on each side. At a mesh resolution R (voxels along a span, a
    multiple of 8) the voxel is span / R and a core holds ``core_voxels(R)`` voxels a side."""

    origin: np.ndarray
    core_side: float
    margin_share: float
    tiles: tuple[TileIndex, ...]
    spacing: float
    """The cloud's median distance to its ``spacing_neighbour``-th nearest point (input units)."""

    @property
    def span_side(self) -> float:
        return self.core_side / (1.0 - 2.0 * self.margin_share)

    def core_voxels(self, resolution: int) -> int:
        return int(round(resolution * (1.0 - 2.0 * self.margin_share)))

    def voxel(self, resolution: int) -> float:
        return self.span_side / resolution

    def normalisation(self, tile: TileIndex) -> Normalisation:
        """The tile's model frame: its span centred, its side ``MODEL_EXTENT``."""
        centre = self.origin + (np.asarray(tile, np.float64) + 0.5) * self.core_side
        return Normalisation(centre=centre, scale=MODEL_EXTENT / self.span_side)

    def centre_voxel(self, tile: TileIndex, resolution: int) -> np.ndarray:
        """Global lattice index (int64 [3]) of the tile's centre, its model frame's origin, on
        the lattice of ``resolution`` (voxel (0, 0, 0) at ``origin``)."""
        cores = self.core_voxels(resolution)
        return np.asarray(tile, np.int64) * cores + cores // 2

    def span_points(self, points: np.ndarray, tile: TileIndex) -> np.ndarray:
        """Boolean [P]: the points in the tile's span (core and margin)."""
        margin = self.margin_share * self.span_side
        lo = self.origin + np.asarray(tile) * self.core_side - margin
        return np.all((points >= lo) & (points < lo + self.span_side), axis=1)

    def describe(self, resolution: int | None = None) -> dict:
        """The decision, as the upload's answer and the CLI report it."""
        extent = np.ptp(np.array(self.tiles), axis=0) + 1
        about = {"tiles": len(self.tiles), "grid": [int(n) for n in extent],
                 "core_side": round(self.core_side, 6), "span_side": round(self.span_side, 6),
                 "spacing": round(self.spacing, 6)}
        if resolution is not None:
            about["voxel"] = round(self.voxel(resolution), 6)
        return about


def tile_resolution(resolution: int) -> int:
    """A tiled mesh's resolution (voxels along a tile's span): the nearest multiple of 8 (its
    core and margins whole, even voxels), at least 32."""
    return max(32, int(round(resolution / 8)) * 8)


def cloud_spacing(points: np.ndarray, options: TileOptions) -> float:
    """Median distance (input units) to the ``spacing_neighbour``-th nearest point, measured on
    an order-independent sample of the cloud against the whole cloud."""
    sample = points[hashed_sample(points, options.spacing_sample)]
    distance, _ = cKDTree(points).query(sample, options.spacing_neighbour + 1, workers=-1)
    return float(np.median(distance[:, -1]))


def is_flat_and_dense(points: np.ndarray, options: TileOptions) -> bool:
    """A ground or a façade rather than an object: more than ``flat_above_points`` points whose
    least principal spread is below ``max_flatness`` of the largest."""
    if len(points) <= options.flat_above_points:
        return False
    spread = principal_spread(points[hashed_sample(points, options.spacing_sample)])
    return bool(spread[0] < options.max_flatness * spread[2])


def plan_tiles(points: np.ndarray, options: TileOptions) -> TilePlan | None:
    """The tile plan of an input-frame cloud [P, 3], or None when one cube fits it (it is then
    reconstructed exactly as an object)."""
    lo, hi = bounds(points)
    spacing = cloud_spacing(points, options)
    model_spacing = spacing * MODEL_EXTENT / float((hi - lo).max())
    if (len(points) <= options.tile_above_points and model_spacing >= options.min_model_spacing
            and not is_flat_and_dense(points, options)):
        return None
    span = spacing * MODEL_EXTENT / options.target_model_spacing
    core = span * (1.0 - 2.0 * options.margin_share)
    return TilePlan(origin=np.asarray(lo, np.float64), core_side=float(core),
                    margin_share=options.margin_share,
                    tiles=tuple(tuple(int(i) for i in tile) for tile in np.unique(
                        np.floor((points - lo) / core).astype(np.int64), axis=0)),
                    spacing=spacing)
