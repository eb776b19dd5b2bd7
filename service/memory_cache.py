"""The in-process encoding cache: an LRU bounded by bytes (and what the Redis cache falls back to).
"""
from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass

from surfr.model.encoding import Encoding

log = logging.getLogger("surfr.cache")


@dataclass(frozen=True)
class CacheHealth:
    """What /readyz reports about the cache: ``ok`` False means degraded (still answering)."""

    backend: str
    ok: bool
    detail: str


LOCAL_CLAIM = "local"
"""The claim token when no other replica can be encoding (in-process cache, Redis down)."""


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
        return CacheHealth("memory", True, "in-process cache")

    def claim_encoding(self, cloud_id: str, ttl_s: float) -> str | None:
        return LOCAL_CLAIM  # one process: SingleFlight already lets one request encode

    def encoding_claimed(self, cloud_id: str) -> bool:
        return False

    def renew_claim(self, cloud_id: str, token: str, ttl_s: float) -> bool:
        return True

    def release_claim(self, cloud_id: str, token: str) -> None:
        pass
