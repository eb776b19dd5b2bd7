"""FastAPI dependencies: the process-wide objects the lifespan puts on ``app.state``, and who
the caller is.

Tests replace any of them with ``app.dependency_overrides[get_engine] = ...``.
"""
from __future__ import annotations

from fastapi import Request

from surfr.api.auth import OWNER_STATE
from surfr.api.job_queue import JobQueue
from surfr.api.jobs import RequestJobs
from surfr.api.metrics import Metrics
from surfr.api.ownership import Ownership
from surfr.api.settings import Settings
from surfr.api.uploads import BodyBudget
from surfr.cache import EncodingCache
from surfr.model.engine import Engine
from surfr.options import MeshOptions
from surfr.singleflight import SingleFlight


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


def get_engine(request: Request) -> Engine:
    return request.app.state.engine


def get_mesh_options(request: Request) -> MeshOptions:
    """The meshing settings this service meshes and answers signed distances with."""
    return request.app.state.mesh_options


def get_cache(request: Request) -> EncodingCache:
    return request.app.state.cache


def get_jobs(request: Request) -> RequestJobs:
    """The job runner, dropping this request's queued jobs if its client goes away."""
    return request.app.state.jobs.for_request(request)


def get_job_queue(request: Request) -> JobQueue:
    """The queue of /v1/jobs: RQ on SURFR_REDIS_URL, or jobs in this process."""
    return request.app.state.job_queue


def get_body_budget(request: Request) -> BodyBudget:
    return request.app.state.body_budget


def get_flights(request: Request) -> SingleFlight:
    return request.app.state.encode_flights


def get_ownership(request: Request) -> Ownership:
    return request.app.state.ownership


def get_owner(request: Request) -> str | None:
    """The caller's owner id when API keys are on (set by ApiKeyMiddleware), else None."""
    return request.scope.get("state", {}).get(OWNER_STATE)
