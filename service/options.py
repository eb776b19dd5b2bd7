"""The settings of a reconstruction, as frozen option objects with documented defaults.

Every setting that changes an encoding, a signed distance or a mesh is a field of one of these
(the defaults were chosen by measurement; docs/results.md). They are passed explicitly to every
step, and the identity of what they make (cache keys, the value lattice's level store, a mesh's
ETag) is built from ``identity()``, so no setting can be left out of a key.

- ``PrepareOptions``: what happens to the points before encoding (stray points left out, dense
  noisy clouds moved onto their local planes).
- ``MeshOptions``: from decoded values to a mesh (grid, sign propagation, lines of sight,
  coarse-to-fine refinement, the surface level, extraction).
- ``CleanupOptions``: the marching-cubes mesh cleaned (small pieces dropped, Taubin smoothing).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass

from surfr.core.features import MODEL_EXTENT

SURFACES: tuple[str, ...] = ("auto", "closed", "open")
MEDIAN_FILTERS: tuple[str, ...] = ("none", "cross", "box")
"""``MeshOptions.median_filter``'s neighbourhoods (``surfr.mesh.extract.MEDIAN_FOOTPRINTS``)."""


class _Identified:
    """An option object whose ``identity()`` names every field and its value."""

    def identity(self) -> str:
        """``ClassName{...}``: every field with its value, stable across processes."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return f"{type(self).__name__}{json.dumps(fields, sort_keys=True, default=repr)}"

    def digest(self) -> str:
        """A short hash of ``identity()``, for keys that should stay short."""
        return hashlib.sha256(self.identity().encode()).hexdigest()[:16]

    def replace(self, **changes):
        """A copy with ``changes`` (field=value)."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class PrepareOptions(_Identified):
    """Before encoding. Stray points: in units of the cloud's own spacing s (the median
    distance to the ``spacing_neighbour``-th nearest point on ``outlier_sample`` points), sample
    points whose neighbour lies beyond ``isolation_spacings``·s are isolated, the rest linked
    within ``link_spacings``·s; linked pieces with ``min_body_share`` of them are the body, and a
    point within ``keep_spacings``·s of it is kept. Dense noisy clouds: each point moves the
    share (density × noise) of its offset onto the plane of its ``plane_neighbours`` nearest
    points; density is full up to ``full_projection_spacing`` and none from
    ``no_projection_spacing`` (model units; median distance to the 32nd neighbour on
    ``spacing_sample`` points), noise none up to ``no_projection_noise`` and full from
    ``full_projection_noise`` (√(λ₁/λ₂) of the local planes); clouds above
    ``projection_max_points`` are left as they came."""

    remove_outliers: bool = True
    outlier_sample: int = 20_000
    spacing_neighbour: int = 8
    isolation_spacings: float = 10.0
    link_spacings: float = 10.0
    min_body_share: float = 0.01
    keep_spacings: float = 2.0
    project_dense_clouds: bool = True
    plane_neighbours: int = 32
    full_projection_spacing: float = 0.025 * MODEL_EXTENT
    no_projection_spacing: float = 0.03 * MODEL_EXTENT
    projection_max_points: int = 100_000
    no_projection_noise: float = 0.4
    full_projection_noise: float = 0.5
    spacing_sample: int = 4000


@dataclass(frozen=True)
class MeshOptions(_Identified):
    """From decoded values to a mesh (model frame; "voxels" are the finest grid's unless said).

    Grid: ``padding`` voxels beyond the cloud's box (the border is never evaluated); a region is
    clipped to the cloud's box grown by ``region_margin`` of its largest side. Coarse to fine:
    from a lattice resolution of ``coarse_to_fine_samples`` the grid is halved while the coarser
    keeps ``base_samples``; the coarsest level evaluates the band near the points and propagates
    signs with Points2Surf's ``sign_filter_size``³ box sum (decided at ``sign_filter_threshold``),
    the rest by the nearest front on cells of ``far_field_factor`` voxels. Lines of sight on the
    whole cloud's grid at ``visibility_resolution``: inside voxels seeing the border along at
    least ``min_open_directions`` of 26 directions turn outside where at most ``max_far_cut`` of
    the new surface lies off the band; enclosed outside voxels turn inside
    (``fill_hidden_cavities``). Finer levels evaluate up to ``fine_reach`` voxels from a point's
    voxel, for at most ``max_closure_passes`` passes, storing values as int8 over
    ``quantised_range`` voxels; a level is interpolated (cubic) when its coarser level's lattice
    resolution is ≥ ``interpolated_from``, and partly (decoded within ``decoded_near_surface``
    voxels of the surface) from ``partly_interpolated_from``. Surface level: the median SDF at
    ``surface_level_points`` of the cloud's points, within ±``max_surface_level`` model units
    (``mesh_surface_level`` False: the zero level). Open space (a whole cloud): space farther
    than ``open_space_spacings`` point spacings (at least ``open_space_min_reach`` voxels) from
    every point and connected to the border is open; the inside voxels in it or within
    ``open_space_approach`` voxels of the points' side of it are carved, piece by piece, where
    a piece touches outside voxels on at least 1 / ``open_space_contact_ratio`` as many faces
    as the solid and lies no deeper than ``open_space_max_depth`` (a share of the grid's largest
    side) below the decoded surface, judged on a grid of at most ``open_space_max_side`` voxels
    a side (0 spacings: off). Extraction: the finest level's voxels whose
    3³ box holds both signs take the median of their ``median_filter`` neighbourhood ("cross":
    the voxel and its six face neighbours, "box": the 3³ box, "none"), ``median_passes`` times
    (a one-voxel-thin part next to the points keeps its inside),
    then marching cubes in blocks of ``marching_block`` cubes; when the zero level passes
    within ``coverage_reach`` voxels of fewer than ``min_point_coverage`` of the points (read
    on ``coverage_max_points``), the level of ``coverage_levels`` (voxels) covering most is
    meshed if it gains ``min_coverage_gain``;
    an empty whole-cloud mesh falls back to the ``thin_part_level`` shell. Surfaces: ``surface``
    "closed" keeps the watertight mesh, "open" trims faces farther from every point than
    ``trim_spacings`` local point spacings (and ``trim_voxels`` voxels) and faces whose nearest
    point lies more than ``trim_behind_voxels`` voxels behind them or, farther than
    ``trim_hidden_voxels`` voxels from it, behind another sheet of the mesh (the one nearest to
    that point lies that far ahead of them), "auto" is closed for a cloud meshed in one cube
    (an object) and open for one meshed in tiles (a scene)."""

    padding: int = 3
    region_margin: float = 0.05
    sign_filter_size: int = 5
    sign_filter_threshold: int = 13
    base_samples: int = 32
    coarse_to_fine_samples: int = 64
    far_field_factor: int = 2
    min_open_directions: int = 6
    max_far_cut: float = 0.2
    fill_hidden_cavities: bool = True
    visibility_resolution: int = 32
    fine_reach: int = 1
    max_closure_passes: int = 8
    quantised_range: float = 2.0
    interpolated_from: int = 128
    partly_interpolated_from: int = 64
    decoded_near_surface: float = 0.15
    mesh_surface_level: bool = True
    surface_level_points: int = 4000
    max_surface_level: float = 0.03
    marching_block: int = 64
    open_space_spacings: float = 2.0
    open_space_min_reach: float = 2.5
    open_space_approach: float = 1.0
    open_space_contact_ratio: float = 1.0
    open_space_max_depth: float = 0.0625
    open_space_max_side: int = 136
    median_filter: str = "cross"
    median_passes: int = 3
    coverage_levels: tuple[float, ...] = (0.5, 1.0)
    coverage_reach: int = 2
    coverage_max_points: int = 20_000
    min_point_coverage: float = 0.9
    min_coverage_gain: float = 0.15
    thin_part_level: float = 0.5
    surface: str = "auto"
    trim_spacings: float = 1.25
    trim_voxels: float = 1.0
    trim_behind_voxels: float = 0.5
    trim_hidden_voxels: float = 1.0

    def __post_init__(self):
        if self.surface not in SURFACES:
            raise ValueError(f"surface must be one of {', '.join(SURFACES)}, got {self.surface!r}")
        if self.min_open_directions < 1:  # above 26 (of 26 directions) the rule never fires
            raise ValueError(f"min_open_directions must be positive, got "
                             f"{self.min_open_directions}")
        if self.open_space_spacings < 0 or self.open_space_contact_ratio < 0:
            raise ValueError("open_space_spacings and open_space_contact_ratio must be 0 or more")
        if not 0 <= self.open_space_approach < self.open_space_min_reach:
            raise ValueError(f"open_space_approach must be at least 0 and below "
                             f"open_space_min_reach ({self.open_space_min_reach}), got "
                             f"{self.open_space_approach}")
        if self.open_space_max_depth <= 0 or self.open_space_max_side < 32:
            raise ValueError("open_space_max_depth must be positive and open_space_max_side at "
                             "least 32")
        if self.median_passes < 0:
            raise ValueError(f"median_passes must be 0 or more, got {self.median_passes}")
        if self.median_filter not in MEDIAN_FILTERS:
            raise ValueError(f"median_filter must be one of {', '.join(MEDIAN_FILTERS)}, got "
                             f"{self.median_filter!r}")
        if self.coarse_to_fine_samples < self.base_samples:
            raise ValueError("coarse_to_fine_samples must be at least base_samples")


@dataclass(frozen=True)
class TileOptions(_Identified):
    """When a cloud is reconstructed in tiles, and how big they are. A cloud of more than
    ``tile_above_points`` points, or whose spacing in one cube's model frame is below
    ``min_model_spacing`` (the median distance to the ``spacing_neighbour``-th nearest point, on
    ``spacing_sample`` points), or a flat one (its least principal spread below
    ``max_flatness`` of its largest: a ground, a façade) of more than ``flat_above_points``
    points, is cut into cubic tiles whose span puts the ``spacing_quantile`` of those distances
    at ``target_model_spacing`` (what the training clouds have): a terrestrial scan's density
    falls with range, and tiles sized for its median left the far ground too sparse for the
    network to join, while its dense parts stay well within what it was trained on. Each
    tile's core is meshed, with ``margin_share`` of the span on each side as context, and a
    tile keeps at most ``max_tile_points`` points (an order-independent sample) where the scan
    is denser. A scan that would need more than ``max_tiles`` tiles (a survey far denser than
    its surfaces need) is planned for a coarser spacing, with as few tiles, and each tile keeps
    the share of its points that gives that spacing (``TilePlan.keep_share``). Tiles are kept
    encoded up to ``max_encoded_bytes`` (least recently used first out; a tile is
    refined with its own encoding alone, so one mesh needs one at a time, and a re-mesh encodes
    again what was let go). A tile whose core's points all lie within ``sliver_share`` of a
    core of one of its faces, with a tile across that face whose core holds points deeper in,
    is not meshed (``TilePlan.slivers``): a sliver of a few noisy points past the edge of a
    wall's tile saw that wall from behind and its values took the wall away; its points stay
    context for the tiles around it. The tile grid starts at the scan's lowest corner, moved
    back by ``grid_shift`` shares of a core along x, y and z (default none): where the grid
    falls decides where surfaces lie in their tiles, which the network must not depend on
    (``bench.scenes --grid-shift`` measures it)."""

    tile_above_points: int = 500_000
    min_model_spacing: float = 0.0075
    flat_above_points: int = 64_000
    max_flatness: float = 0.1
    target_model_spacing: float = 0.03
    spacing_quantile: float = 0.7
    spacing_neighbour: int = 8
    spacing_sample: int = 20_000
    margin_share: float = 0.125
    max_tile_points: int = 32_768
    max_tiles: int = 1024
    max_encoded_bytes: int = 128 * 2 ** 20
    sliver_share: float = 0.005
    grid_shift: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if not 0.0 < self.spacing_quantile < 1.0:
            raise ValueError(f"spacing_quantile must lie between 0 and 1, got "
                             f"{self.spacing_quantile}")
        if len(self.grid_shift) != 3 or not all(0.0 <= s < 1.0 for s in self.grid_shift):
            raise ValueError(f"grid_shift takes three shares of a core in [0, 1), got "
                             f"{self.grid_shift}")


@dataclass(frozen=True)
class CleanupOptions(_Identified):
    """After marching cubes: components whose area is below ``min_component_share`` of the
    largest one's are dropped (0: keep all); Taubin smoothing (λ ``taubin_lambda``, μ
    ``taubin_mu``) runs ``taubin_iterations`` at ``taubin_resolution`` and
    ``(resolution / taubin_resolution)²`` times as many on finer grids, at most
    ``max_taubin_factor`` times (the decoder's noise has a size in the model frame, not in
    voxels; the defaults give 40 at every resolution). ``CleanupOptions.none()`` keeps the raw
    mesh."""

    min_component_share: float = 0.01
    taubin_iterations: int = 40
    taubin_resolution: int = 128
    max_taubin_factor: float = 1.0
    taubin_lambda: float = 0.5
    taubin_mu: float = -0.53

    @classmethod
    def none(cls) -> CleanupOptions:
        return cls(min_component_share=0.0, taubin_iterations=0)

    def taubin_steps(self, lattice_resolution: float) -> int:
        """Taubin iterations for a grid of ``lattice_resolution`` voxels along the model frame's
        largest side."""
        factor = min(max((lattice_resolution / self.taubin_resolution) ** 2, 1.0),
                     self.max_taubin_factor)
        return int(round(self.taubin_iterations * factor))


DEFAULT_PREPARE = PrepareOptions()
DEFAULT_MESH = MeshOptions()
DEFAULT_CLEANUP = CleanupOptions()
DEFAULT_TILES = TileOptions()
