"""FastAPI dependencies: the process-wide objects the lifespan puts on ``app.state``.

Tests replace any of them with ``app.dependency_overrides[get_engine] = ...``.
"""
from __future__ import annotations

from fastapi import Request

from service.api.jobs import JobRunner
from service.api.metrics import Metrics
from service.api.settings import Settings
from service.cache import EncodingCache
from service.engine import Engine


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


def get_engine(request: Request) -> Engine:
    return request.app.state.engine


def get_cache(request: Request) -> EncodingCache:
    return request.app.state.cache


def get_jobs(request: Request) -> JobRunner:
    return request.app.state.jobs
