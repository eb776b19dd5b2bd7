"""/v1/clouds: upload a cloud once, then mesh it, query its SDF, look it up or delete it."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from service.api.dependencies import get_cache, get_engine, get_jobs, get_metrics, get_settings
from service.api.errors import UnknownCloud
from service.api.jobs import JobRunner
from service.api.mesh_endpoints import (CLOUD_ID, MESH_RESPONSES, MeshFormat, Region,
                                        Resolution, bounds_of, cached_encoding, encode,
                                        encoding_bounds, mesh_format, mesh_response,
                                        parse_region)
from service.api.metrics import Metrics
from service.api.schemas import (CloudCreated, CloudInfo, SdfRequest, SdfResponse,
                                 error_responses)
from service.api.settings import Settings
from service.api.uploads import (UPLOAD_FIELD, CloudFormat, content_id, read_cloud_upload,
                                 read_sdf_queries)
from service.cache import EncodingCache
from service.engine import Engine

router = APIRouter(prefix="/v1/clouds", tags=["clouds"])

SettingsDep = Annotated[Settings, Depends(get_settings)]
EngineDep = Annotated[Engine, Depends(get_engine)]
CacheDep = Annotated[EncodingCache, Depends(get_cache)]
JobsDep = Annotated[JobRunner, Depends(get_jobs)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]

CLOUD_BODY = {
    "required": True,
    "content": {
        "multipart/form-data": {"schema": {
            "type": "object", "required": [UPLOAD_FIELD],
            "properties": {UPLOAD_FIELD: {"type": "string", "format": "binary",
                                          "description": "The cloud; its extension gives the "
                                                         "format unless ?format= does."}}}},
        "application/octet-stream": {"schema": {"type": "string", "format": "binary",
                                                "description": "The cloud file; say its format "
                                                               "with ?format=."}},
    },
}


@router.post("", status_code=201, response_model=CloudCreated,
             openapi_extra={"requestBody": CLOUD_BODY},
             responses=error_responses(400, 413, 415, 422, 503))
async def upload_cloud(request: Request, settings: SettingsDep, engine: EngineDep,
                       cache: CacheDep, jobs: JobsDep, metrics: MetricsDep,
                       format: CloudFormat = None) -> CloudCreated:
    """Parse, validate and encode a cloud once, and cache its encoding.

    The id is the content hash of the parsed points: uploading the same cloud again returns the
    same id at once (``cached: true``) without encoding it again.
    """
    points = await read_cloud_upload(request, settings, format)
    cloud_id = content_id(points)
    cached = await run_in_threadpool(cache.contains, cloud_id)
    metrics.cache_lookup("upload", cached)
    encode_s = 0.0
    if not cached:
        encoding, encode_s = await encode(jobs, engine, metrics, points)
        await run_in_threadpool(cache.put, cloud_id, encoding)
    return CloudCreated(id=cloud_id, points=len(points), bounds=bounds_of(points),
                        model_version=engine.model_version, encode_ms=encode_s * 1000,
                        cached=cached)


@router.get("/{cloud_id}", response_model=CloudInfo, responses=error_responses(404, 422))
async def cloud_info(cloud_id: str, engine: EngineDep, cache: CacheDep,
                     metrics: MetricsDep) -> CloudInfo:
    """What is cached under this id: point count, bounds (upload units), model version."""
    encoding = await cached_encoding(cache, metrics, cloud_id, "info")
    return CloudInfo(id=cloud_id, points=len(encoding.points), bounds=encoding_bounds(encoding),
                     model_version=encoding.model_version)


@router.delete("/{cloud_id}", status_code=204, response_class=Response,
               responses=error_responses(404, 422))
async def delete_cloud(cloud_id: str, cache: CacheDep) -> Response:
    """Forget a cloud's encoding (on every replica sharing the cache)."""
    removed = CLOUD_ID.match(cloud_id) and await run_in_threadpool(cache.delete, cloud_id)
    if not removed:
        raise UnknownCloud(cloud_id)
    return Response(status_code=204)


@router.get("/{cloud_id}/mesh", response_class=Response, responses={
    **MESH_RESPONSES, **error_responses(404, 415, 422, 503)})
async def mesh_cloud(cloud_id: str, engine: EngineDep, cache: CacheDep, jobs: JobsDep,
                     metrics: MetricsDep, resolution: Resolution = 128,
                     format: MeshFormat = "glb", region: Region = None) -> Response:
    """A watertight mesh from the cached encoding, in the upload's coordinates.

    Re-meshing at another resolution or region reuses the encoding: no encoder run.
    """
    fmt = mesh_format(format)
    box = parse_region(region)
    encoding = await cached_encoding(cache, metrics, cloud_id, "mesh")
    return await mesh_response(jobs, engine, metrics, encoding, cloud_id, resolution, fmt, box)


SDF_BODY = {
    "required": True,
    "content": {
        "application/json": {"schema": SdfRequest.model_json_schema()},
        "application/octet-stream": {"schema": {
            "type": "string", "format": "binary",
            "description": "An NPY array [Q, 3] (np.save; pickles are refused)."}},
    },
}


@router.post("/{cloud_id}/sdf", response_model=SdfResponse, openapi_extra={"requestBody": SDF_BODY},
             responses=error_responses(400, 404, 413, 415, 422, 503))
async def cloud_sdf(cloud_id: str, request: Request, settings: SettingsDep, engine: EngineDep,
                    cache: CacheDep, jobs: JobsDep, metrics: MetricsDep) -> SdfResponse:
    """Signed distances (upload units, negative inside) at the posted query points."""
    queries = await read_sdf_queries(request, settings)
    encoding = await cached_encoding(cache, metrics, cloud_id, "sdf")
    sdf = await jobs.run(engine.sdf, encoding, queries)
    return SdfResponse(count=len(sdf), sdf=sdf.astype(float).tolist())
