"""The FastAPI app: ``create_app(settings)``, and ``app`` for ``uvicorn surfr.api.app:app``.

The lifespan loads the engine (its ONNX graphs, hash-checked) once per process, warms it up on
a sphere (``Engine.warm_up``, unless ``SURFR_WARM_UP=false``) and opens the encoding cache:
Redis when ``SURFR_REDIS_URL`` is set, else an in-process LRU.
"""
from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from starlette.middleware.cors import CORSMiddleware

from surfr.options import DEFAULT_MESH
from surfr.api.auth import ApiKeyMiddleware, cors_options
from surfr.api.errors import QueueUnavailable, install_error_handlers
from surfr.api.job_queue import build_job_queue
from surfr.api.jobs import JobRunner
from surfr.api.metrics import Metrics, MetricsMiddleware
from surfr.api.ownership import build_ownership, owner_secret
from surfr.api.ratelimit import RateLimitMiddleware
from surfr.api.routers import clouds, health, jobs, reconstruct, web
from surfr.api.settings import Settings
from surfr.api.uploads import BodyBudget
from surfr.cache import EncodingCache, MemoryCache, RedisCache
from surfr.model.engine import Engine
from surfr.singleflight import SingleFlight

log = logging.getLogger("surfr.api")
LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"

DESCRIPTION = """Watertight meshes from raw, unoriented point clouds (SurfR, CPU, onnxruntime).

Upload a cloud once (`POST /v1/clouds`): it is encoded and cached under its content hash. Then
mesh it at any resolution or region (`GET /v1/clouds/{id}/mesh`) or query signed distances
(`POST /v1/clouds/{id}/sdf`) without encoding it again. `POST /v1/reconstruct` does both at once;
`POST /v1/jobs` does it as a job to watch and fetch later, for clouds that take minutes.
Every error is a JSON body with `status`, `error` and `message`."""


def build_cache(settings: Settings, graphs_id: str,
                scales: tuple[int, ...] | None = None) -> EncodingCache:
    memory = MemoryCache(settings.cache_bytes)
    if settings.redis_url is None:
        return memory
    return RedisCache(settings.redis_url, graphs_id, settings.redis_ttl_s, fallback=memory,
                      timeout_s=settings.redis_timeout_s, retry_s=settings.redis_retry_s,
                      scales=scales)


def create_app(settings: Settings | None = None) -> FastAPI:
    """A service app; nothing heavy happens until its lifespan starts (engine, cache)."""
    settings = settings or Settings()
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if not logging.getLogger().handlers:  # uvicorn configures only its own loggers
            logging.basicConfig(level=logging.INFO, format=LOG_FORMAT)
        engine = Engine(settings.artifacts, threads=settings.threads,
                        precision=settings.precision)
        if settings.warm_up:
            log.info("engine warmed up in %.2f s", engine.warm_up())
        cache = build_cache(settings, engine.graphs_id, engine.scales)
        app.state.ownership = build_ownership(settings.redis_url, engine.graphs_id,
                                              settings.redis_ttl_s, settings.redis_timeout_s,
                                              settings.redis_retry_s)
        app.state.engine, app.state.cache = engine, cache
        app.state.jobs = JobRunner(settings.max_concurrent_jobs, settings.queue_timeout_s,
                                   settings.retry_after_s, metrics, settings.trim_memory,
                                   settings.short_job_slots, settings.long_job_queries,
                                   settings.max_decoder_queries)
        app.state.job_queue = build_job_queue(settings, engine, cache)
        log.info("SurfR model %s loaded; cache: %s", engine.model_version, cache.health().detail)
        try:
            yield
        finally:
            app.state.job_queue.close()
            if isinstance(cache, RedisCache):
                cache.close()

    # /docs comes from routers.web, with the packaged swagger-ui (no CDN); no ReDoc (CDN only).
    app = FastAPI(title="SurfR", version="1", description=DESCRIPTION, lifespan=lifespan,
                  docs_url=None, redoc_url=None)
    app.state.settings, app.state.metrics = settings, metrics
    app.state.mesh_options = DEFAULT_MESH  # the library's defaults (docs/operations.md)
    app.state.body_budget = BodyBudget(settings.max_body_bytes_in_flight)
    app.state.encode_flights = SingleFlight()

    def memory_bytes() -> float:
        cache = getattr(app.state, "cache", None)
        memory = cache.fallback if isinstance(cache, RedisCache) else cache
        return memory.nbytes if memory is not None else 0

    metrics.watch("surfr_cache_memory_bytes", "Bytes of encodings held in this process.",
                  memory_bytes)
    metrics.watch("surfr_cache_backend_failures", "Redis calls that failed since start.",
                  lambda: getattr(getattr(app.state, "cache", None), "failures", 0))

    def jobs_waiting() -> float:
        queue = getattr(app.state, "job_queue", None)
        try:
            return queue.waiting() if queue is not None else 0
        except QueueUnavailable:
            return float("nan")

    metrics.watch("surfr_jobs_waiting", "Jobs of POST /v1/jobs queued, waiting for a worker "
                  "(NaN while Redis is unreachable).", jobs_waiting)
    install_error_handlers(app)
    # Innermost first: the rate limit needs the caller the key check found; metrics count
    # the 401s and 429s too; CORS answers browsers' preflights before any key is asked for.
    app.add_middleware(RateLimitMiddleware, per_minute=settings.rate_limit_per_minute)
    secret = owner_secret(settings.owner_secret.get_secret_value()
                          if settings.owner_secret is not None else None,
                          settings.redis_url is not None and bool(settings.api_key_list))
    app.add_middleware(ApiKeyMiddleware, settings=settings, owner_secret=secret)
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    if settings.cors_origin_list:
        app.add_middleware(CORSMiddleware, **cors_options(settings))
    for module in (clouds, reconstruct, jobs, health):
        app.include_router(module.router)
    web.install(app)
    return app


app = create_app()
