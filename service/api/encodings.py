"""A cloud is encoded once: from the cache when it is there, else by one request in this
process (:class:`~service.singleflight.SingleFlight`) and one replica among those sharing Redis
(a claim: a short lease its encoder renews, ``EncodingCache.claim_encoding``); everyone else
waits for that encoding instead of running the encoder again.
"""
from __future__ import annotations

import asyncio
import logging

import numpy as np
from starlette.concurrency import run_in_threadpool

from surfr.api.jobs import RequestJobs
from surfr.api.mesh_endpoints import encode
from surfr.api.metrics import Metrics
from surfr.cache import CacheUnavailable, EncodingCache
from surfr.model.engine import Encoding, Engine
from surfr.singleflight import SingleFlight

log = logging.getLogger("surfr.api")

CLAIM_POLL_S = 0.2
"""How often a replica waiting for another's encoding looks for it, in seconds."""


async def encoding_for(cloud_id: str, points: np.ndarray, cache: EncodingCache,
                       flights: SingleFlight, jobs: RequestJobs, engine: Engine,
                       metrics: Metrics, claim_s: float, operation: str,
                       lease_s: float = 10.0) -> tuple[Encoding, float, bool]:
    """(the cloud's encoding, seconds this request spent encoding, whether it was already
    encoded, i.e. this request did not run the encoder)."""
    encoding = await _cached(cache, cloud_id)
    metrics.cache_lookup(operation, encoding is not None)
    if encoding is not None:
        return encoding, 0.0, True

    async def encode_once() -> tuple[Encoding, float]:
        return await _encode_across_replicas(cloud_id, points, cache, jobs, engine, metrics,
                                             claim_s, lease_s)

    (encoding, seconds), led = await flights.run(cloud_id, encode_once)
    if not led:  # another request of this process encoded it
        return encoding, 0.0, True
    return encoding, seconds, seconds == 0.0


async def _cached(cache: EncodingCache, cloud_id: str) -> Encoding | None:
    """The cached encoding, or None: unknown, or unknown for now (the shared cache is
    unreachable; an upload then encodes here and keeps the encoding in memory)."""
    try:
        return await run_in_threadpool(cache.get, cloud_id)
    except CacheUnavailable:
        return None


async def _encode_across_replicas(cloud_id: str, points: np.ndarray, cache: EncodingCache,
                                  jobs: RequestJobs, engine: Engine, metrics: Metrics,
                                  claim_s: float, lease_s: float) -> tuple[Encoding, float]:
    """Encode and cache, unless another replica holds the claim: then wait for its encoding
    (at most ``claim_s``) and encode only if it never comes, or its claim lapses.

    The claim is a lease of ``lease_s`` seconds renewed every ``lease_s / 4`` while the encoder
    runs (:func:`_heartbeat`): a replica that dies mid-encode (kill -9, OOM) leaves a claim that
    lapses within ``lease_s``, and the others then encode the cloud themselves."""
    token = await run_in_threadpool(cache.claim_encoding, cloud_id, lease_s)
    if token is None:
        encoding = await _wait_for_other_replica(cloud_id, cache, claim_s)
        if encoding is not None:
            return encoding, 0.0
        token = await run_in_threadpool(cache.claim_encoding, cloud_id, lease_s)
    heartbeat = (asyncio.ensure_future(_heartbeat(cache, cloud_id, token, lease_s))
                 if token is not None else None)
    try:
        encoding, seconds = await encode(jobs, engine, metrics, points)
        await run_in_threadpool(cache.put, cloud_id, encoding)
        return encoding, seconds
    finally:
        if heartbeat is not None:
            heartbeat.cancel()
        if token is not None:
            await run_in_threadpool(cache.release_claim, cloud_id, token)


async def _heartbeat(cache: EncodingCache, cloud_id: str, token: str, lease_s: float) -> None:
    """Renew the claim every ``lease_s / 4`` seconds until cancelled (the encode has ended)."""
    while True:
        await asyncio.sleep(lease_s / 4)
        if not await run_in_threadpool(cache.renew_claim, cloud_id, token, lease_s):
            log.warning("the claim on encoding %s lapsed while encoding (another replica may "
                        "encode it too)", cloud_id)
            return


async def _wait_for_other_replica(cloud_id: str, cache: EncodingCache, claim_s: float
                                  ) -> Encoding | None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + claim_s
    while loop.time() < deadline:
        await asyncio.sleep(CLAIM_POLL_S)
        encoding = await _cached(cache, cloud_id)
        if encoding is not None:
            return encoding
        if not await run_in_threadpool(cache.encoding_claimed, cloud_id):
            return await _cached(cache, cloud_id)  # it may have just landed
    log.warning("another replica's claim on encoding %s outlived %.0f s; encoding here",
                cloud_id, claim_s)
    return None
