"""Prometheus metrics of one app: requests, latency, cache hits and misses, engine stage times.

Each app owns its registry, so several apps (tests, two replicas in one process) never share
counters. ``GET /metrics`` serves :meth:`Metrics.render`.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Mapping

from prometheus_client import (CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram,
                               generate_latest)
from starlette.types import ASGIApp, Message, Receive, Scope, Send

LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
"""Request and stage latency buckets, seconds: from a cache lookup to a mesh at 512."""


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter("surfr_requests", "HTTP requests answered.",
                                ["method", "route", "status"], registry=self.registry)
        self.latency = Histogram("surfr_request_duration_seconds", "HTTP request latency.",
                                 ["method", "route"], buckets=LATENCY_BUCKETS_S,
                                 registry=self.registry)
        self.cache_hits = Counter("surfr_cache_hits", "Encoding cache lookups that found the id.",
                                  ["operation"], registry=self.registry)
        self.cache_misses = Counter("surfr_cache_misses",
                                    "Encoding cache lookups that did not find the id.",
                                    ["operation"], registry=self.registry)
        self.stage_seconds = Histogram("surfr_stage_seconds",
                                       "Engine stage times (encode, knn, decode, ...).",
                                       ["stage"], buckets=LATENCY_BUCKETS_S,
                                       registry=self.registry)
        self.jobs_running = Gauge("surfr_jobs_running", "Engine jobs running now.",
                                  registry=self.registry)
        self.rejected_busy = Counter("surfr_rejected_busy",
                                     "Requests answered 503 because every engine slot was busy.",
                                     registry=self.registry)

    def cache_lookup(self, operation: str, hit: bool) -> None:
        (self.cache_hits if hit else self.cache_misses).labels(operation).inc()

    def stages(self, timings: Mapping[str, float]) -> None:
        """Record an engine result's per-stage seconds."""
        for stage, seconds in timings.items():
            self.stage_seconds.labels(stage).observe(seconds)

    def watch(self, name: str, documentation: str, read: Callable[[], float]) -> None:
        """A gauge read at scrape time, e.g. the cache's byte count or its backend failures."""
        Gauge(name, documentation, registry=self.registry).set_function(read)

    def render(self) -> bytes:
        return generate_latest(self.registry)


class MetricsMiddleware:
    """Counts every request and observes its latency, labelled by the route's path template
    (``/v1/clouds/{cloud_id}/mesh``, never the id itself, so label sets stay few)."""

    def __init__(self, app: ASGIApp, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = scope.get("route")
            label = getattr(route, "path", "unmatched")
            self.metrics.requests.labels(scope["method"], label, str(status)).inc()
            self.metrics.latency.labels(scope["method"], label).observe(
                time.perf_counter() - start)
