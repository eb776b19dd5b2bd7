"""The encoding caches: the in-process LRU's byte bound, and RedisCache's fallback when Redis is
unreachable (no server needed for that; tests/test_redis.py runs against a real one)."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from api_support import RedisServer, free_port
from surfr.cache import CacheUnavailable, MemoryCache, RedisCache
from surfr.model.encoding import Encoding
from surfr.core.features import Normalisation


def make_encoding(num_points: int, seed: int = 0) -> Encoding:
    """A real Encoding object with arbitrary contents (the cache never looks inside)."""
    rng = np.random.default_rng(seed)
    rows = [np.arange(s ** 3, dtype=np.int64) % 2 for s in (1, 4, 16)]
    return Encoding(
        points=rng.uniform(-0.9, 0.9, (num_points, 3)).astype(np.float32),
        normalisation=Normalisation(centre=np.zeros(3), scale=1.0),
        point_features=[rng.normal(size=(num_points, 64)).astype(np.float32) for _ in range(3)],
        cell_rows=rows,
        cell_features=[rng.normal(size=(2, 128)).astype(np.float32) for _ in range(3)],
        cell_projections=[rng.normal(size=(2, 594)).astype(np.float32) for _ in range(3)],
        model_version="test")


def test_lru_evicts_least_recently_used_within_byte_budget():
    a, b, c = (make_encoding(100, seed) for seed in range(3))
    cache = MemoryCache(max_bytes=a.nbytes + b.nbytes + c.nbytes // 2)
    cache.put("a", a)
    cache.put("b", b)
    assert cache.get("a") is a  # a is now more recent than b
    cache.put("c", c)  # does not fit beside both: b, the least recently used, goes
    assert cache.get("b") is None
    assert cache.get("a") is a and cache.get("c") is c
    assert cache.nbytes == a.nbytes + c.nbytes <= cache.max_bytes


def test_lru_replacing_and_deleting_keep_the_byte_count():
    a = make_encoding(50)
    cache = MemoryCache(max_bytes=10 * a.nbytes)
    cache.put("a", a)
    cache.put("a", a)
    assert cache.nbytes == a.nbytes and len(cache) == 1
    assert cache.contains("a")
    assert cache.delete("a") is True
    assert cache.delete("a") is False
    assert cache.nbytes == 0 and not cache.contains("a")


def test_lru_does_not_store_an_encoding_larger_than_its_budget():
    small, large = make_encoding(10), make_encoding(5000)
    cache = MemoryCache(max_bytes=large.nbytes - 1)
    cache.put("small", small)
    cache.put("large", large)
    assert cache.get("large") is None
    assert cache.get("small") is small  # nothing was evicted for it


def test_lru_byte_count_stays_exact_under_concurrent_puts():
    encodings = [make_encoding(20 + i, i) for i in range(8)]
    cache = MemoryCache(max_bytes=3 * encodings[-1].nbytes)

    def worker(offset: int) -> None:
        for round_ in range(40):
            index = (offset + round_) % len(encodings)
            cache.put(str(index), encodings[index])
            cache.get(str((index + 1) % len(encodings)))

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    held = [cache.get(str(i)) for i in range(len(encodings))]
    assert cache.nbytes == sum(e.nbytes for e in held if e is not None) <= cache.max_bytes


@pytest.fixture
def unreachable_redis_cache():
    # A port nothing listens on: every Redis call fails at once with a connection error.
    cache = RedisCache(f"redis://127.0.0.1:{free_port()}/0", graphs_id="test", ttl_s=60,
                       fallback=MemoryCache(2**30), timeout_s=0.5, retry_s=60)
    yield cache
    cache.close()


def test_redis_cache_falls_back_to_memory_when_redis_is_unreachable(unreachable_redis_cache):
    cache, encoding = unreachable_redis_cache, make_encoding(100)
    cache.put("a", encoding)  # logs the failure, does not raise
    assert cache.failures == 1
    assert cache.get("a") is encoding
    assert cache.contains("a")
    # Within retry_s the cache does not wait on Redis again: no new failure is counted.
    assert cache.failures == 1
    with pytest.raises(CacheUnavailable):  # unknown for now, not "gone"
        cache.get("missing")
    assert cache.delete("a") is True
    with pytest.raises(CacheUnavailable):
        cache.get("a")


def test_redis_cache_health_reports_degraded(unreachable_redis_cache):
    health = unreachable_redis_cache.health()
    assert (health.backend, health.ok) == ("redis", False)
    assert "unreachable" in health.detail


def test_memory_cache_health_is_ok():
    health = MemoryCache(100).health()
    assert (health.backend, health.ok) == ("memory", True)


def with_values(encoding: Encoding) -> Encoding:
    """``encoding`` with a few decoded values on its lattice, as a mesh leaves them."""
    encoding.values.add("test/fp32", 4096, np.array([5, 1, 9], np.int64),
                        np.array([0.5, -0.25, 0.125], np.float32))
    return encoding


def test_lru_counts_decoded_values_in_its_budget():
    encoding = make_encoding(50)
    cache = MemoryCache(max_bytes=10 * encoding.nbytes)
    cache.put("a", encoding)
    before = cache.nbytes
    with_values(encoding)
    cache.put_values("a", encoding)
    assert cache.nbytes == before + 3 * (8 + 4) == encoding.nbytes
    cache.delete("a")
    cache.put_values("a", encoding)  # no longer held: not stored again
    assert cache.nbytes == 0 and not cache.contains("a")


def test_lru_counts_levels_built_without_decoding():
    encoding = make_encoding(50)
    cache = MemoryCache(max_bytes=10 * encoding.nbytes)
    cache.put("a", encoding)
    before = cache.nbytes
    encoding.values.remember_level(("a level",), object(), 1000)
    cache.put_values("a", encoding, decoded=False)
    assert cache.nbytes == before + 1000 == encoding.nbytes


@pytest.mark.skipif(RedisServer.binary is None, reason="redis-server is not installed")
def test_redis_keeps_decoded_values_beside_the_encoding_under_the_graphs_id():
    server = RedisServer().start()
    try:
        url = f"redis://127.0.0.1:{server.port}/0"
        cache = RedisCache(url, graphs_id="v1/int8", ttl_s=60, fallback=MemoryCache(2**30))
        encoding = make_encoding(40)
        cache.put("a", encoding)
        assert len(cache.get("a").values) == 0
        cache.put_values("a", with_values(encoding))
        found, values = cache.get("a").values.lookup("test/fp32", 4096,
                                                     np.array([1, 9, 7], np.int64))
        assert found.tolist() == [True, True, False] and values[:2].tolist() == [-0.25, 0.125]
        stored = server.client().get(cache.values_key("a"))
        encoding.values.add("test/fp32", 4096, np.array([3], np.int64), np.array([1.0], np.float32))
        cache.put_values("a", encoding, decoded=False)  # levels alone: nothing sent
        assert server.client().get(cache.values_key("a")) == stored
        assert server.client().ttl(cache.values_key("a")) > 0
        other_model = RedisCache(url, graphs_id="v2/int8", ttl_s=60, fallback=MemoryCache(2**30))
        other_precision = RedisCache(url, graphs_id="v1/fp32", ttl_s=60,
                                     fallback=MemoryCache(2**30))
        assert other_model.get("a") is None and other_precision.get("a") is None
        other_precision.close()
        assert cache.delete("a") and not server.client().exists(cache.values_key("a"))
        cache.close()
        other_model.close()
    finally:
        server.close()
