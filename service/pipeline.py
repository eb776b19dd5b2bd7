"""A reconstruction, step by step: prepare → encode → levels → decode → sign and sight → refine
→ open space → extract → clean up → colour → write.

``reconstruct`` is the whole of it for one cloud; ``mesh_encoding`` is every step after the
encoder, which a cached encoding repeats for each mesh. Each step lives in its own module:
``surfr.prepare`` (checks, strays, denoising), ``surfr.model`` (the graphs, the value cache,
ensembles), ``surfr.mesh`` (grids, signs, lines of sight, coarse to fine, extraction),
``surfr.cleanup``, ``surfr.colour`` and ``surfr.io``.
"""
from __future__ import annotations

import functools
import logging
import os
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from surfr.cleanup import clean_up
from surfr.colour import check_colors, vertex_colours
from surfr.core.features import bounds
from surfr.errors import InputError, NoSurfaceError
from surfr.mesh.extract import extract_surface
from surfr.mesh.grid import (MAX_RESOLUTION, MIN_RESOLUTION, Evaluate, Grid, check_resolution,
                             lattice_resolution, mesh_levels)
from surfr.mesh.level_store import BuiltLevels
from surfr.mesh.open_space import carve_open_space
from surfr.mesh.refine import coarse_to_fine_grid
from surfr.mesh.region import Region
from surfr.mesh.surface_level import relative_to_level, surface_level_of
from surfr.mesh.trim import trim_far_faces, used_vertices
from surfr.model.artifacts import DEFAULT_PRECISION
from surfr.model.ensemble import check_ensemble
from surfr.options import (DEFAULT_CLEANUP, DEFAULT_MESH, DEFAULT_PREPARE, DEFAULT_TILES,
                           CleanupOptions, MeshOptions, PrepareOptions, TileOptions)
from surfr.prepare.checks import COLLINEAR_RATIO, principal_spread
from surfr.result import Mesh
from surfr.timing import StageTimer

if TYPE_CHECKING:
    from surfr.model.encoding import Encoding
    from surfr.model.engine import Engine

log = logging.getLogger("surfr.pipeline")


def reconstruct(points: object, resolution: int = 128, *,
                region: Region | Sequence[float] | None = None, ensemble: int = 1,
                prepare: PrepareOptions = DEFAULT_PREPARE, meshing: MeshOptions = DEFAULT_MESH,
                cleanup: CleanupOptions = DEFAULT_CLEANUP, tiles: TileOptions = DEFAULT_TILES,
                colors: object | None = None, precision: str | None = None,
                threads: int | None = None, output: str | os.PathLike | None = None) -> Mesh:
    """A mesh of the point cloud ``points`` ([N, 3], any units; input frame), ``resolution``
    voxels along the largest side of its bounding box (32..512).

    ``region`` (xmin,ymin,zmin,xmax,ymax,zmax) meshes one box alone; ``ensemble`` > 1 averages
    that many rotated encodings; ``prepare``, ``meshing``, ``cleanup`` and ``tiles`` (when a
    scene is cut into tiles) are the settings of the steps (``surfr.options``); ``colors``
    ([N, 3] uint8, or floats in 0..1) the points' colours, which then colour the mesh's vertices
    (``Mesh.colors``); ``precision`` "int8" (the default) or "fp32"; ``threads``
    the cores to use (None: all); ``output`` a file to write (format from its suffix). The
    graphs load once per (precision, threads, prepare, tiles) and stay loaded for later calls.

    >>> import numpy as np, surfr
    >>> angle = np.random.default_rng(1).uniform(0, 2 * np.pi, (2, 3000))
    >>> points = np.stack([np.sin(angle[0]) * np.cos(angle[1]),
    ...                    np.sin(angle[0]) * np.sin(angle[1]), np.cos(angle[0])], axis=1)
    >>> mesh = surfr.reconstruct(points, resolution=48, threads=1)
    >>> mesh.to_trimesh().is_watertight
    True
    """
    colours = None if colors is None else check_colors(colors, len(np.asarray(points)))
    engine = shared_engine(precision, threads, prepare, tiles)
    encoding = engine.encode(points)                                   # prepare → encode
    mesh = mesh_and_colour(engine, encoding, points, colours, threads,   # mesh → colour
                           resolution=resolution, region=region, ensemble=ensemble,
                           meshing=meshing, cleanup=cleanup)
    if output is not None:
        mesh.save(output)                                              # write
    return mesh


def mesh_encoding(engine: Engine, encoding: Encoding, resolution: int,
                  region: Region | Sequence[float] | None, ensemble: int,
                  meshing: MeshOptions, cleanup: CleanupOptions, use_cache: bool) -> Mesh:
    """Every step after the encoder, in order; the seconds of each go to ``Mesh.timings``."""
    resolution, region = check_mesh_request(encoding, resolution, region, ensemble)
    whole = region is None  # a whole cloud's grid border is outside; a region's may cut a solid
    timer = StageTimer()
    with timer.stage("grid"):                                          # levels
        levels = mesh_levels(encoding.points, encoding.normalisation, resolution, region,
                             meshing)
    field = engine.field(encoding, ensemble, encoding.values if use_cache else None,
                         timer)                                        # decode (lazily, cached)
    level = surface_level_of(encoding.points, field, meshing)
    # a whole cloud's levels are few (one per resolution family); a region's would pile up
    store = (BuiltLevels(encoding.values, (field.field_id, level, meshing.identity()))
             if use_cache and whole else None)
    vertices, faces = mesh_field(levels, encoding.points, field, level, whole, timer, meshing,
                                 store)    # sign and sight → refine → open space → extract
    field.commit()
    if len(faces) == 0:
        raise NoSurfaceError(
            "no surface found: the mesh has no faces. The points must sample a closed "
            "surface (not a plane, a line or a few scattered points); for a region, choose a "
            "box that the cloud's surface crosses")
    if meshing.surface == "open":                                      # trim (open surface)
        with timer.stage("trim"):
            faces = trim_far_faces(vertices, faces, encoding.points, levels[0].voxel, meshing,
                                   engine.workers)
            vertices, faces = used_vertices(vertices, faces)
    with timer.stage("postprocess"):                                   # clean up
        vertices, faces = clean_up(vertices, faces, lattice_resolution(levels[0]), cleanup)
    with timer.stage("marching_cubes"):
        vertices = encoding.normalisation.to_input(vertices)
    timings = timer.as_dict()
    timings["total"] = sum(timings.values())
    log.debug("meshed at %d: %d voxels, %d decoded, %d faces, %s", resolution, field.voxels,
              field.decoded, len(faces), {k: round(v, 3) for k, v in timings.items()})
    return Mesh(vertices=vertices, faces=faces, timings=timings, num_queries=field.voxels,
                decoder_queries=field.decoded,
                surface_level=level / encoding.normalisation.scale)


def mesh_and_colour(engine: Engine, encoding: object, points: np.ndarray | None,
                    colours: np.ndarray | None, threads: int | None = None,
                    **mesh_options) -> Mesh:
    """``engine.mesh(encoding, **mesh_options)``, its vertices coloured from the input
    ``points``' ``colours`` (None: none): a tiled cloud's piece by piece as the mesh is made (the
    encoding holds the points; ``points`` may be None), an object's after clean-up with
    ``threads`` (None: the engine's)."""
    from surfr.scene.tiles import TiledEncoding  # the scene package imports this one

    tiled = isinstance(encoding, TiledEncoding)
    mesh = engine.mesh(encoding, colours=colours if tiled else None, **mesh_options)
    if colours is not None and not tiled:
        colour_mesh(mesh, points, colours, engine.workers if threads is None else threads)
    return mesh


def colour_mesh(mesh: Mesh, points: np.ndarray, colours: np.ndarray,
                threads: int | None = None) -> Mesh:
    """The colour step of an object, after clean-up: ``mesh.colors`` from the input ``points``
    and their ``colours`` (float 0..1, ``surfr.colour.check_colors``); its seconds go to the
    timings. (A tiled cloud's mesh is coloured piece by piece: ``Engine.mesh(colours=...)``.)"""
    start = time.perf_counter()
    mesh.colors = vertex_colours(mesh.vertices, np.asarray(points, dtype=np.float64),
                                 colours, workers=threads or -1)
    seconds = time.perf_counter() - start
    mesh.timings["colour"] = seconds
    if "total" in mesh.timings:
        mesh.timings["total"] += seconds
    return mesh


def mesh_field(levels: list[Grid], points: np.ndarray, evaluate: Evaluate, level: float,
               whole: bool, timer: StageTimer, meshing: MeshOptions,
               store: BuiltLevels | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sign and sight → refine → open space (a whole cloud) → extract on any field ``evaluate``
    (model frame; e.g. a torch model in validation, an exact SDF in tests): model-frame
    vertices and faces of its
    ``level`` set on ``levels`` (finest first), before clean-up."""
    values, _ = coarse_to_fine_grid(levels, points, relative_to_level(evaluate, level), whole,
                                    timer, meshing, store)
    if whole:
        with timer.stage("open_space"):
            values = carved_level(levels[0], values, points, meshing, store)
    with timer.stage("marching_cubes"):
        return extract_surface(levels[0], values, points, whole, meshing)


def carved_level(grid: Grid, values: np.ndarray, points: np.ndarray, meshing: MeshOptions,
                 store: BuiltLevels | None) -> np.ndarray:
    """The whole cloud's finest level without the decoded solid that hangs in open space
    (``surfr.mesh.open_space``), from ``store`` when a mesh of the cloud made it before."""
    carved = store.recall_carved(grid) if store is not None else None
    if carved is None:
        carved = carve_open_space(grid, values, points, meshing)
        if store is not None:
            store.remember_carved(grid, carved)
    return carved


def resolution_for_voxel(encoding: Encoding, voxel: float,
                         region: Region | Sequence[float] | None = None) -> int:
    """The mesh resolution whose voxel (input units) is nearest ``voxel``: along a tile's span
    for a tiled cloud (``TilePlan.resolution_for_voxel``), along the largest side of the box
    meshed for an object (its bounding box, or ``region`` clipped to it). A surveyor asks for
    3 cm, not for voxels per tile; InputError where that is outside the resolutions allowed."""
    from surfr.scene.tiles import TiledEncoding  # the scene package imports this module

    if not (isinstance(voxel, (int, float)) and voxel > 0 and np.isfinite(voxel)):
        raise InputError(f"a voxel must be a positive size, got {voxel!r}")
    if isinstance(encoding, TiledEncoding):
        return encoding.plan.resolution_for_voxel(float(voxel))
    lo, hi = (encoding.normalisation.to_input(corner) for corner in bounds(encoding.points))
    if region is not None:
        region = region if isinstance(region, Region) else Region.parse(region)
        lo, hi = np.maximum(lo, region.lo), np.minimum(hi, region.hi)
    largest = float(np.max(hi - lo))
    resolution = int(round(largest / voxel))
    if not MIN_RESOLUTION <= resolution <= MAX_RESOLUTION:
        raise InputError(f"a voxel of {voxel:g} is {resolution} voxels along the largest side of "
                         f"the box meshed ({largest:.4g}); choose one between "
                         f"{largest / MAX_RESOLUTION:.3g} and {largest / MIN_RESOLUTION:.3g}")
    return resolution


def check_mesh_request(encoding: Encoding, resolution: object,
                       region: Region | Sequence[float] | None,
                       ensemble: object) -> tuple[int, Region | None]:
    """The checked resolution and region (InputError if bad); NoSurfaceError for a flat cloud,
    which bounds no solid."""
    resolution = check_resolution(resolution)
    spread = principal_spread(encoding.points)
    if spread[0] <= COLLINEAR_RATIO * spread[2]:
        raise NoSurfaceError("no surface found: the points are coplanar, and a plane "
                             "bounds no solid; scan the object from more sides")
    check_ensemble(ensemble)
    if region is not None and not isinstance(region, Region):
        region = Region.parse(region)
    return resolution, region


@functools.lru_cache(maxsize=4)
def shared_engine(precision: str | None, threads: int | None, prepare: PrepareOptions,
                  tiles: TileOptions) -> Engine:
    """An engine per (precision, threads, prepare, tiles), loaded on first use and kept."""
    from surfr.model.engine import Engine  # the engine imports this module

    return Engine(threads=threads, precision=precision or DEFAULT_PRECISION, prepare=prepare,
                  tiles=tiles)
