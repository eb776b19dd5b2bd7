"""Which API keys own a cloud, when API keys are on (SURFR_API_KEYS).

Ids are content hashes, so anyone holding a public scan can compute its id; with keys on, a
cloud is visible (info, mesh, sdf) only to the keys that uploaded it, and DELETE by one of them
removes only its claim: the encoding goes when its last owner deletes it. Owners are recorded as
a hash of the key (never the key itself): in this process, or in Redis next to the encodings so
that every replica agrees (falling back to memory while Redis is unreachable).
"""
from __future__ import annotations

import hashlib
import logging
import threading
from typing import Protocol

import redis

log = logging.getLogger("surfr.ownership")


def owner_of(api_key: str) -> str:
    """The id stored for an API key: a hash, so Redis never holds a usable key."""
    return hashlib.sha256(f"surfr-api-key:{api_key}".encode()).hexdigest()[:32]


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
    encoding's TTL."""

    def __init__(self, client: redis.Redis, graphs_id: str, ttl_s: int):
        self.client, self.graphs_id, self.ttl_s = client, graphs_id, ttl_s
        self.fallback = MemoryOwnership()

    def _key(self, cloud_id: str) -> str:
        return f"surfr:owners:{self.graphs_id}:{cloud_id}"

    def _failed(self, action: str, error: redis.RedisError) -> None:
        log.error("Redis %s of cloud owners failed (%s); using this replica's memory", action,
                  type(error).__name__)

    def claim(self, cloud_id: str, owner: str) -> None:
        self.fallback.claim(cloud_id, owner)
        try:
            self.client.pipeline().sadd(self._key(cloud_id), owner).expire(
                self._key(cloud_id), self.ttl_s).execute()
        except redis.RedisError as error:
            self._failed("claim", error)

    def owns(self, cloud_id: str, owner: str) -> bool:
        try:
            owns, _ = self.client.pipeline().sismember(self._key(cloud_id), owner).expire(
                self._key(cloud_id), self.ttl_s).execute()
            return bool(owns)
        except redis.RedisError as error:
            self._failed("lookup", error)
            return self.fallback.owns(cloud_id, owner)

    def release(self, cloud_id: str, owner: str) -> int:
        left = self.fallback.release(cloud_id, owner)
        try:
            _, left = self.client.pipeline().srem(self._key(cloud_id), owner).scard(
                self._key(cloud_id)).execute()
        except redis.RedisError as error:
            self._failed("release", error)
        return int(left)


def build_ownership(redis_url: str | None, graphs_id: str, ttl_s: int,
                    timeout_s: float) -> Ownership:
    """Owners in Redis when the encodings are (every replica agrees), else in memory."""
    if redis_url is None:
        return MemoryOwnership()
    client = redis.Redis.from_url(redis_url, socket_timeout=timeout_s,
                                  socket_connect_timeout=timeout_s)
    return RedisOwnership(client, graphs_id, ttl_s)
