"""Where encodings live between the upload of a cloud and its meshes: in memory or in Redis.

An :class:`~service.engine.Encoding` is all a re-mesh needs, so caching it makes every mesh after
the first skip the encoder. Ids are content hashes of the parsed points, so an entry never goes
stale; it only leaves the cache (LRU eviction, Redis TTL, DELETE), and the API then answers 404
with a message to upload the cloud again. While Redis cannot be reached, an id this replica does
not hold raises :class:`CacheUnavailable` (503 + Retry-After): its fate is unknown, not "gone".
"""
from __future__ import annotations

import logging
import threading
import time
import uuid
from typing import Protocol

import redis
from redis.backoff import NoBackoff
from redis.retry import Retry

from surfr.cache_checks import check_cached_encoding, check_cached_values
from surfr.scene.tiles import TiledEncoding, TileValues, encoding_from_bytes
from surfr.errors import InputError
from surfr.memory_cache import LOCAL_CLAIM, CacheHealth, MemoryCache
from surfr.model.encoding import Encoding
from surfr.model.lattice import ValueLattice

__all__ = ["LOCAL_CLAIM", "CacheHealth", "CacheUnavailable", "EncodingCache", "MemoryCache",
           "RedisCache", "check_cached_encoding"]

log = logging.getLogger("surfr.cache")

MAX_REDIS_BLOB_BYTES = 256 * 2 ** 20
"""Encodings larger than this (a survey's millions of points) are not cached with Redis: it
takes strings of at most 512 MB, every process that read one would hold its bytes twice, and a
copy kept in one process alone would miss another replica's delete."""


class EncodingCache(Protocol):
    """Encodings by cloud id. Implementations are thread-safe: the API calls them from threads."""

    def get(self, cloud_id: str) -> Encoding | None:
        """The encoding, or None when the id is unknown, evicted or expired."""

    def put(self, cloud_id: str, encoding: Encoding) -> None:
        """Store an encoding; never raises for a backend failure (it logs and keeps serving)."""

    def put_values(self, cloud_id: str, encoding: Encoding, decoded: bool = True) -> None:
        """Store the decoded values that meshing added to ``encoding.values`` (counted in the
        byte budget, kept under the graphs id); ``decoded`` False: only levels built from
        values held already were added (``surfr.mesh.level_store.BuiltLevels``, in memory alone): count them.
        Never raises for a backend failure."""

    def contains(self, cloud_id: str) -> bool:
        """Whether ``get`` would find the id now, without transferring the encoding."""

    def delete(self, cloud_id: str) -> bool:
        """Remove an id; True when it was there."""

    def health(self) -> CacheHealth:
        """Probe the backend now."""

    def claim_encoding(self, cloud_id: str, ttl_s: float) -> str | None:
        """A token when this caller may encode the cloud now, None while another replica holds
        the claim (it expires after ``ttl_s`` seconds); give it back with ``release_claim``."""

    def encoding_claimed(self, cloud_id: str) -> bool:
        """Whether another replica's claim on encoding this cloud is still held."""

    def renew_claim(self, cloud_id: str, token: str, ttl_s: float) -> bool:
        """Extend a held claim to ``ttl_s`` from now (the encoder's heartbeat); False when it
        is no longer this caller's."""

    def release_claim(self, cloud_id: str, token: str) -> None:
        """End a claim taken by ``claim_encoding``."""


class CacheUnavailable(Exception):
    """The shared store cannot be reached and this replica's memory does not hold the id: the
    answer is unknown (a 503 to retry, never a 404 that would tell a client to upload again)."""

    def __init__(self, cloud_id: str):
        super().__init__(f"the shared cache is unreachable and this replica does not hold "
                         f"{cloud_id!r}")


class RedisCache:
    """Encodings in Redis, shared by every replica, with a sliding TTL.

    The value is ``Encoding.to_bytes()`` (compact, versioned, no pickle) under
    ``surfr:encoding:<model version>/<precision>:<id>``, so replicas running other graphs never read it.
    When Redis fails, the failure is logged, Redis is left alone for ``retry_s`` seconds, and
    the cache falls back to ``fallback`` (in-process): uploads still succeed and ids uploaded to
    this replica keep meshing; ``health()`` reports degraded until Redis answers again.

    Redis is the truth whenever it answers: entries read back are validated and a corrupt one is
    deleted (so a re-upload rewrites it); puts and deletes made during an outage are replayed
    into Redis on its first answer afterwards (write-back), and a memory copy that Redis no
    longer holds (deleted through another replica, expired) is dropped, not served.
    """

    _RELEASE_CLAIM = ("if redis.call('get', KEYS[1]) == ARGV[1] then "
                      "return redis.call('del', KEYS[1]) else return 0 end")

    def __init__(self, url: str, graphs_id: str, ttl_s: int, fallback: MemoryCache,
                 timeout_s: float = 1.0, retry_s: float = 5.0,
                 scales: tuple[int, ...] | None = None):
        self.graphs_id = graphs_id  # Engine.graphs_id: model version, precision, preparation
        self.ttl_s = ttl_s
        self.retry_s = retry_s
        self.fallback = fallback
        self.scales = scales
        self.failures = 0
        self._retry_at = 0.0
        self._pending: dict[str, str] = {}  # cloud id -> "put" | "delete" made during an outage
        self._pending_lock = threading.Lock()
        self._client = redis.Redis.from_url(
            url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s,
            retry=Retry(NoBackoff(), 0))

    def key(self, cloud_id: str) -> str:
        return f"surfr:encoding:{self.graphs_id}:{cloud_id}"

    def values_key(self, cloud_id: str) -> str:
        """Where the cloud's decoded values (``ValueLattice.to_bytes``) live, beside its
        encoding, under the same graphs id and TTL."""
        return f"surfr:values:{self.graphs_id}:{cloud_id}"

    def _attach_values(self, cloud_id: str, encoding: Encoding | None,
                       data: bytes | None) -> Encoding | None:
        """``encoding`` with the value lattice read from Redis (none, or unreadable or corrupt:
        empty, and the bad entry deleted so that meshing decodes and stores it afresh)."""
        if encoding is not None and data is not None:
            try:
                if isinstance(encoding, TiledEncoding):
                    values = TileValues.from_bytes(data)
                    for tile_values in values.values():
                        check_cached_values(tile_values, None)
                else:
                    values = ValueLattice.from_bytes(data)
                    check_cached_values(values, len(getattr(encoding, "points", ())) or None)
                encoding.values = values
            except InputError as error:
                log.error("corrupt decoded values of %s in Redis deleted: %s", cloud_id, error)
                try:
                    self._client.delete(self.values_key(cloud_id))
                except redis.RedisError as failure:
                    self._failed("delete values", failure)
        return encoding

    def _available(self) -> bool:
        return time.monotonic() >= self._retry_at

    def _failed(self, action: str, error: Exception) -> None:
        self.failures += 1
        self._retry_at = time.monotonic() + self.retry_s
        log.error("Redis %s failed (%s: %s); serving from memory for the next %.0f s",
                  action, type(error).__name__, error, self.retry_s)

    def claim_key(self, cloud_id: str) -> str:
        return f"surfr:encoding-claim:{self.graphs_id}:{cloud_id}"

    def _pend(self, cloud_id: str, action: str) -> None:
        with self._pending_lock:
            self._pending[cloud_id] = action

    def _write_back(self) -> None:
        """Replay into Redis the puts and deletes made while it was unreachable (raises
        RedisError, leaving what is not done pending)."""
        with self._pending_lock:
            pending = dict(self._pending)
        for cloud_id, action in pending.items():
            encoding = self.fallback.get(cloud_id) if action == "put" else None
            if encoding is not None:
                self._client.set(self.key(cloud_id), encoding.to_bytes(), ex=self.ttl_s)
            elif action == "delete":
                self._client.delete(self.key(cloud_id))
            with self._pending_lock:
                if self._pending.get(cloud_id) == action:
                    del self._pending[cloud_id]
            if encoding is not None:
                self.fallback.delete(cloud_id)  # Redis holds it now
            log.info("wrote back to Redis the %s of %s made while it was unreachable", action,
                     cloud_id)

    def _decode(self, cloud_id: str, data: bytes) -> Encoding | None:
        """The encoding in ``data``; None (and the entry deleted) when it is corrupt."""
        try:
            encoding = encoding_from_bytes(data)
            if not isinstance(encoding, TiledEncoding):
                check_cached_encoding(encoding, self.scales)
            return encoding
        except InputError as error:
            log.error("corrupt encoding %s in Redis deleted (upload the cloud again): %s",
                      cloud_id, error)
        try:
            self._client.delete(self.key(cloud_id))
        except redis.RedisError as error:
            self._failed("delete", error)
        return None

    def get(self, cloud_id: str) -> Encoding | None:
        if self._available():
            try:
                self._write_back()
                pipeline = self._client.pipeline(transaction=False)
                pipeline.getex(self.key(cloud_id), ex=self.ttl_s)
                pipeline.getex(self.values_key(cloud_id), ex=self.ttl_s)
                data, values = pipeline.execute()
            except redis.RedisError as error:
                self._failed("get", error)
            else:
                if data is None:  # Redis is the truth for every replica: no stale memory copy
                    self.fallback.delete(cloud_id)
                    return None
                return self._attach_values(cloud_id, self._decode(cloud_id, data), values)
        return self._from_memory(cloud_id)

    def _from_memory(self, cloud_id: str) -> Encoding:
        """This replica's copy while Redis is unreachable; CacheUnavailable without one."""
        encoding = self.fallback.get(cloud_id)
        if encoding is None:
            raise CacheUnavailable(cloud_id)
        return encoding

    def put(self, cloud_id: str, encoding: Encoding) -> None:
        if encoding.nbytes > MAX_REDIS_BLOB_BYTES:
            log.info("encoding %s is %d bytes, over the %d sent to Redis: not cached (a "
                     "survey's job and its helpers read the cloud from the spool)", cloud_id,
                     encoding.nbytes, MAX_REDIS_BLOB_BYTES)
            return
        if self._available():
            try:
                self._client.set(self.key(cloud_id), encoding.to_bytes(), ex=self.ttl_s)
                with self._pending_lock:
                    self._pending.pop(cloud_id, None)
                return
            except redis.RedisError as error:
                self._failed("set", error)
        self.fallback.put(cloud_id, encoding)
        self._pend(cloud_id, "put")

    def put_values(self, cloud_id: str, encoding: Encoding, decoded: bool = True) -> None:
        # Built levels are not sent: each request reads the encoding afresh from Redis
        if decoded and self._available():
            try:
                self._client.set(self.values_key(cloud_id), encoding.values.to_bytes(),
                                 ex=self.ttl_s)
                return
            except redis.RedisError as error:
                self._failed("set values", error)
        self.fallback.put_values(cloud_id, encoding, decoded)

    def contains(self, cloud_id: str) -> bool:
        if self._available():
            try:
                self._write_back()
                return bool(self._client.exists(self.key(cloud_id)))
            except redis.RedisError as error:
                self._failed("exists", error)
        return self._from_memory(cloud_id) is not None

    def delete(self, cloud_id: str) -> bool:
        """Removed from Redis, or (while it is unreachable) from memory, the delete replayed
        later; CacheUnavailable when neither can say."""
        with self._pending_lock:
            self._pending.pop(cloud_id, None)
        if self._available():
            try:
                removed = bool(self._client.delete(self.key(cloud_id),
                                                   self.values_key(cloud_id)))
                return self.fallback.delete(cloud_id) or removed
            except redis.RedisError as error:
                self._failed("delete", error)
        if not self.fallback.delete(cloud_id):
            raise CacheUnavailable(cloud_id)
        self._pend(cloud_id, "delete")
        return True

    def claim_encoding(self, cloud_id: str, ttl_s: float) -> str | None:
        if not self._available():
            return LOCAL_CLAIM
        token = uuid.uuid4().hex
        try:
            taken = self._client.set(self.claim_key(cloud_id), token, nx=True,
                                     px=max(1, int(ttl_s * 1000)))
        except redis.RedisError as error:
            self._failed("claim", error)
            return LOCAL_CLAIM
        return token if taken else None

    def encoding_claimed(self, cloud_id: str) -> bool:
        if not self._available():
            return False
        try:
            return bool(self._client.exists(self.claim_key(cloud_id)))
        except redis.RedisError as error:
            self._failed("claim check", error)
            return False

    _RENEW_CLAIM = ("if redis.call('get', KEYS[1]) == ARGV[1] then "
                    "return redis.call('pexpire', KEYS[1], ARGV[2]) else return 0 end")

    def renew_claim(self, cloud_id: str, token: str, ttl_s: float) -> bool:
        if token == LOCAL_CLAIM:
            return True
        try:
            return bool(self._client.eval(self._RENEW_CLAIM, 1, self.claim_key(cloud_id), token,
                                          max(1, int(ttl_s * 1000))))
        except redis.RedisError as error:
            self._failed("claim renewal", error)
            return False

    def release_claim(self, cloud_id: str, token: str) -> None:
        if token == LOCAL_CLAIM:
            return
        try:
            self._client.eval(self._RELEASE_CLAIM, 1, self.claim_key(cloud_id), token)
        except redis.RedisError as error:
            self._failed("claim release", error)

    def health(self) -> CacheHealth:
        try:
            self._client.ping()
        except redis.RedisError as error:
            self._failed("ping", error)
            return CacheHealth("redis", False, "Redis unreachable; serving from this "
                                               "replica's memory")
        self._retry_at = 0.0
        try:
            self._write_back()
        except redis.RedisError as error:
            self._failed("write-back", error)
        return CacheHealth("redis", True, "Redis reachable")

    def close(self) -> None:
        self._client.close()
