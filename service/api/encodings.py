"""A cloud is encoded once: from the cache when it is there, else by one request in this
process (:class:`~service.singleflight.SingleFlight`) and one replica among those sharing Redis
(a claim with a timeout, ``EncodingCache.claim_encoding``); everyone else waits for that
encoding instead of running the encoder again.
"""
from __future__ import annotations

import asyncio
import logging

import numpy as np
from starlette.concurrency import run_in_threadpool

from surfr.api.jobs import RequestJobs
from surfr.api.mesh_endpoints import encode
from surfr.api.metrics import Metrics
from surfr.cache import EncodingCache
from surfr.model.engine import Encoding, Engine
from surfr.singleflight import SingleFlight

log = logging.getLogger("surfr.api")

CLAIM_POLL_S = 0.2
"""How often a replica waiting for another's encoding looks for it, in seconds."""


async def encoding_for(cloud_id: str, points: np.ndarray, cache: EncodingCache,
                       flights: SingleFlight, jobs: RequestJobs, engine: Engine,
                       metrics: Metrics, claim_s: float, operation: str
                       ) -> tuple[Encoding, float, bool]:
    """(the cloud's encoding, seconds this request spent encoding, whether it was already
    encoded, i.e. this request did not run the encoder)."""
    encoding = await run_in_threadpool(cache.get, cloud_id)
    metrics.cache_lookup(operation, encoding is not None)
    if encoding is not None:
        return encoding, 0.0, True

    async def encode_once() -> tuple[Encoding, float]:
        return await _encode_across_replicas(cloud_id, points, cache, jobs, engine, metrics,
                                             claim_s)

    (encoding, seconds), led = await flights.run(cloud_id, encode_once)
    if not led:  # another request of this process encoded it
        return encoding, 0.0, True
    return encoding, seconds, seconds == 0.0


async def _encode_across_replicas(cloud_id: str, points: np.ndarray, cache: EncodingCache,
                                  jobs: RequestJobs, engine: Engine, metrics: Metrics,
                                  claim_s: float) -> tuple[Encoding, float]:
    """Encode and cache, unless another replica holds the claim: then wait for its encoding
    (at most ``claim_s``, the claim's lifetime) and encode only if it never comes."""
    token = await run_in_threadpool(cache.claim_encoding, cloud_id, claim_s)
    if token is None:
        encoding = await _wait_for_other_replica(cloud_id, cache, claim_s)
        if encoding is not None:
            return encoding, 0.0
        token = await run_in_threadpool(cache.claim_encoding, cloud_id, claim_s)
    try:
        encoding, seconds = await encode(jobs, engine, metrics, points)
        await run_in_threadpool(cache.put, cloud_id, encoding)
        return encoding, seconds
    finally:
        if token is not None:
            await run_in_threadpool(cache.release_claim, cloud_id, token)


async def _wait_for_other_replica(cloud_id: str, cache: EncodingCache, claim_s: float
                                  ) -> Encoding | None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + claim_s
    while loop.time() < deadline:
        await asyncio.sleep(CLAIM_POLL_S)
        encoding = await run_in_threadpool(cache.get, cloud_id)
        if encoding is not None:
            return encoding
        if not await run_in_threadpool(cache.encoding_claimed, cloud_id):
            return await run_in_threadpool(cache.get, cloud_id)  # it may have just landed
    log.warning("another replica's claim on encoding %s outlived %.0f s; encoding here",
                cloud_id, claim_s)
    return None
