"""Service settings, read from the environment (prefix ``SURFR_``) by pydantic-settings.

Example: ``SURFR_REDIS_URL=redis://redis:6379/0 uvicorn service.api.app:app``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Limits, engine threads, cache and concurrency of one service process."""

    model_config = SettingsConfigDict(env_prefix="SURFR_", frozen=True)

    artifacts: Path | None = Field(
        None, description="Folder with encoder.onnx, decoder.onnx and model.json; "
                          "None: the graphs shipped in the package.")
    threads: int | None = Field(
        None, ge=1, description="onnxruntime intra-op threads per engine call; None: all cores.")
    decoder_precision: Literal["fp32", "int8"] = Field(
        "fp32", description="Decoder graph: fp32, or int8 (faster; see bench/NOTES.md).")
    max_upload_bytes: int = Field(
        64 * 2**20, ge=1, description="Largest request body accepted, in bytes (413 above).")
    max_points: int = Field(
        500_000, ge=16, description="Most points in an uploaded cloud (413 above).")
    max_queries: int = Field(
        1_000_000, ge=1, description="Most query points in one /sdf request (413 above).")
    cache_bytes: int = Field(
        1 * 2**30, ge=0, description="Byte budget of the in-process encoding cache (LRU). With "
                                     "Redis it holds only what could not be written to Redis.")
    redis_url: str | None = Field(
        None, description="redis://host:port/db: share encodings between replicas; None: "
                          "in-process cache only.")
    redis_ttl_s: int = Field(
        24 * 3600, ge=1, description="Seconds an encoding lives in Redis after its last use.")
    redis_timeout_s: float = Field(
        1.0, gt=0, description="Socket timeout of each Redis call, in seconds.")
    redis_retry_s: float = Field(
        5.0, ge=0, description="After a Redis failure, seconds before the cache tries Redis "
                               "again (meanwhile it answers from memory without waiting).")
    max_concurrent_jobs: int = Field(
        2, ge=1, description="Engine jobs (encode, mesh, sdf) running at once in this process.")
    queue_timeout_s: float = Field(
        10.0, ge=0, description="Seconds a request waits for a free job slot before 503.")
    retry_after_s: int = Field(
        5, ge=1, description="Retry-After header (seconds) sent with a 503.")
