"""Redis faults: wrong entries repair themselves, outage writes reach Redis when it
returns, a DELETE reaches every replica's memory, and replicas sharing Redis encode a cloud
once. Two in-process apps on one throwaway redis-server stand in for two replicas.
"""
from __future__ import annotations

import io
import json
import threading

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api_support import RedisServer, npy_bytes, sphere_cloud
from surfr.api.app import create_app
from surfr.api.settings import Settings
from surfr.model.engine import Encoding, graphs_id
from surfr.options import DEFAULT_PREPARE

pytestmark = pytest.mark.skipif(RedisServer.binary is None,
                                reason="redis-server is not installed (.ci/run installs it)")

OCTET = {"content-type": "application/octet-stream"}


@pytest.fixture(scope="module")
def redis_server():
    server = RedisServer().start()
    yield server
    server.close()


def replica(url: str, **settings) -> TestClient:
    return TestClient(create_app(Settings(threads=1, redis_url=url, redis_retry_s=0,
                                          redis_timeout_s=0.5, **settings)),
                      raise_server_exceptions=False)


@pytest.fixture(scope="module")
def replicas(redis_server):
    with replica(redis_server.url) as first, replica(redis_server.url) as second:
        yield first, second


def upload(client: TestClient, cloud: np.ndarray, **headers) -> dict:
    response = client.post("/v1/clouds", params={"format": "npy"}, content=npy_bytes(cloud),
                           headers={**OCTET, **headers})
    assert response.status_code == 201, response.text
    return response.json()


def redis_key(body: dict) -> str:
    return f"surfr:encoding:{graphs_id(body['model_version'], body['precision'], DEFAULT_PREPARE)}:{body['id']}"


def tampered(data: bytes, damage: str) -> bytes:
    """A parseable encoding archive with NaN points, or scale 16's cells no longer 16³."""
    with np.load(io.BytesIO(data), allow_pickle=False) as archive:
        arrays = {name: archive[name] for name in archive.files}
    header = json.loads(arrays["header"].tobytes())
    if damage == "nan points":
        arrays["points"] = np.full_like(arrays["points"], np.nan)
    elif "cells" in header:  # layout 2: the cell count is in the header
        header["cells"][-1] = 20 ** 3
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    else:  # layout 3: each cell's row index
        arrays["cell_rows_2"] = np.zeros(20 ** 3, dtype=np.int64)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def test_garbage_entry_is_deleted_and_a_reupload_rewrites_it(replicas, redis_server):
    first, _ = replicas
    cloud = sphere_cloud(220, seed=101)
    body = upload(first, cloud)
    client = redis_server.client()
    client.set(redis_key(body), b"garbage", ex=600)
    assert first.get(f"/v1/clouds/{body['id']}").status_code == 404
    assert not client.exists(redis_key(body))  # deleted, so no TTL refresh keeps it
    again = upload(first, cloud)
    assert again["cached"] is False  # encoded again, not "cached" over garbage
    assert Encoding.from_bytes(client.get(redis_key(body))).points.shape == (220, 3)
    client.close()


@pytest.mark.parametrize("damage", ["nan points", "cell header"])
def test_parseable_but_corrupt_entry_is_404_and_repaired(replicas, redis_server, damage):
    first, second = replicas
    cloud = sphere_cloud(230, seed=102 if damage == "nan points" else 103)
    body = upload(first, cloud)
    client = redis_server.client()
    client.set(redis_key(body), tampered(client.get(redis_key(body)), damage), ex=600)
    mesh = second.get(f"/v1/clouds/{body['id']}/mesh", params={"resolution": 32})
    assert mesh.status_code == 404, mesh.text
    assert not client.exists(redis_key(body))
    assert upload(second, cloud)["cached"] is False
    assert first.get(f"/v1/clouds/{body['id']}/mesh",
                     params={"resolution": 32}).status_code == 200
    client.close()


def test_delete_on_one_replica_drops_the_others_memory_copy(replicas):
    first, second = replicas
    body = upload(first, sphere_cloud(240, seed=104))
    # The second replica holds its own copy (as it would of an upload made during an outage).
    second.app.state.cache.fallback.put(body["id"], second.app.state.cache.get(body["id"]))
    assert first.delete(f"/v1/clouds/{body['id']}").status_code == 204
    assert second.get(f"/v1/clouds/{body['id']}").status_code == 404
    assert not second.app.state.cache.fallback.contains(body["id"])


def test_upload_while_redis_is_down_is_written_when_it_returns():
    server = RedisServer().start()
    try:
        with replica(server.url) as service:
            server.stop()
            body = upload(service, sphere_cloud(250, seed=105))
            assert service.get("/readyz").json()["status"] == "degraded"
            server.start()
            assert service.get("/readyz").json()["status"] == "ready"  # and writes back
            client = server.client()
            stored = client.get(redis_key(body))
            assert stored is not None and Encoding.from_bytes(stored).points.shape == (250, 3)
            assert not service.app.state.cache.fallback.contains(body["id"])
            client.close()
    finally:
        server.close()


def test_identical_uploads_to_two_replicas_encode_once(redis_server, monkeypatch):
    import surfr.api.uploads as uploads

    parsed, encodes, gate = [], [], threading.Event()
    real_parse = uploads.parse_cloud

    def counting_parse(*args):
        parsed.append(1)
        return real_parse(*args)

    monkeypatch.setattr(uploads, "parse_cloud", counting_parse)
    with replica(redis_server.url) as first, replica(redis_server.url) as second:
        for service in (first, second):
            engine = service.app.state.engine

            def gated_encode(points, real_encode=engine.encode):
                encodes.append(len(points))
                assert gate.wait(timeout=60)
                return real_encode(points)

            engine.encode = gated_encode
        data = npy_bytes(sphere_cloud(260, seed=106))
        results: list = []
        workers = [threading.Thread(target=lambda service=service: results.append(service.post(
            "/v1/clouds", params={"format": "npy"}, content=data, headers=OCTET)))
            for service in (first, second) for _ in range(3)]
        for worker in workers:
            worker.start()
        while len(parsed) < 6:
            threading.Event().wait(0.05)
        threading.Event().wait(0.5)  # every request has reached the cache or the claim
        gate.set()
        for worker in workers:
            worker.join(timeout=120)
    assert [r.status_code for r in results] == [201] * 6, [r.text for r in results]
    assert len(encodes) == 1
    assert sum(r.json()["cached"] is False for r in results) == 1


def test_with_keys_a_cloud_belongs_to_its_uploader_on_every_replica(redis_server):
    keys = {"api_keys": "key-a,key-b", "owner_secret": "one secret for every replica"}
    with replica(redis_server.url, **keys) as first, replica(redis_server.url, **keys) as second:
        body = upload(first, sphere_cloud(270, seed=107), **{"X-API-Key": "key-a"})
        path = f"/v1/clouds/{body['id']}"
        assert second.get(path, headers={"X-API-Key": "key-a"}).status_code == 200
        assert second.get(path, headers={"X-API-Key": "key-b"}).status_code == 404
        assert second.delete(path, headers={"X-API-Key": "key-b"}).status_code == 404
        assert first.get(path, headers={"Authorization": "Bearer key-a"}).status_code == 200
