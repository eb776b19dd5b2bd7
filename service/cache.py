"""Where encodings live between the upload of a cloud and its meshes: in memory or in Redis.

An :class:`~service.engine.Encoding` is all a re-mesh needs, so caching it makes every mesh after
the first skip the encoder. Ids are content hashes of the parsed points, so an entry never goes
stale; it only leaves the cache (LRU eviction, Redis TTL, DELETE), and the API then answers 404
with a message to upload the cloud again.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Protocol

import redis
from redis.backoff import NoBackoff
from redis.retry import Retry

from service.engine import Encoding
from service.errors import InputError

log = logging.getLogger("surfr.cache")


@dataclass(frozen=True)
class CacheHealth:
    """What /readyz reports about the cache: ``ok`` False means degraded (still answering)."""

    backend: str
    ok: bool
    detail: str


class EncodingCache(Protocol):
    """Encodings by cloud id. Implementations are thread-safe: the API calls them from threads."""

    def get(self, cloud_id: str) -> Encoding | None:
        """The encoding, or None when the id is unknown, evicted or expired."""

    def put(self, cloud_id: str, encoding: Encoding) -> None:
        """Store an encoding; never raises for a backend failure (it logs and keeps serving)."""

    def contains(self, cloud_id: str) -> bool:
        """Whether ``get`` would find the id now, without transferring the encoding."""

    def delete(self, cloud_id: str) -> bool:
        """Remove an id; True when it was there."""

    def health(self) -> CacheHealth:
        """Probe the backend now."""


class MemoryCache:
    """In-process LRU bounded by the encodings' total size in bytes (``Encoding.nbytes``)."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self._entries: OrderedDict[str, Encoding] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    @property
    def nbytes(self) -> int:
        """Bytes held now."""
        return self._bytes

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, cloud_id: str) -> Encoding | None:
        with self._lock:
            encoding = self._entries.get(cloud_id)
            if encoding is not None:
                self._entries.move_to_end(cloud_id)
            return encoding

    def put(self, cloud_id: str, encoding: Encoding) -> None:
        size = encoding.nbytes
        if size > self.max_bytes:
            log.warning("encoding %s (%d bytes) exceeds the whole cache budget (%d bytes); "
                        "not cached", cloud_id, size, self.max_bytes)
            return
        with self._lock:
            previous = self._entries.pop(cloud_id, None)
            if previous is not None:
                self._bytes -= previous.nbytes
            while self._entries and self._bytes + size > self.max_bytes:
                evicted_id, evicted = self._entries.popitem(last=False)
                self._bytes -= evicted.nbytes
                log.info("evicted encoding %s (%d bytes)", evicted_id, evicted.nbytes)
            self._entries[cloud_id] = encoding
            self._bytes += size

    def contains(self, cloud_id: str) -> bool:
        with self._lock:
            return cloud_id in self._entries

    def delete(self, cloud_id: str) -> bool:
        with self._lock:
            encoding = self._entries.pop(cloud_id, None)
            if encoding is None:
                return False
            self._bytes -= encoding.nbytes
            return True

    def health(self) -> CacheHealth:
        return CacheHealth("memory", True, f"{len(self._entries)} encodings, {self._bytes} bytes")


class RedisCache:
    """Encodings in Redis, shared by every replica, with a sliding TTL.

    The value is ``Encoding.to_bytes()`` (compact, versioned, no pickle) under
    ``surfr:encoding:<model version>:<id>``, so replicas running another model never read it.
    When Redis fails, the failure is logged, Redis is left alone for ``retry_s`` seconds, and
    the cache falls back to ``fallback`` (in-process): uploads still succeed and ids uploaded to
    this replica keep meshing; ``health()`` reports degraded until Redis answers again.
    """

    def __init__(self, url: str, model_version: str, ttl_s: int, fallback: MemoryCache,
                 timeout_s: float = 1.0, retry_s: float = 5.0):
        self.model_version = model_version
        self.ttl_s = ttl_s
        self.retry_s = retry_s
        self.fallback = fallback
        self.failures = 0
        self._retry_at = 0.0
        self._client = redis.Redis.from_url(
            url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s,
            retry=Retry(NoBackoff(), 0))

    def key(self, cloud_id: str) -> str:
        return f"surfr:encoding:{self.model_version}:{cloud_id}"

    def _available(self) -> bool:
        return time.monotonic() >= self._retry_at

    def _failed(self, action: str, error: Exception) -> None:
        self.failures += 1
        self._retry_at = time.monotonic() + self.retry_s
        log.error("Redis %s failed (%s: %s); serving from memory for the next %.0f s",
                  action, type(error).__name__, error, self.retry_s)

    def get(self, cloud_id: str) -> Encoding | None:
        if self._available():
            try:
                data = self._client.getex(self.key(cloud_id), ex=self.ttl_s)
            except redis.RedisError as error:
                self._failed("get", error)
            else:
                if data is not None:
                    try:
                        return Encoding.from_bytes(data)
                    except InputError as error:
                        log.error("unreadable encoding %s in Redis, treated as missing: %s",
                                  cloud_id, error)
        return self.fallback.get(cloud_id)

    def put(self, cloud_id: str, encoding: Encoding) -> None:
        if self._available():
            try:
                self._client.set(self.key(cloud_id), encoding.to_bytes(), ex=self.ttl_s)
                return
            except redis.RedisError as error:
                self._failed("set", error)
        self.fallback.put(cloud_id, encoding)

    def contains(self, cloud_id: str) -> bool:
        if self._available():
            try:
                if self._client.exists(self.key(cloud_id)):
                    return True
            except redis.RedisError as error:
                self._failed("exists", error)
        return self.fallback.contains(cloud_id)

    def delete(self, cloud_id: str) -> bool:
        removed = False
        if self._available():
            try:
                removed = bool(self._client.delete(self.key(cloud_id)))
            except redis.RedisError as error:
                self._failed("delete", error)
        return self.fallback.delete(cloud_id) or removed

    def health(self) -> CacheHealth:
        try:
            self._client.ping()
        except redis.RedisError as error:
            self._failed("ping", error)
            return CacheHealth("redis", False, f"Redis unreachable ({type(error).__name__}); "
                                               "serving from this replica's memory")
        self._retry_at = 0.0
        return CacheHealth("redis", True, "Redis reachable")

    def close(self) -> None:
        self._client.close()
