"""Pydantic models of every JSON request and response body, as the OpenAPI schema shows them."""
from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vector3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]


class FieldError(BaseModel):
    """One invalid field of a request (FastAPI's validation error, without the input echoed)."""

    loc: list[str | int] = Field(description="Where: e.g. ['query', 'resolution'].")
    msg: str
    type: str


class ErrorBody(BaseModel):
    """Every error response: the HTTP status, a stable code and a message saying what to change."""

    status: int = Field(examples=[422])
    error: str = Field(description="Stable machine-readable code.", examples=["invalid_input"])
    message: str = Field(examples=["the cloud has 3 points; at least 16 are needed"])
    detail: list[FieldError] | None = Field(None, description="Per-field problems (422 only).")


class Bounds(BaseModel):
    """Axis-aligned bounding box of a cloud, in the upload's coordinates and units."""

    min: Vector3
    max: Vector3


class CloudInfo(BaseModel):
    """A cached cloud: what GET /v1/clouds/{id} returns."""

    id: str = Field(description="Content hash of the parsed points (sha256, hex).")
    points: int = Field(description="Number of points uploaded.")
    outliers: int = Field(description="Points left out of the encoding as strays: farther than a "
                                      "few point spacings from the cloud's main body.")
    bounds: Bounds = Field(description="Of the points encoded (outliers left out).")
    model_version: str
    precision: str = Field(description="The graphs that encode and decode it: int8 or fp32.")
    tiles: dict | None = Field(
        default=None, description="For a cloud reconstructed in tiles (a scene: more points, or "
        "a finer spacing, than one cube resolves): the tile plan — tiles, grid, core_side, "
        "span_side and spacing in the upload's units. None for an object in one cube.")


class CloudCreated(CloudInfo):
    """The answer to an upload."""

    encode_ms: float = Field(description="Time spent encoding; 0 when the cloud was cached.")
    cached: bool = Field(description="True when this cloud was already encoded (not encoded "
                                     "again).")


class SdfRequest(BaseModel):
    """Query points for POST /v1/clouds/{id}/sdf, in the upload's coordinates."""

    model_config = ConfigDict(extra="forbid")

    points: list[Vector3] = Field(min_length=1, examples=[[[0.0, 0.0, 0.0], [0.5, 0.1, 0.2]]])


class SdfResponse(BaseModel):
    """Signed distances in the upload's units, negative inside, one per query point."""

    count: int
    sdf: list[float] = Field(description="Inside ``distance_box``: the network's signed "
                                         "distance. Outside: the distance to the cloud's "
                                         "bounding box, a lower bound (positive, outside).")
    lower_bounds: int = Field(0, description="How many queries lie outside ``distance_box`` "
                                             "(their value is the lower bound).")
    distance_box: Bounds | None = Field(None, description="The model's cube around the cloud "
                                                          "(upload units), where the SDF is "
                                                          "the network's distance.")


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class CacheStatus(BaseModel):
    backend: Literal["memory", "redis"]
    ok: bool
    detail: str


class Readiness(BaseModel):
    """``degraded``: the service answers, but its shared cache (Redis) is unreachable, so ids
    uploaded to other replicas are answered 503 here and uploads stay on this replica. With API
    keys on, a request without a valid key gets ``status`` alone."""

    status: Literal["ready", "degraded"]
    model_version: str | None = None
    precision: str | None = Field(None, description="The graphs this replica runs: int8 or "
                                                    "fp32.")
    cache: CacheStatus | None = None


JobState = Literal["queued", "running", "finished", "failed", "cancelled"]


class JobProgress(BaseModel):
    """How far a job has got."""

    stage: Literal["queued", "encoding", "meshing", "writing", "done"] = "queued"
    tiles_done: int | None = Field(None, description="A tiled cloud (a scene): tiles refined.")
    tiles_total: int | None = Field(None, description="Tiles to refine so far (grows while "
                                                      "neighbours the surface reaches join).")
    eta_s: float | None = Field(None, description="Seconds left to mesh, estimated from the "
                                                  "tiles refined so far; None until one is.")
    workers: dict[str, int] | None = Field(
        None, description="With workers on a queue: tiles refined by each worker so far (the "
                          "tiles of one scene are shared by every worker).")


class JobInfo(BaseModel):
    """A job: what GET /v1/jobs/{id} returns (and POST /v1/jobs, with 202)."""

    id: str
    state: JobState
    progress: JobProgress
    cloud_id: str = Field(description="The cloud's id (as POST /v1/clouds would give it).")
    points: int
    parameters: dict = Field(description="The mesh parameters the job runs with.")
    created_at: float = Field(description="Unix time the job was submitted.")
    started_at: float | None = None
    ended_at: float | None = None
    error: ErrorBody | None = Field(None, description="Why a failed job failed: the body the "
                                                      "synchronous endpoint would answer.")
    result: dict | None = Field(None, description="A finished job's mesh: format, bytes, "
                                                  "vertices, faces; GET .../result has it.")


def error_responses(*statuses: int) -> dict[int, dict]:
    """OpenAPI ``responses`` entries for these error statuses, all with the ErrorBody schema."""
    return {status: {"model": ErrorBody} for status in statuses}
