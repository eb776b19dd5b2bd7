"""Liveness, readiness and Prometheus metrics."""
from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from surfr.api.dependencies import get_owner
from surfr.api.routers.clouds import CacheDep, EngineDep, MetricsDep
from surfr.api.schemas import CacheStatus, Health, Readiness

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
async def healthz() -> Health:
    """The process answers (the container's HEALTHCHECK)."""
    return Health()


@router.get("/readyz", response_model=Readiness, response_model_exclude_none=True)
async def readyz(request: Request, engine: EngineDep, cache: CacheDep) -> Readiness:
    """Ready to serve: the model is loaded. ``degraded`` (still 200, still serving) when the
    shared cache is unreachable. With API keys on, only a request with a valid key gets more
    than the status (the model, the precision, the cache's backend and state)."""
    health = await run_in_threadpool(cache.health)
    status = "ready" if health.ok else "degraded"
    if request.app.state.settings.api_key_list and get_owner(request) is None:
        return Readiness(status=status)
    return Readiness(status=status, model_version=engine.model_version,
                     precision=engine.precision,
                     cache=CacheStatus(backend=health.backend, ok=health.ok,
                                       detail=health.detail))


@router.get("/metrics", response_class=Response,
            responses={200: {"content": {"text/plain": {}}}})
async def metrics(metrics: MetricsDep) -> Response:
    """Prometheus text exposition: requests, latency, cache hits/misses, engine stage times."""
    return Response(metrics.render(), media_type=metrics.content_type)
