"""What the mesh endpoints share: query parameters, the cached-encoding lookup, mesh responses."""
from __future__ import annotations

import hashlib
import json
import re
import time
from typing import Annotated, Literal

import numpy as np
from fastapi import Query, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from surfr.api.errors import UnknownCloud, UnsupportedFormat
from surfr.api.jobs import JobRunner
from surfr.api.metrics import Metrics
from surfr.cache import EncodingCache
from surfr.model.encoding import Encoding
from surfr.model.far_field import in_model_cube, model_cube_bounds
from surfr.scene.tiles import TiledEncoding
from surfr.core.features import bounds
from surfr.io.cloud import Cloud
from surfr.io.formats import MESH_MEDIA_TYPES, write_mesh
from surfr.mesh.grid import MAX_RESOLUTION, MIN_RESOLUTION
from surfr.model.engine import Engine
from surfr.model.ensemble import MAX_ENSEMBLE
from surfr.options import DEFAULT_CLEANUP, CleanupOptions, MeshOptions
from surfr.pipeline import mesh_and_colour
from surfr.mesh.region import Region as MeshRegion

CLOUD_ID = re.compile(r"^[0-9a-f]{64}$")

Resolution = Annotated[int, Query(
    ge=MIN_RESOLUTION, le=MAX_RESOLUTION,
    description="Voxels along the largest side of the cloud's (or the region's) bounding box.")]
Voxel = Annotated[float | None, Query(
    gt=0, description="Mesh at this voxel size (the upload's units) instead of ``resolution``: "
                      "a scene at 0.03 for 3 cm in metres (for a cloud in tiles the resolution "
                      "along a tile's span, in steps of 8).")]
MeshFormat = Annotated[str, Query(
    description=f"Mesh file format: {', '.join(MESH_MEDIA_TYPES)} (415 for any other).",
    json_schema_extra={"enum": list(MESH_MEDIA_TYPES)})]
Ensemble = Annotated[int, Query(
    ge=1, le=MAX_ENSEMBLE,
    description="Average the SDF of this many rotated encodings of the cloud: fewer sign "
                "errors, smoother surfaces, N× the decoding of each new voxel (each member's "
                "values are cached; the first member is the single model).")]
Raw = Annotated[bool, Query(
    description="The raw marching-cubes mesh: no Taubin smoothing, tiny disconnected pieces "
                "kept.")]
Surface = Annotated[Literal["auto", "closed", "open"], Query(
    description="closed: a watertight mesh; open: faces farther than a few point spacings from "
                "every point trimmed (a scan sees surfaces, not solids); auto: closed for an "
                "object, open for a cloud reconstructed in tiles (a scene).")]
Region = Annotated[str | None, Query(
    description="Mesh only this box: xmin,ymin,zmin,xmax,ymax,zmax in the upload's units; it "
                "must overlap the cloud.", examples=["-0.5,-0.5,-0.5,0.5,0.5,0.5"])]


MESH_CACHE_CONTROL = "public, no-cache"
"""A mesh is a pure function of (cloud id, model version, precision, parameters), named
by its ETag: caches may keep it but ask again each time (a cheap 304 while the cloud is cached;
404 once it is deleted or expired, and a new ETag when the model changes)."""


def parse_region(text: str | None) -> MeshRegion | None:
    """The ``region`` parameter as a Region; InputError (422) when it is not a box. Whether it
    overlaps the cloud is the engine's check, when it meshes."""
    return None if text is None else MeshRegion.parse(text)


def cleanup_options(raw: bool) -> CleanupOptions:
    """The clean-up of a mesh request: none for ``raw``, the defaults otherwise."""
    return CleanupOptions.none() if raw else DEFAULT_CLEANUP


def asked_size(resolution: int, voxel: float | None) -> int | str:
    """What a mesh's ETag names for its size: the resolution, or the voxel asked for (known
    before the encoding that turns it into a resolution is read, as the 304 check needs)."""
    return resolution if voxel is None else f"voxel {voxel!r}"


def mesh_etag(engine: Engine, cloud_id: str, resolution: int | str, fmt: str,
              region: MeshRegion | None, ensemble: int, meshing: MeshOptions,
              cleanup: CleanupOptions) -> str:
    """The ETag of a mesh: a hash of everything it is a function of (the engine's
    ``values_id`` names the model version, the precision, the preparation and the field read
    from the decoder; the option objects name every meshing and clean-up setting). A whole
    cloud's mesh decodes the same voxels in the same batches whatever was meshed before, and a
    region is meshed without the cache (``mesh_response``), so one ETag names one set of
    bytes; it stays weak (``W/``) as caches treat a transformed response."""
    named = json.dumps([cloud_id, engine.values_id, meshing.identity(), cleanup.identity(),
                        resolution, fmt, None if region is None else str(region), ensemble])
    return f'W/"{hashlib.sha256(named.encode()).hexdigest()[:32]}"'


def etag_matches(request: Request, etag: str) -> bool:
    """Whether the request's ``If-None-Match`` names ``etag`` (or is ``*``)."""
    header = request.headers.get("if-none-match")
    if header is None:
        return False
    tags = {tag.strip().removeprefix("W/") for tag in header.split(",")}
    return "*" in tags or etag.removeprefix("W/") in tags


async def not_modified(request: Request, cache: EncodingCache, cloud_id: str,
                       etag: str) -> Response | None:
    """304 Not Modified when the client holds this mesh (``If-None-Match``) and the cloud is
    still cached; None otherwise (mesh it, or answer 404 for a cloud no longer cached)."""
    if not etag_matches(request, etag) or not CLOUD_ID.match(cloud_id):
        return None
    if not await run_in_threadpool(cache.contains, cloud_id):
        return None
    return Response(status_code=304, headers={"ETag": etag,
                                              "Cache-Control": MESH_CACHE_CONTROL})


def mesh_format(text: str) -> str:
    fmt = text.lower().lstrip(".")
    if fmt not in MESH_MEDIA_TYPES:
        raise UnsupportedFormat(f"unknown mesh format {text!r}; use one of "
                                f"{', '.join(MESH_MEDIA_TYPES)}")
    return fmt


async def cached_encoding(cache: EncodingCache, metrics: Metrics, cloud_id: str,
                          operation: str) -> Encoding:
    """The encoding of ``cloud_id``, or UnknownCloud (404, "upload again")."""
    encoding = None
    if CLOUD_ID.match(cloud_id):
        encoding = await run_in_threadpool(cache.get, cloud_id)
    metrics.cache_lookup(operation, encoding is not None)
    if encoding is None:
        raise UnknownCloud(cloud_id)
    return encoding


def bounds_of(points: np.ndarray) -> dict[str, list[float]]:
    lo, hi = bounds(np.asarray(points, dtype=np.float64))
    return {"min": lo.tolist(), "max": hi.tolist()}


def encoding_bounds(encoding: Encoding | TiledEncoding) -> dict[str, list[float]]:
    if isinstance(encoding, TiledEncoding):
        return bounds_of(np.stack(encoding.bounds()))
    return bounds_of(encoding.normalisation.to_input(encoding.points))


def distance_box(encoding: Encoding | TiledEncoding, queries: np.ndarray
                 ) -> tuple[int, tuple[np.ndarray, np.ndarray]]:
    """How many of ``queries`` got a distance bound rather than the network's value, and the
    box (input frame) inside which the network answers: the model cube of an object, the
    planned tiles' cores of a tiled cloud."""
    if isinstance(encoding, TiledEncoding):
        plan = encoding.plan
        cores = plan.origin + np.array(plan.tiles) * plan.core_side
        owners, count = np.unique(np.floor((queries - plan.origin) / plan.core_side)
                                  .astype(np.int64), axis=0, return_counts=True)
        bound = int(sum(n for owner, n in zip(owners.tolist(), count)
                        if not encoding.has_points(tuple(owner))))
        return bound, (cores.min(axis=0), cores.max(axis=0) + plan.core_side)
    inside = in_model_cube(encoding.normalisation, queries)
    return int((~inside).sum()), model_cube_bounds(encoding.normalisation)


def encoding_tiles(encoding: Encoding | TiledEncoding) -> dict | None:
    """The tile plan of a tiled cloud, as the API reports it; None for an object."""
    return encoding.plan.describe() if isinstance(encoding, TiledEncoding) else None


async def encode(jobs: JobRunner, engine: Engine, metrics: Metrics, points: np.ndarray
                 ) -> tuple[Encoding, float]:
    """Encode in a job slot; the encoding and the seconds it took."""

    def job() -> tuple[Encoding, float]:
        start = time.perf_counter()
        encoding = engine.encode(points)
        return encoding, time.perf_counter() - start

    encoding, seconds = await jobs.run(job)
    metrics.stages({"encode": seconds})
    return encoding, seconds


MESH_QUERIES_PER_SQUARE_VOXEL = 4
"""A mesh's decoder queries are about this many per resolution² per member (a 20k-point sphere:
3.4 at 128, with no values cached): the estimate that makes a mesh a long job."""


def mesh_cost(resolution: int, ensemble: int) -> int:
    """Estimated decoder queries of a mesh (none cached): what JobRunner calls its cost."""
    return MESH_QUERIES_PER_SQUARE_VOXEL * resolution ** 2 * ensemble


async def mesh_response(jobs: JobRunner, engine: Engine, metrics: Metrics, encoding: Encoding,
                        cloud_id: str, resolution: int, fmt: str, region: MeshRegion | None,
                        meshing: MeshOptions, cache: EncodingCache | None = None,
                        ensemble: int = 1, raw: bool = False,
                        colours: Cloud | None = None, asked: int | str | None = None) -> Response:
    """Mesh in a job slot and answer with the file; stage times go to the metrics and to a
    ``Server-Timing`` header (milliseconds), the decoder queries that ran to
    ``X-Decoder-Queries`` (0 when every value came from the cloud's value cache). New decoded
    values (and levels built) are stored in ``cache`` beside the encoding. ``colours``: the
    uploaded cloud, whose colours (when it has them) colour the mesh's vertices. ``asked``:
    what the ETag names instead of ``resolution`` (a voxel asked for, as the 304 check does)."""

    cleanup = cleanup_options(raw)

    def job():
        # A region is meshed without the value cache: the int8 decoder quantises per batch, so
        # values decoded for a region would change later meshes that the same ETag names.
        points, colors = (None, None) if colours is None else (colours.points, colours.colors)
        result = mesh_and_colour(engine, encoding, points, colors, resolution=resolution,
                                 region=region, ensemble=ensemble, meshing=meshing,
                                 cleanup=cleanup, use_cache=region is None)
        start = time.perf_counter()
        data = write_mesh(result, fmt)
        return result, data, time.perf_counter() - start

    held_bytes = encoding.values.nbytes
    result, data, write_s = await jobs.run(job, cost=mesh_cost(resolution, ensemble))
    if cache is not None and (result.decoder_queries or encoding.values.nbytes != held_bytes):
        await run_in_threadpool(cache.put_values, cloud_id, encoding,
                                bool(result.decoder_queries))
    timings = {**result.timings, "write": write_s}
    metrics.stages(timings)
    headers = {
        "Content-Disposition": f'attachment; filename="{cloud_id[:16]}-{resolution}.{fmt}"',
        "X-Cloud-Id": cloud_id,
        "X-Mesh-Vertices": str(len(result.vertices)),
        "X-Mesh-Faces": str(len(result.faces)),
        "X-Decoder-Queries": str(result.decoder_queries),
        "ETag": mesh_etag(engine, cloud_id, resolution if asked is None else asked, fmt, region,
                          ensemble, meshing, cleanup),
        "Cache-Control": MESH_CACHE_CONTROL,
        "Server-Timing": ", ".join(f"{stage};dur={seconds * 1000:.1f}"
                                   for stage, seconds in timings.items()),
    }
    return Response(content=data, media_type=MESH_MEDIA_TYPES[fmt], headers=headers)


MESH_RESPONSES = {200: {"description": "The mesh file, in the upload's coordinates.",
                        "content": {media: {"schema": {"type": "string", "format": "binary"}}
                                    for media in dict.fromkeys(MESH_MEDIA_TYPES.values())}}}
