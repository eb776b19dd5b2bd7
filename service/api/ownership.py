"""Which API keys own a cloud, when API keys are on (SURFR_API_KEYS).

Ids are content hashes, so anyone holding a public scan can compute its id; with keys on, a
cloud is visible (info, mesh, sdf) only to the keys that uploaded it, and DELETE by one of them
removes only its claim: the encoding goes when its last owner deletes it. Owners are recorded as
an HMAC of the key under the server's secret (never the key itself): in this process, or in Redis next to the encodings so
that every replica agrees (falling back to memory while Redis is unreachable).
"""
from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
import threading
import time
from typing import Protocol

import redis
from redis.backoff import NoBackoff
from redis.retry import Retry

from surfr.cache import CacheUnavailable

log = logging.getLogger("surfr.ownership")


def owner_of(api_key: str, secret: bytes) -> str:
    """The id stored for an API key: HMAC-SHA256 of the key under the server's secret
    (SURFR_OWNER_SECRET), so Redis never holds a usable key, and its contents alone do not let
    anyone test guesses of keys offline."""
    return hmac.new(secret, f"surfr-api-key:{api_key}".encode(), hashlib.sha256).hexdigest()


def owner_secret(configured: str | None, shared_store: bool) -> bytes:
    """The HMAC secret of owner ids: SURFR_OWNER_SECRET, else a random one for this process
    (owner ids then differ between replicas and restarts: logged when they share Redis)."""
    if configured:
        return configured.encode()
    if shared_store:
        log.warning("SURFR_OWNER_SECRET is not set: this replica's owner ids are its own, so "
                    "clouds uploaded with a key through another replica (or before a restart) "
                    "are not found for that key here; set the same secret on every replica")
    return secrets.token_bytes(32)


class Ownership(Protocol):
    def claim(self, cloud_id: str, owner: str) -> None:
        """Record ``owner`` as an owner of the cloud."""

    def owns(self, cloud_id: str, owner: str) -> bool:
        """Whether ``owner`` uploaded this cloud (and has not deleted it since)."""

    def release(self, cloud_id: str, owner: str) -> int:
        """Remove ``owner``'s claim; the number of owners left."""


class MemoryOwnership:
    def __init__(self) -> None:
        self._owners: dict[str, set[str]] = {}
        self._lock = threading.Lock()

    def claim(self, cloud_id: str, owner: str) -> None:
        with self._lock:
            self._owners.setdefault(cloud_id, set()).add(owner)

    def owns(self, cloud_id: str, owner: str) -> bool:
        with self._lock:
            return owner in self._owners.get(cloud_id, ())

    def release(self, cloud_id: str, owner: str) -> int:
        with self._lock:
            owners = self._owners.get(cloud_id, set())
            owners.discard(owner)
            if not owners:
                self._owners.pop(cloud_id, None)
            return len(owners)


class RedisOwnership:
    """Owner sets under ``surfr:owners:<model version>/<precision>:<id>``, expiring with the
    encoding's TTL.

    As the encoding cache does, after a Redis failure it leaves Redis alone for ``retry_s``
    seconds (a frozen Redis costs one timeout, not one per request) and answers from this
    replica's memory: an owner it recorded here is known; anything else is unknown for now
    (CacheUnavailable: 503, never a 404 that says "upload again"). Claims made meanwhile are
    written to Redis when it answers again.
    """

    def __init__(self, client: redis.Redis, graphs_id: str, ttl_s: int, retry_s: float = 5.0):
        self.client, self.graphs_id, self.ttl_s, self.retry_s = client, graphs_id, ttl_s, retry_s
        self.fallback = MemoryOwnership()
        self._retry_at = 0.0
        self._pending: set[tuple[str, str]] = set()
        self._lock = threading.Lock()

    def _key(self, cloud_id: str) -> str:
        return f"surfr:owners:{self.graphs_id}:{cloud_id}"

    def _available(self) -> bool:
        return time.monotonic() >= self._retry_at

    def _failed(self, action: str, error: redis.RedisError) -> None:
        self._retry_at = time.monotonic() + self.retry_s
        log.error("Redis %s of cloud owners failed (%s); using this replica's memory for the "
                  "next %.0f s", action, type(error).__name__, self.retry_s)

    def _write_back(self) -> None:
        with self._lock:
            pending, self._pending = self._pending, set()
        try:
            for cloud_id, owner in pending:
                self.client.pipeline().sadd(self._key(cloud_id), owner).expire(
                    self._key(cloud_id), self.ttl_s).execute()
        except redis.RedisError:
            with self._lock:
                self._pending |= pending
            raise

    def claim(self, cloud_id: str, owner: str) -> None:
        self.fallback.claim(cloud_id, owner)
        if self._available():
            try:
                self._write_back()
                self.client.pipeline().sadd(self._key(cloud_id), owner).expire(
                    self._key(cloud_id), self.ttl_s).execute()
                return
            except redis.RedisError as error:
                self._failed("claim", error)
        with self._lock:
            self._pending.add((cloud_id, owner))

    def owns(self, cloud_id: str, owner: str) -> bool:
        if self._available():
            try:
                self._write_back()
                owns, _ = self.client.pipeline().sismember(self._key(cloud_id), owner).expire(
                    self._key(cloud_id), self.ttl_s).execute()
                return bool(owns)
            except redis.RedisError as error:
                self._failed("lookup", error)
        if self.fallback.owns(cloud_id, owner):
            return True
        raise CacheUnavailable(cloud_id)

    def release(self, cloud_id: str, owner: str) -> int:
        if not self._available():
            raise CacheUnavailable(cloud_id)
        try:
            _, left = self.client.pipeline().srem(self._key(cloud_id), owner).scard(
                self._key(cloud_id)).execute()
        except redis.RedisError as error:
            self._failed("release", error)
            raise CacheUnavailable(cloud_id) from None
        self.fallback.release(cloud_id, owner)
        return int(left)


def build_ownership(redis_url: str | None, graphs_id: str, ttl_s: int,
                    timeout_s: float, retry_s: float = 5.0) -> Ownership:
    """Owners in Redis when the encodings are (every replica agrees), else in memory."""
    if redis_url is None:
        return MemoryOwnership()
    client = redis.Redis.from_url(redis_url, socket_timeout=timeout_s,
                                  socket_connect_timeout=timeout_s, retry=Retry(NoBackoff(), 0))
    return RedisOwnership(client, graphs_id, ttl_s, retry_s)
