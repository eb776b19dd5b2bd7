"""What the mesh endpoints share: query parameters, the cached-encoding lookup, mesh responses."""
from __future__ import annotations

import re
import time
from typing import Annotated

import numpy as np
from fastapi import Query
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from service.api.errors import UnknownCloud, UnsupportedFormat
from service.api.jobs import JobRunner
from service.api.metrics import Metrics
from service.cache import EncodingCache
from service.engine import Encoding, Engine
from service.engine import parse_region as check_region
from service.errors import InputError
from service.formats import MESH_MEDIA_TYPES, write_mesh
from service.meshing import MAX_RESOLUTION, MIN_RESOLUTION

CLOUD_ID = re.compile(r"^[0-9a-f]{64}$")

Resolution = Annotated[int, Query(
    ge=MIN_RESOLUTION, le=MAX_RESOLUTION,
    description="Voxels along the largest side of the cloud's (or the region's) bounding box.")]
MeshFormat = Annotated[str, Query(
    description=f"Mesh file format: {', '.join(MESH_MEDIA_TYPES)} (415 for any other).",
    json_schema_extra={"enum": list(MESH_MEDIA_TYPES)})]
Region = Annotated[str | None, Query(
    description="Mesh only this box: xmin,ymin,zmin,xmax,ymax,zmax in the upload's units; it "
                "must overlap the cloud.", examples=["-0.5,-0.5,-0.5,0.5,0.5,0.5"])]


def parse_region(text: str | None) -> tuple[float, ...] | None:
    """``"xmin,ymin,zmin,xmax,ymax,zmax"`` to six floats; InputError (422) when it is not a box.
    Whether it overlaps the cloud is the engine's check, when it meshes."""
    if text is None:
        return None
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        raise InputError(f"region {text!r} is not six comma-separated numbers "
                         "xmin,ymin,zmin,xmax,ymax,zmax") from None
    check_region(values)
    return values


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
    points = np.asarray(points, dtype=np.float64)
    return {"min": points.min(axis=0).tolist(), "max": points.max(axis=0).tolist()}


def encoding_bounds(encoding: Encoding) -> dict[str, list[float]]:
    return bounds_of(encoding.normalisation.to_input(encoding.points))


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


async def mesh_response(jobs: JobRunner, engine: Engine, metrics: Metrics, encoding: Encoding,
                        cloud_id: str, resolution: int, fmt: str,
                        region: tuple[float, ...] | None) -> Response:
    """Mesh in a job slot and answer with the file; stage times go to the metrics and to a
    ``Server-Timing`` header (milliseconds)."""

    def job():
        result = engine.mesh(encoding, resolution=resolution, region=region)
        start = time.perf_counter()
        data = write_mesh(result, fmt)
        return result, data, time.perf_counter() - start

    result, data, write_s = await jobs.run(job)
    timings = {**result.timings, "write": write_s}
    metrics.stages(timings)
    headers = {
        "Content-Disposition": f'attachment; filename="{cloud_id[:16]}-{resolution}.{fmt}"',
        "X-Cloud-Id": cloud_id,
        "X-Mesh-Vertices": str(len(result.vertices)),
        "X-Mesh-Faces": str(len(result.faces)),
        "Server-Timing": ", ".join(f"{stage};dur={seconds * 1000:.1f}"
                                   for stage, seconds in timings.items()),
    }
    return Response(content=data, media_type=MESH_MEDIA_TYPES[fmt], headers=headers)


MESH_RESPONSES = {200: {"description": "The mesh file, in the upload's coordinates.",
                        "content": {media: {"schema": {"type": "string", "format": "binary"}}
                                    for media in dict.fromkeys(MESH_MEDIA_TYPES.values())}}}
