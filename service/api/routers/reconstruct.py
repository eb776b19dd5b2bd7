"""/v1/reconstruct: upload and mesh in one request."""
from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from surfr.api.encodings import encoding_for
from surfr.api.mesh_endpoints import (MESH_RESPONSES, Ensemble, MeshFormat, Raw, Region,
                                        Resolution, Surface, mesh_format, mesh_response,
                                        parse_region)
from surfr.api.routers.clouds import (CLOUD_BODY, BudgetDep, CacheDep, EngineDep,
                                        FlightsDep, JobsDep, MeshOptionsDep, MetricsDep,
                                        OwnerDep, OwnershipDep, SettingsDep)
from surfr.api.schemas import error_responses
from surfr.api.uploads import CloudFormat, read_cloud_upload

router = APIRouter(prefix="/v1", tags=["reconstruct"])


@router.post("/reconstruct", response_class=Response, openapi_extra={"requestBody": CLOUD_BODY},
             responses={**MESH_RESPONSES,
                        **error_responses(400, 401, 408, 413, 415, 422, 429, 503)})
async def reconstruct(request: Request, settings: SettingsDep, engine: EngineDep,
                      cache: CacheDep, jobs: JobsDep, metrics: MetricsDep, budget: BudgetDep,
                      flights: FlightsDep, ownership: OwnershipDep, owner: OwnerDep,
                      meshing: MeshOptionsDep, resolution: Resolution = 128, format: MeshFormat = "glb",
                      region: Region = None, input_format: CloudFormat = None,
                      ensemble: Ensemble = 1, raw: Raw = False,
                      surface: Surface = "auto") -> Response:
    """One shot: upload a cloud and get its mesh, its vertices coloured from the points' colours
    when the file has them (PLY red/green/blue, LAS/LAZ RGB, text columns r,g,b). The encoding
    is cached as an upload's would be (its id is in the ``X-Cloud-Id`` header), so later
    re-meshes skip the encoder. 422 ``no_surface`` when the cloud has no surface to mesh."""
    fmt = mesh_format(format)
    box = parse_region(region)
    meshing = meshing.replace(surface=surface)
    cloud, cloud_id = await read_cloud_upload(request, settings, budget, input_format)
    encoding, _, _ = await encoding_for(cloud_id, cloud.points, cache, flights, jobs, engine, metrics,
                                        settings.encode_lock_s, "reconstruct",
                                        settings.encode_claim_lease_s)
    if owner is not None:
        await run_in_threadpool(ownership.claim, cloud_id, owner)
    return await mesh_response(jobs, engine, metrics, encoding, cloud_id, resolution, fmt, box,
                               meshing, cache=cache, ensemble=ensemble, raw=raw, colours=cloud)
