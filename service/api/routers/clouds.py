"""/v1/clouds: upload a cloud once, then mesh it, query its SDF, look it up or delete it."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from surfr.api.dependencies import (get_body_budget, get_cache, get_engine, get_flights,
                                    get_mesh_options,
                                      get_jobs, get_metrics, get_owner, get_ownership,
                                      get_settings)
from surfr.api.encodings import encoding_for
from surfr.api.errors import PayloadTooLarge, UnknownCloud
from surfr.api.jobs import RequestJobs
from surfr.api.mesh_endpoints import (CLOUD_ID, MESH_RESPONSES, Ensemble, MeshFormat, Raw,
                                        Region, Resolution, Surface, Voxel, asked_size,
                                        cached_encoding,
                                        cleanup_options, distance_box, encoding_bounds,
                                        encoding_tiles, mesh_etag, mesh_format, mesh_response,
                                        not_modified, parse_region)
from surfr.api.metrics import Metrics
from surfr.api.ownership import Ownership
from surfr.api.schemas import (Bounds, CloudCreated, CloudInfo, SdfRequest, SdfResponse,
                                 error_responses)
from surfr.api.settings import Settings
from surfr.api.uploads import (UPLOAD_FIELD, BodyBudget, CloudFormat, read_cloud_upload,
                                 read_sdf_queries)
from surfr.cache import EncodingCache
from surfr.model.engine import Engine
from surfr.options import MeshOptions
from surfr.pipeline import resolution_for_voxel
from surfr.scene.tiles import TiledEncoding
from surfr.singleflight import SingleFlight

router = APIRouter(prefix="/v1/clouds", tags=["clouds"])

SettingsDep = Annotated[Settings, Depends(get_settings)]
EngineDep = Annotated[Engine, Depends(get_engine)]
CacheDep = Annotated[EncodingCache, Depends(get_cache)]
JobsDep = Annotated[RequestJobs, Depends(get_jobs)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
BudgetDep = Annotated[BodyBudget, Depends(get_body_budget)]
FlightsDep = Annotated[SingleFlight, Depends(get_flights)]
OwnershipDep = Annotated[Ownership, Depends(get_ownership)]
OwnerDep = Annotated[str | None, Depends(get_owner)]
MeshOptionsDep = Annotated[MeshOptions, Depends(get_mesh_options)]


async def check_owner(ownership: Ownership, owner: str | None, cloud_id: str) -> None:
    """UnknownCloud (404, as for any id it cannot see) unless keys are off or ``owner``
    uploaded the cloud."""
    if owner is not None and not await run_in_threadpool(ownership.owns, cloud_id, owner):
        raise UnknownCloud(cloud_id)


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
             responses=error_responses(400, 401, 408, 413, 415, 422, 429, 503))
async def upload_cloud(request: Request, settings: SettingsDep, engine: EngineDep,
                       cache: CacheDep, jobs: JobsDep, metrics: MetricsDep, budget: BudgetDep,
                       flights: FlightsDep, ownership: OwnershipDep, owner: OwnerDep,
                       format: CloudFormat = None) -> CloudCreated:
    """Parse, validate and encode a cloud once, and cache its encoding.

    The id is the content hash of the parsed points: uploading the same cloud again returns the
    same id at once (``cached: true``) without encoding it again; so do uploads of it that
    arrive while it is being encoded, here or on another replica sharing Redis.
    """
    # an upload keeps the points alone: its meshes are not coloured
    cloud, cloud_id = await read_cloud_upload(request, settings, budget, format, colours=False)
    points = cloud.points
    encoding, encode_s, cached = await encoding_for(cloud_id, points, cache, flights, jobs,
                                                    engine, metrics, settings.encode_lock_s,
                                                    "upload", settings.encode_claim_lease_s)
    if owner is not None:
        await run_in_threadpool(ownership.claim, cloud_id, owner)
    return CloudCreated(id=cloud_id, points=len(points), outliers=encoding.outliers,
                        bounds=encoding_bounds(encoding),
                        model_version=engine.model_version, precision=engine.precision,
                        encode_ms=encode_s * 1000,
                        cached=cached, tiles=encoding_tiles(encoding))


@router.get("/{cloud_id}", response_model=CloudInfo, responses=error_responses(401, 404, 422))
async def cloud_info(cloud_id: str, engine: EngineDep, cache: CacheDep, metrics: MetricsDep,
                     ownership: OwnershipDep, owner: OwnerDep) -> CloudInfo:
    """What is cached under this id: point count, bounds (upload units), model version."""
    await check_owner(ownership, owner, cloud_id)
    encoding = await cached_encoding(cache, metrics, cloud_id, "info")
    kept = encoding.local_points if isinstance(encoding, TiledEncoding) else encoding.points
    return CloudInfo(id=cloud_id, points=len(kept) + encoding.outliers,
                     outliers=encoding.outliers, bounds=encoding_bounds(encoding),
                     model_version=encoding.model_version, precision=engine.precision,
                     tiles=encoding_tiles(encoding))


@router.delete("/{cloud_id}", status_code=204, response_class=Response,
               responses=error_responses(401, 404, 422))
async def delete_cloud(cloud_id: str, cache: CacheDep, ownership: OwnershipDep,
                       owner: OwnerDep) -> Response:
    """Forget a cloud's encoding (on every replica sharing the cache). With API keys on, only
    an uploader's key may, and it forgets only its own claim until the last owner deletes."""
    if not CLOUD_ID.match(cloud_id):
        raise UnknownCloud(cloud_id)
    if owner is not None:
        await check_owner(ownership, owner, cloud_id)
        if await run_in_threadpool(ownership.release, cloud_id, owner) > 0:
            return Response(status_code=204)  # other keys still own it
    if not await run_in_threadpool(cache.delete, cloud_id):
        raise UnknownCloud(cloud_id)
    return Response(status_code=204)


@router.get("/{cloud_id}/mesh", response_class=Response, responses={
    **MESH_RESPONSES, **error_responses(401, 404, 415, 422, 429, 503)})
async def mesh_cloud(request: Request, cloud_id: str, engine: EngineDep, cache: CacheDep,
                     jobs: JobsDep, meshing: MeshOptionsDep,
                     metrics: MetricsDep, ownership: OwnershipDep, owner: OwnerDep,
                     resolution: Resolution = 128, voxel: Voxel = None,
                     format: MeshFormat = "glb",
                     region: Region = None, ensemble: Ensemble = 1,
                     raw: Raw = False, surface: Surface = "auto") -> Response:
    """A watertight mesh from the cached encoding, in the upload's coordinates.

    ``voxel``, when given, chooses the resolution whose voxel is nearest it
    (``surfr.resolution_for_voxel``). Re-meshing at another resolution or region reuses the
    encoding: no encoder run, and the
    decoder runs only where the cloud's value cache lacks a value (``X-Decoder-Queries``). 422
    ``no_surface`` when the cloud (or the region) has no surface to mesh. 304 when
    ``If-None-Match`` names the mesh's ``ETag`` and the cloud is still cached.
    """
    fmt = mesh_format(format)
    box = parse_region(region)
    meshing = meshing.replace(surface=surface)
    await check_owner(ownership, owner, cloud_id)
    asked = asked_size(resolution, voxel)
    unchanged = await not_modified(request, cache, cloud_id,
                                   mesh_etag(engine, cloud_id, asked, fmt, box, ensemble,
                                             meshing, cleanup_options(raw)))
    if unchanged is not None:
        return unchanged
    encoding = await cached_encoding(cache, metrics, cloud_id, "mesh")
    if voxel is not None:
        resolution = resolution_for_voxel(encoding, voxel, box)
    return await mesh_response(jobs, engine, metrics, encoding, cloud_id, resolution, fmt, box,
                               meshing, cache=cache, ensemble=ensemble, raw=raw, asked=asked)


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
             responses=error_responses(400, 401, 404, 408, 413, 415, 422, 429, 503))
async def cloud_sdf(cloud_id: str, request: Request, settings: SettingsDep, engine: EngineDep,
                    cache: CacheDep, jobs: JobsDep, metrics: MetricsDep, budget: BudgetDep,
                    ownership: OwnershipDep, owner: OwnerDep, meshing: MeshOptionsDep,
                    ensemble: Ensemble = 1) -> SdfResponse:
    """Signed distances (upload units, negative inside) at the posted query points.

    Inside ``distance_box`` (the model's cube around the cloud) they are the network's (with
    ``ensemble`` > 1 the mean of that many rotated encodings, the field such meshes are the
    zero set of); outside it, the distance to the cloud's bounding box: a lower bound, positive
    (outside).
    """
    queries = await read_sdf_queries(request, settings, budget)
    work = len(queries) * ensemble
    if work > settings.max_decoder_queries:
        raise PayloadTooLarge(f"{len(queries)} queries × ensemble {ensemble} = {work} decoder "
                              f"queries; the limit is {settings.max_decoder_queries} "
                              "(SURFR_MAX_DECODER_QUERIES): send fewer queries per request or "
                              "a smaller ensemble")
    await check_owner(ownership, owner, cloud_id)
    encoding = await cached_encoding(cache, metrics, cloud_id, "sdf")
    sdf = await jobs.run(engine.sdf, encoding, queries, ensemble, meshing, cost=work)
    lower_bounds, (cube_lo, cube_hi) = distance_box(encoding, queries)
    return SdfResponse(count=len(sdf), sdf=sdf.tolist(), lower_bounds=lower_bounds,
                       distance_box=Bounds(min=cube_lo.tolist(), max=cube_hi.tolist()))
