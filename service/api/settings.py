"""Service settings, read from the environment (prefix ``SURFR_``) by pydantic-settings.

Example: ``SURFR_REDIS_URL=redis://redis:6379/0 uvicorn surfr.api.app:app``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

from surfr.model.artifacts import DEFAULT_PRECISION


class Settings(BaseSettings):
    """Limits, engine threads, cache and concurrency of one service process."""

    model_config = SettingsConfigDict(env_prefix="SURFR_", frozen=True)

    artifacts: Path | None = Field(
        None, description="Folder with encoder.onnx, decoder.onnx and model.json; "
                          "None: the graphs shipped in the package.")
    threads: int | None = Field(
        None, ge=1, description="encoder chunks and decoder batches run side by side per engine "
        "call, one thread each; None: all cores.")
    precision: Literal["fp32", "int8"] = Field(
        DEFAULT_PRECISION,
        description="Encoder and decoder graphs: int8 (faster), or fp32 (docs/results.md).")
    warm_up: bool = Field(
        True, description="At start-up, encode and mesh a sphere once (Engine.warm_up): the "
                          "first request does not pay the graphs' first-run costs, and a model "
                          "that cannot mesh a sphere stops the process before it serves.")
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
    max_decoder_queries: int = Field(
        4_000_000, ge=1, description="Decoder queries one request may run (an /sdf request's "
        "queries × ensemble members, a mesh's voxels × members, counted as it decodes): 413 "
        "above, before any work for /sdf, as soon as it is passed for a mesh.")
    long_job_queries: int = Field(
        500_000, ge=0, description="A job estimated to need more decoder queries than this "
        "(/sdf: queries × ensemble; mesh: 4 × resolution² × ensemble) is long: long jobs may "
        "hold every engine slot but SURFR_SHORT_JOB_SLOTS.")
    short_job_slots: int = Field(
        1, ge=0, description="Engine slots long jobs may not take (they always get at least "
        "one), so uploads and ordinary meshes keep running beside heavy requests.")
    retry_after_s: int = Field(
        5, ge=1, description="Retry-After header (seconds) sent with a 503.")
    body_timeout_s: float = Field(
        60.0, gt=0, description="Seconds a client has to send its whole request body (408 "
                                "after), so slow senders cannot hold memory and sockets.")
    max_body_bytes_in_flight: int = Field(
        256 * 2**20, ge=1, description="Bytes of request bodies this process holds at once "
                                       "(being received or parsed); a request that would "
                                       "exceed it gets 503 + Retry-After.")
    encode_lock_s: float = Field(
        120.0, gt=0, description="With Redis: how long the other replicas wait at most for the "
                                 "encoding of a cloud one replica has claimed.")
    encode_claim_lease_s: float = Field(
        10.0, gt=0, description="With Redis: the lease of a replica's claim to encode a cloud, "
                                "renewed every quarter of it while its encoder runs, so the "
                                "claim of a replica that died lapses within this many seconds.")
    trim_memory: bool = Field(
        True, description="After each engine job, ask glibc (malloc_trim) to return freed "
                          "heap pages to the system (docs/results.md, \"Memory\").")
    api_keys: str | None = Field(
        None, description="Comma-separated API keys; set: every /v1 request needs one "
                          "(Authorization: Bearer <key> or X-API-Key: <key>), else 401, and a "
                          "cloud belongs to the keys that uploaded it. None: no keys.")
    owner_secret: SecretStr | None = Field(
        None, description="Secret of the HMAC that turns an API key into the owner id stored "
        "beside a cloud (never the key itself). Set the same value on every replica sharing "
        "Redis; None: a random secret per process (owners then differ between replicas and "
        "restarts).")
    metrics_need_key: bool = Field(
        True, description="With API keys on, /metrics needs a key too.")
    docs_need_key: bool = Field(
        False, description="With API keys on, /docs, /redoc and /openapi.json need a key too.")
    cors_origins: str | None = Field(
        None, description="Comma-separated origins allowed to call the API from a browser "
                          "(CORS), or *; None: no CORS headers.")
    rate_limit_per_minute: int = Field(
        0, ge=0, description="Requests a minute allowed per API key (per client address "
                             "without keys), per replica, with bursts of as many; 0: no limit. "
                             "429 + Retry-After above.")

    auth_failures_per_minute: int = Field(
        10, ge=0, description="Requests with an unknown API key allowed a minute per client "
        "address, with bursts of as many; past them the address gets 429 + Retry-After for "
        "every request that needs a key (its keys are not checked) until the bucket refills. "
        "0: no limit.")
    trusted_proxies: str | None = Field(
        None, description="Comma-separated addresses or networks (CIDR) of the reverse proxies "
        "whose X-Forwarded-For / X-Forwarded-Proto `surfr serve` honours (the client address "
        "the rate limits see); None: none, the peer's address is the client's.")
    header_timeout_s: float = Field(
        10.0, gt=0, description="`surfr serve`: seconds a connection has to send a request's "
        "line and headers, from its opening or its previous response (408 and closed after).")
    keep_alive_s: int = Field(
        5, ge=1, description="`surfr serve`: seconds an idle keep-alive connection stays open.")
    max_connections: int = Field(
        1000, ge=1, description="`surfr serve`: connections plus requests in progress at once "
        "(uvicorn's limit_concurrency); a request beyond them gets 503.")
    max_header_bytes: int = Field(
        16384, ge=1024, description="`surfr serve`: largest request line plus headers, in bytes "
        "(uvicorn's h11_max_incomplete_event_size; 400 above).")

    max_job_points: int = Field(
        30_000_000, ge=16, description="Most points in a cloud sent to POST /v1/jobs (413 "
        "above); a 20M-point survey's job peaks under 2 GB per process.")
    max_job_bytes: int = Field(
        4 * 2**30, ge=1, description="Largest POST /v1/jobs body, in bytes (413 above). A raw "
        "body is streamed to the spool as it arrives (never held in memory); a multipart form "
        "is held, and counts against SURFR_MAX_BODY_BYTES_IN_FLIGHT.")
    job_body_timeout_s: float = Field(
        3600.0, gt=0, description="Seconds a client has to send a POST /v1/jobs body (408 "
        "after).")
    job_timeout_s: int = Field(
        3600, ge=1, description="Seconds a job may run before it is stopped and failed.")
    job_retries: int = Field(
        2, ge=0, description="Times a job is run again, by another worker, when the worker "
        "running it stops (killed, out of memory, its machine gone); the tiles it refined are "
        "kept. A job that fails on its own (bad input, no surface) is not run again.")
    worker_heartbeat_s: float = Field(
        10.0, gt=0, description="How often a worker running a job tells Redis it is alive; a "
        "job not heard of for 4 beats counts as abandoned (SURFR_JOB_RETRIES).")
    redis_outage_s: float = Field(
        10.0, ge=0, description="Seconds a worker whose Redis went away mid-job waits for it "
        "to answer again before it settles the job: back and still holding the job, its "
        "failure (or result) is recorded; back empty, the job is dropped with its files.")
    tile_lease_s: float = Field(
        30.0, gt=0, description="Seconds a worker may hold one tile of a shared scene job "
        "before the tile is given to another worker (its own worker presumed lost).")
    job_queued_ttl_s: int = Field(
        24 * 3600, ge=1, description="Seconds a job may wait in the queue for a worker; "
                                     "with Redis, one still queued then is discarded.")
    job_result_ttl_s: int = Field(
        3600, ge=1, description="Seconds a finished, failed or cancelled job (its state and "
                                "its mesh file) is kept after it ends.")
    spool_dir: Path | None = Field(
        None, description="Folder holding the clouds of jobs and their mesh files; with "
        "Redis, a folder every API replica and worker shares. None: surfr-spool in the "
        "system's temporary folder.")
    spool_bytes: int = Field(
        8 * 2**30, ge=1, description="Bytes the spool folder may hold (clouds and mesh files); "
        "a job that would pass it is refused with 503 + Retry-After.")

    @property
    def api_key_list(self) -> tuple[str, ...]:
        """The configured API keys (empty: keys are off)."""
        return _split(self.api_keys)

    @property
    def cors_origin_list(self) -> tuple[str, ...]:
        return _split(self.cors_origins)


def _split(text: str | None) -> tuple[str, ...]:
    return tuple(part.strip() for part in (text or "").split(",") if part.strip())
