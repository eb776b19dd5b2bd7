"""/v1/jobs: a reconstruction as a job — submit (202), watch, fetch the mesh, cancel.

``POST /v1/jobs`` takes exactly what ``POST /v1/reconstruct`` takes; the body is parsed and
checked before the answer, so a bad upload gets the same 4xx body, and the cloud goes to the
spool. The work runs on ``surfr worker`` processes (RQ on SURFR_REDIS_URL), or without Redis in a
background thread of this process (``surfr.api.job_queue``).
"""
from __future__ import annotations

import time
import uuid
from typing import Annotated

from fastapi import APIRouter, Depends, Path, Request
from fastapi.responses import FileResponse, JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from surfr.api.dependencies import get_job_queue
from surfr.api.errors import JobNotFinished, UnknownJob
from surfr.api.job_queue import ENDED_STATES, JobQueue
from surfr.api.job_work import JobSpec
from surfr.api.mesh_endpoints import (MESH_CACHE_CONTROL, Ensemble, MeshFormat, Raw, Region,
                                      Resolution, Surface, Voxel, mesh_format, parse_region)
from surfr.api.routers.clouds import (CLOUD_BODY, BudgetDep, MeshOptionsDep, OwnerDep,
                                      OwnershipDep, SettingsDep)
from surfr.api.schemas import JobInfo, error_responses
from surfr.api.uploads import CloudFormat, read_cloud_upload, spool_cloud_upload
from surfr.io.formats import MESH_MEDIA_TYPES

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

QueueDep = Annotated[JobQueue, Depends(get_job_queue)]
JobId = Annotated[str, Path(description="The job's id, from POST /v1/jobs (32 hex digits).",
                            examples=["3f2b8c1e9d7a4e6fb0c5a1d2e3f40516"])]


async def visible_job(queue: JobQueue, job_id: str, owner: str | None) -> JobInfo:
    """The job, or UnknownJob (404): unknown, expired, or (keys on) another key's."""
    found = await run_in_threadpool(queue.info, job_id)
    if found is None or (owner is not None and found[1] != owner):
        raise UnknownJob(job_id)
    return found[0]


def job_body(info: JobInfo) -> dict:
    """The JSON of a job; its error exactly as the synchronous endpoint's body."""
    body = info.model_dump(mode="json")
    if info.error is not None:
        body["error"] = info.error.model_dump(exclude_none=True)
    return body


@router.post("", status_code=202, response_model=JobInfo,
             openapi_extra={"requestBody": CLOUD_BODY},
             responses=error_responses(400, 401, 408, 413, 415, 422, 429, 503))
async def submit_job(request: Request, settings: SettingsDep, budget: BudgetDep,
                     queue: QueueDep, ownership: OwnershipDep, owner: OwnerDep,
                     meshing: MeshOptionsDep, resolution: Resolution = 128,
                     voxel: Voxel = None, format: MeshFormat = "glb", region: Region = None,
                     input_format: CloudFormat = None, ensemble: Ensemble = 1, raw: Raw = False,
                     surface: Surface = "auto") -> JSONResponse:
    """Submit a reconstruction: the body and parameters of ``POST /v1/reconstruct`` (limits:
    SURFR_MAX_JOB_POINTS, SURFR_MAX_JOB_BYTES); LAS and LAZ surveys too. A raw body is
    streamed to the job spool as it arrives (SURFR_SPOOL_BYTES). 202 with the job and its
    ``Location``; the mesh's vertices are coloured when the cloud has colours. ``voxel``
    (instead of ``resolution``) is resolved once the cloud is encoded: a voxel no resolution
    fits fails the job with 422 ``invalid_input``; the result names the resolution used."""
    fmt = mesh_format(format)
    parse_region(region)  # a region that is not a box: 422 now, not a failed job
    job_id = uuid.uuid4().hex
    if request.headers.get("content-type", "").startswith("multipart/form-data"):
        cloud, cloud_id = await read_cloud_upload(request, settings, budget, input_format,
                                                  for_job=True)
    else:  # streamed to the spool as it arrives
        cloud, cloud_id = await spool_cloud_upload(request, settings, queue.spool, job_id,
                                                   input_format)
    spec = JobSpec(job_id=job_id, cloud_id=cloud_id, points=len(cloud.points),
                   resolution=resolution, fmt=fmt, region=region, ensemble=ensemble, raw=raw,
                   surface=surface, meshing=meshing.replace(surface=surface), owner=owner,
                   created_at=time.time(), voxel=voxel)
    try:
        await run_in_threadpool(queue.spool.put_cloud, spec.job_id, cloud.points, cloud.colors)
    except BaseException:
        await run_in_threadpool(queue.spool.remove, spec.job_id)
        raise
    try:
        info = await run_in_threadpool(queue.submit, spec)
    except BaseException:
        await run_in_threadpool(queue.spool.remove, spec.job_id)
        raise
    if owner is not None:
        await run_in_threadpool(ownership.claim, cloud_id, owner)
    return JSONResponse(job_body(info), status_code=202,
                        headers={"Location": f"/v1/jobs/{spec.job_id}"})


@router.get("/{job_id}", response_model=JobInfo, responses=error_responses(401, 404, 503))
async def get_job(job_id: JobId, queue: QueueDep, owner: OwnerDep) -> JSONResponse:
    """The job's state (queued, running, finished, failed, cancelled), progress (stage; tiles
    done / total and an ETA for a tiled cloud) and, once failed, its error body."""
    return JSONResponse(job_body(await visible_job(queue, job_id, owner)))


@router.get("/{job_id}/result", response_class=Response,
            responses={200: {"description": "The mesh file."},
                       **error_responses(401, 404, 409, 503)})
async def job_result(job_id: JobId, queue: QueueDep, owner: OwnerDep) -> Response:
    """The finished job's mesh file, with the headers of ``POST /v1/reconstruct``'s answer;
    409 ``job_not_finished`` before that."""
    info = await visible_job(queue, job_id, owner)
    if info.state != "finished":
        why = f": {info.error.message}" if info.error is not None else ""
        raise JobNotFinished(f"job {job_id} is {info.state}{why}; its mesh is there once "
                             "GET /v1/jobs/{id} says finished")
    result = info.result or {}
    fmt = result.get("format", info.parameters["format"])
    spec_resolution = info.parameters["resolution"]
    path = await run_in_threadpool(queue.spool.result, job_id, fmt)
    if path is None:
        raise UnknownJob(job_id)
    headers = {
        "Content-Disposition": f'attachment; filename="{info.cloud_id[:16]}-'
                               f'{result.get("resolution", spec_resolution)}.{fmt}"',
        "X-Cloud-Id": info.cloud_id,
        "X-Mesh-Vertices": str(result.get("vertices", "")),
        "X-Mesh-Faces": str(result.get("faces", "")),
        "X-Decoder-Queries": str(result.get("decoder_queries", "")),
        "ETag": result.get("etag", ""),
        "Cache-Control": MESH_CACHE_CONTROL,
    }
    return FileResponse(path, media_type=MESH_MEDIA_TYPES[fmt], headers=headers)


@router.delete("/{job_id}", response_model=JobInfo, responses={
    204: {"description": "The job had ended: it and its mesh are removed."},
    **error_responses(401, 404, 503)})
async def cancel_job(job_id: JobId, queue: QueueDep, owner: OwnerDep) -> Response:
    """Cancel a queued or running job (a running one stops at its next decoder batch; the
    answer shows its state now). A job that has ended is removed with its mesh: 204."""
    info = await visible_job(queue, job_id, owner)
    if info.state in ENDED_STATES:
        await run_in_threadpool(queue.forget, job_id)
        return Response(status_code=204)
    await run_in_threadpool(queue.cancel, job_id)
    return JSONResponse(job_body(await visible_job(queue, job_id, owner)))
