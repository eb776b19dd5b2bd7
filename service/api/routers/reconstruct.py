"""/v1/reconstruct: upload and mesh in one request."""
from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from service.api.mesh_endpoints import (MESH_RESPONSES, MeshFormat, Region, Resolution,
                                        encode, mesh_format, mesh_response, parse_region)
from service.api.routers.clouds import (CLOUD_BODY, CacheDep, EngineDep, JobsDep, MetricsDep,
                                        SettingsDep)
from service.api.schemas import error_responses
from service.api.uploads import CloudFormat, content_id, read_cloud_upload

router = APIRouter(prefix="/v1", tags=["reconstruct"])


@router.post("/reconstruct", response_class=Response, openapi_extra={"requestBody": CLOUD_BODY},
             responses={**MESH_RESPONSES, **error_responses(400, 413, 415, 422, 503)})
async def reconstruct(request: Request, settings: SettingsDep, engine: EngineDep,
                      cache: CacheDep, jobs: JobsDep, metrics: MetricsDep,
                      resolution: Resolution = 128, format: MeshFormat = "glb",
                      region: Region = None, input_format: CloudFormat = None) -> Response:
    """One shot: upload a cloud and get its mesh. The encoding is cached as an upload's would
    be (its id is in the ``X-Cloud-Id`` header), so later re-meshes skip the encoder."""
    fmt = mesh_format(format)
    box = parse_region(region)
    points = await read_cloud_upload(request, settings, input_format)
    cloud_id = content_id(points)
    encoding = await run_in_threadpool(cache.get, cloud_id)
    metrics.cache_lookup("reconstruct", encoding is not None)
    if encoding is None:
        encoding, _ = await encode(jobs, engine, metrics, points)
        await run_in_threadpool(cache.put, cloud_id, encoding)
    return await mesh_response(jobs, engine, metrics, encoding, cloud_id, resolution, fmt, box)
