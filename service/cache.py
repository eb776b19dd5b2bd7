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
import uuid
from collections import OrderedDict
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import redis
from redis.backoff import NoBackoff
from redis.retry import Retry

from surfr.model.encoding import Encoding
from surfr.model.lattice import ValueLattice
from surfr.errors import InputError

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

    def release_claim(self, cloud_id: str, token: str) -> None:
        """End a claim taken by ``claim_encoding``."""


LOCAL_CLAIM = "local"
"""The claim token when no other replica can be encoding (in-process cache, Redis down)."""


def check_cached_encoding(encoding: Encoding, scales: tuple[int, ...] | None) -> None:
    """InputError unless an encoding read back from a shared store is one the engine can use:
    every array finite, the points in the model cube, one s³-row cell array per model scale.
    (A parseable but tampered entry would otherwise fail deep inside a mesh with a 500.)"""
    arrays = [value for value in vars(encoding).values() if isinstance(value, np.ndarray)]
    arrays += [item for value in vars(encoding).values() if isinstance(value, list)
               for item in value if isinstance(item, np.ndarray)]
    arrays.append(np.asarray(encoding.normalisation.centre))
    if not all(np.isfinite(array).all() for array in arrays if array.dtype.kind == "f"):
        raise InputError("corrupt SurfR encoding: NaN or infinite values")
    if not np.isfinite(encoding.normalisation.scale) or not np.all(np.abs(encoding.points) <= 1):
        raise InputError("corrupt SurfR encoding: points outside the model cube")
    cells = getattr(encoding, "cell_rows", None) or getattr(encoding, "cell_features", None)
    if scales is not None and cells is not None and (
            len(cells) != len(scales) or any(len(c) != s ** 3 for c, s in zip(cells, scales))):
        raise InputError("corrupt SurfR encoding: cell arrays do not match the model's scales")


class MemoryCache:
    """In-process LRU bounded by the encodings' total size in bytes (``Encoding.nbytes``: the
    arrays and the decoded values beside them, which grow with each mesh: ``put_values``
    counts them again)."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self._entries: OrderedDict[str, Encoding] = OrderedDict()
        self._sizes: dict[str, int] = {}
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
            if self._entries.pop(cloud_id, None) is not None:
                self._bytes -= self._sizes.pop(cloud_id)
            while self._entries and self._bytes + size > self.max_bytes:
                evicted_id, _ = self._entries.popitem(last=False)
                evicted_size = self._sizes.pop(evicted_id)
                self._bytes -= evicted_size
                log.info("evicted encoding %s (%d bytes)", evicted_id, evicted_size)
            self._entries[cloud_id] = encoding
            self._sizes[cloud_id] = size
            self._bytes += size

    def put_values(self, cloud_id: str, encoding: Encoding, decoded: bool = True) -> None:
        """Count the grown value lattice of a held encoding (evicting others if it no longer
        fits); an encoding no longer held is not stored again."""
        if self.contains(cloud_id):
            self.put(cloud_id, encoding)

    def contains(self, cloud_id: str) -> bool:
        with self._lock:
            return cloud_id in self._entries

    def delete(self, cloud_id: str) -> bool:
        with self._lock:
            encoding = self._entries.pop(cloud_id, None)
            if encoding is None:
                return False
            self._bytes -= self._sizes.pop(cloud_id)
            return True

    def health(self) -> CacheHealth:
        return CacheHealth("memory", True, f"{len(self._entries)} encodings, {self._bytes} bytes")

    def claim_encoding(self, cloud_id: str, ttl_s: float) -> str | None:
        return LOCAL_CLAIM  # one process: SingleFlight already lets one request encode

    def encoding_claimed(self, cloud_id: str) -> bool:
        return False

    def release_claim(self, cloud_id: str, token: str) -> None:
        pass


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
        """``encoding`` with the value lattice read from Redis (none, or unreadable: empty)."""
        if encoding is not None and data is not None:
            try:
                encoding.values = ValueLattice.from_bytes(data)
            except InputError as error:
                log.error("unreadable decoded values of %s in Redis ignored: %s", cloud_id,
                          error)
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
            encoding = Encoding.from_bytes(data)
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
        return self.fallback.get(cloud_id)

    def put(self, cloud_id: str, encoding: Encoding) -> None:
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
        return self.fallback.contains(cloud_id)

    def delete(self, cloud_id: str) -> bool:
        removed = False
        with self._pending_lock:
            self._pending.pop(cloud_id, None)
        if self._available():
            try:
                removed = bool(self._client.delete(self.key(cloud_id),
                                                   self.values_key(cloud_id)))
            except redis.RedisError as error:
                self._failed("delete", error)
                self._pend(cloud_id, "delete")
        else:
            self._pend(cloud_id, "delete")
        return self.fallback.delete(cloud_id) or removed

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
            return CacheHealth("redis", False, f"Redis unreachable ({type(error).__name__}); "
                                               "serving from this replica's memory")
        self._retry_at = 0.0
        try:
            self._write_back()
        except redis.RedisError as error:
            self._failed("write-back", error)
        return CacheHealth("redis", True, "Redis reachable")

    def close(self) -> None:
        self._client.close()
