"""The Redis cache against a real redis-server: two uvicorn replicas sharing it, the stored
encoding's key and TTL, expiry, and Redis stopped under a running service.

The server is started here on a free loopback port from the ``redis-server`` binary (.ci/run
installs the Debian package); these tests skip only when that binary is absent.
"""
from __future__ import annotations

import io
import time

import httpx
import pytest
import trimesh
from fastapi.testclient import TestClient

from api_support import RedisServer, ServiceProcess, npy_bytes, ply_bytes, sphere_cloud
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


@pytest.fixture(scope="module")
def replicas(redis_server, tmp_path_factory):
    """Two service processes on different ports, both caching in ``redis_server``."""
    logs = tmp_path_factory.mktemp("replicas")
    env = {"SURFR_REDIS_URL": redis_server.url, "SURFR_THREADS": "1",
           "SURFR_REDIS_TTL_S": "600"}
    services = [ServiceProcess(env, logs / f"replica-{i}.log") for i in range(2)]
    try:
        for service in services:
            service.wait_ready()
        yield services
    finally:
        for service in services:
            service.stop()


def upload(url: str, data: bytes, fmt: str) -> httpx.Response:
    return httpx.post(f"{url}/v1/clouds", params={"format": fmt}, content=data, headers=OCTET,
                      timeout=60)


def stage_count(url: str, stage: str) -> float:
    for line in httpx.get(f"{url}/metrics", timeout=10).text.splitlines():
        if line.startswith(f'surfr_stage_seconds_count{{stage="{stage}"}}'):
            return float(line.split()[-1])
    return 0.0


def test_upload_to_one_replica_mesh_from_the_other(replicas):
    first, second = replicas
    cloud = sphere_cloud(400, seed=21)
    created = upload(first.url, ply_bytes(cloud), "ply")
    assert created.status_code == 201, created.text
    cloud_id = created.json()["id"]
    assert created.json()["cached"] is False

    info = httpx.get(f"{second.url}/v1/clouds/{cloud_id}", timeout=10)
    assert info.status_code == 200 and info.json()["points"] == 400
    mesh = httpx.get(f"{second.url}/v1/clouds/{cloud_id}/mesh",
                     params={"resolution": 32, "format": "ply"}, timeout=120)
    assert mesh.status_code == 200, mesh.text
    faces = len(trimesh.load(io.BytesIO(mesh.content), file_type="ply", process=False).faces)
    assert faces == int(mesh.headers["x-mesh-faces"])

    again = upload(second.url, npy_bytes(cloud), "npy")
    assert again.status_code == 201
    assert again.json()["id"] == cloud_id and again.json()["cached"] is True
    assert stage_count(second.url, "encode") == 0  # the second replica never ran the encoder
    for service in replicas:
        ready = httpx.get(f"{service.url}/readyz", timeout=10).json()
        assert ready["status"] == "ready" and ready["cache"]["backend"] == "redis"


def test_redis_holds_the_encoding_under_a_versioned_key_with_ttl(replicas, redis_server):
    first, _ = replicas
    cloud = sphere_cloud(300, seed=22)
    body = upload(first.url, npy_bytes(cloud), "npy").json()
    client = redis_server.client()
    graphs = graphs_id(body["model_version"], body["precision"], DEFAULT_PREPARE)
    key = f"surfr:encoding:{graphs}:{body['id']}"
    assert 0 < client.ttl(key) <= 600
    encoding = Encoding.from_bytes(client.get(key))
    assert encoding.points.shape == (300, 3)
    assert encoding.model_version == body["model_version"]
    client.close()


def test_delete_on_one_replica_is_seen_by_the_other(replicas):
    first, second = replicas
    cloud_id = upload(first.url, npy_bytes(sphere_cloud(200, seed=23)), "npy").json()["id"]
    assert httpx.delete(f"{second.url}/v1/clouds/{cloud_id}", timeout=10).status_code == 204
    gone = httpx.get(f"{first.url}/v1/clouds/{cloud_id}/mesh", timeout=10)
    assert gone.status_code == 404 and "upload the cloud again" in gone.json()["message"]


def test_expired_id_is_404_upload_again(redis_server):
    settings = Settings(threads=1, redis_url=redis_server.url, redis_ttl_s=1)
    with TestClient(create_app(settings)) as client:
        cloud_id = client.post("/v1/clouds", params={"format": "npy"}, headers=OCTET,
                               content=npy_bytes(sphere_cloud(200, seed=24))).json()["id"]
        assert client.get(f"/v1/clouds/{cloud_id}").status_code == 200
        time.sleep(2.5)  # past the 1 s TTL (sliding: the GET above restarted it)
        response = client.get(f"/v1/clouds/{cloud_id}/mesh", params={"resolution": 32})
        assert response.status_code == 404
        assert "upload the cloud again" in response.json()["message"]


def test_redis_stopped_mid_test_service_keeps_answering(tmp_path):
    redis_server = RedisServer().start()
    service = ServiceProcess({"SURFR_REDIS_URL": redis_server.url, "SURFR_THREADS": "1",
                              "SURFR_REDIS_RETRY_S": "1", "SURFR_REDIS_TIMEOUT_S": "0.5"},
                             tmp_path / "service.log")
    try:
        service.wait_ready()
        before = upload(service.url, npy_bytes(sphere_cloud(200, seed=25)), "npy")
        assert before.status_code == 201

        redis_server.stop()
        assert httpx.get(f"{service.url}/healthz", timeout=10).status_code == 200
        ready = httpx.get(f"{service.url}/readyz", timeout=10)
        assert ready.status_code == 200
        assert ready.json()["status"] == "degraded" and ready.json()["cache"]["ok"] is False

        # Uploads still succeed (encoded, kept in this replica's memory) and mesh.
        during = upload(service.url, npy_bytes(sphere_cloud(250, seed=26)), "npy")
        assert during.status_code == 201, during.text
        assert during.json()["cached"] is False
        mesh = httpx.get(f"{service.url}/v1/clouds/{during.json()['id']}/mesh",
                         params={"resolution": 32}, timeout=120)
        assert mesh.status_code == 200, mesh.text
        # What only Redis held is unknown while it is down: 503 + Retry-After, never a 404
        # that tells the client to upload again; uploading again works meanwhile.
        lost = httpx.get(f"{service.url}/v1/clouds/{before.json()['id']}/mesh", timeout=10)
        assert lost.status_code == 503 and lost.json()["error"] == "cache_unavailable"
        assert lost.headers["retry-after"]
        assert upload(service.url, npy_bytes(sphere_cloud(200, seed=25)), "npy").status_code == 201

        redis_server.start()
        ready = httpx.get(f"{service.url}/readyz", timeout=10).json()
        assert ready["status"] == "ready"
    finally:
        service.stop()
        redis_server.close()
    assert "Redis" in service.log_path.read_text()  # the outage was logged
