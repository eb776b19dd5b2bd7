"""Redis faults against a real redis-server: a frozen Redis (SIGSTOP) never reads as "unknown
cloud", poisoned entries are deleted and rebuilt, and the claim of a replica killed mid-encode
(kill -9 of a real uvicorn process) lapses within its lease.
"""
from __future__ import annotations

import io
import logging
import os
import signal
import threading
import time

import httpx
import numpy as np
import pytest
import redis
from fastapi.testclient import TestClient

from api_support import RedisServer, ServiceProcess, npy_bytes, sphere_cloud, wait_until
from surfr.api.app import create_app
from surfr.api.settings import Settings
from surfr.model.lattice import ValueLattice

pytestmark = pytest.mark.skipif(RedisServer.binary is None,
                                reason="redis-server is not installed (.ci/run installs it)")

OCTET = {"content-type": "application/octet-stream"}


@pytest.fixture()
def redis_server():
    server = RedisServer().start()
    yield server
    os.kill(server._process.pid, signal.SIGCONT)  # in case a test left it frozen
    server.close()


def replica(url: str, **settings) -> TestClient:
    return TestClient(create_app(Settings(**{"threads": 1, "redis_url": url,
                                             "redis_timeout_s": 0.3, "redis_retry_s": 2.0,
                                             "warm_up": False, **settings})),
                      raise_server_exceptions=False)


def upload(client, cloud: np.ndarray, **headers) -> dict:
    response = client.post("/v1/clouds", params={"format": "npy"}, content=npy_bytes(cloud),
                           headers={**OCTET, **headers})
    assert response.status_code == 201, response.text
    return response.json()


def only_key(client: redis.Redis, pattern: str) -> bytes:
    keys = client.keys(pattern)
    assert len(keys) == 1, keys
    return keys[0]


# ---------------------------------------------------------- a frozen Redis is not "unknown cloud"

def test_a_frozen_redis_answers_503_never_404_and_owners_back_off(redis_server, caplog):
    key = {"X-API-Key": "key-a"}
    with replica(redis_server.url, api_keys="key-a") as service:
        stored = upload(service, sphere_cloud(250, seed=201), **key)["id"]
        os.kill(redis_server._process.pid, signal.SIGSTOP)
        try:
            caplog.set_level(logging.ERROR, logger="surfr.ownership")
            answers = [service.get(f"/v1/clouds/{stored}/mesh", params={"resolution": 32},
                                   headers=key) for _ in range(5)]
            answers.append(service.get(f"/v1/clouds/{stored}", headers=key))
            assert [a.status_code for a in answers] == [503] * 6, [a.text for a in answers]
            assert all(a.headers.get("retry-after") for a in answers)
            assert all(a.json()["error"] == "cache_unavailable" for a in answers)
            # Owners back off like the cache: one Redis timeout for the lot, not one each.
            failures = [r for r in caplog.records if "of cloud owners failed" in r.message]
            assert len(failures) == 1, [r.message for r in failures]
            # This replica's own uploads keep meshing from its memory meanwhile.
            during = upload(service, sphere_cloud(260, seed=202), **key)["id"]
            mesh = service.get(f"/v1/clouds/{during}/mesh", params={"resolution": 32},
                               headers=key)
            assert mesh.status_code == 200, mesh.text
        finally:
            os.kill(redis_server._process.pid, signal.SIGCONT)
        time.sleep(2.1)  # the retry window
        assert service.get(f"/v1/clouds/{stored}", headers=key).status_code == 200
        assert service.get(f"/v1/clouds/{during}", headers=key).status_code == 200
        assert redis_server.client().keys(f"surfr:encoding:*:{during}")  # written back


# ------------------------------------------------------------- poisoned entries are rebuilt

def test_nan_values_in_redis_are_deleted_and_decoded_again(redis_server):
    client = redis_server.client()
    with replica(redis_server.url) as service:
        cloud = sphere_cloud(300, seed=203)
        cloud_id = upload(service, cloud)["id"]
        assert service.get(f"/v1/clouds/{cloud_id}/mesh",
                           params={"resolution": 32}).status_code == 200
        values_key = only_key(client, f"surfr:values:*:{cloud_id}")
        lattice = ValueLattice.from_bytes(client.get(values_key))
        for table in lattice._tables.values():
            table.values[:] = np.nan
        client.set(values_key, lattice.to_bytes(), ex=600)

        mesh = service.get(f"/v1/clouds/{cloud_id}/mesh", params={"resolution": 32})
        assert mesh.status_code == 200, mesh.text
        assert int(mesh.headers["x-decoder-queries"]) > 0  # decoded afresh
        sdf = service.post(f"/v1/clouds/{cloud_id}/sdf", json={"points": [cloud[0].tolist()]})
        assert sdf.status_code == 200 and np.isfinite(sdf.json()["sdf"]).all(), sdf.text
        rebuilt = ValueLattice.from_bytes(client.get(values_key))
        assert len(rebuilt) and all(np.isfinite(t.values).all()
                                    for t in rebuilt._tables.values())


def test_a_reupload_repairs_poisoned_values(redis_server):
    client = redis_server.client()
    with replica(redis_server.url) as service:
        cloud = sphere_cloud(300, seed=204)
        cloud_id = upload(service, cloud)["id"]
        service.get(f"/v1/clouds/{cloud_id}/mesh", params={"resolution": 32})
        values_key = only_key(client, f"surfr:values:*:{cloud_id}")
        lattice = ValueLattice.from_bytes(client.get(values_key))
        for table in lattice._tables.values():
            table.values[:] = np.inf
        client.set(values_key, lattice.to_bytes(), ex=600)
        assert upload(service, cloud)["cached"] is True
        assert client.get(values_key) is None  # the re-upload dropped the bad values
        assert service.get(f"/v1/clouds/{cloud_id}/mesh",
                           params={"resolution": 32}).status_code == 200


def test_an_encoding_of_all_zero_points_is_deleted_not_a_500(redis_server):
    client = redis_server.client()
    with replica(redis_server.url) as service:
        cloud = sphere_cloud(300, seed=205)
        cloud_id = upload(service, cloud)["id"]
        key = only_key(client, f"surfr:encoding:*:{cloud_id}")
        with np.load(io.BytesIO(client.get(key)), allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
        arrays["points"] = np.zeros_like(arrays["points"])
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        client.set(key, buffer.getvalue(), ex=600)

        mesh = service.get(f"/v1/clouds/{cloud_id}/mesh", params={"resolution": 32})
        assert mesh.status_code == 404, mesh.text  # deleted: upload again
        assert client.get(key) is None
        assert upload(service, cloud)["cached"] is False  # rebuilt
        assert service.get(f"/v1/clouds/{cloud_id}/mesh",
                           params={"resolution": 32}).status_code == 200


# ----------------------------------------------- a replica killed mid-encode leaves a short claim

def test_the_claim_of_a_replica_killed_mid_encode_lapses_within_its_lease(redis_server,
                                                                          tmp_path):
    lease_s = 2.0
    client = redis_server.client()
    doomed = ServiceProcess({"SURFR_REDIS_URL": redis_server.url, "SURFR_THREADS": "1",
                             "SURFR_WARM_UP": "false", "SURFR_ENCODE_CLAIM_LEASE_S": str(lease_s)},
                            tmp_path / "doomed.log").wait_ready()
    cloud = sphere_cloud(60_000, seed=206)  # one cube (more points may be tiled)
    data = npy_bytes(cloud)

    def upload_to_doomed() -> None:
        try:
            httpx.post(f"{doomed.url}/v1/clouds", params={"format": "npy"}, content=data,
                       headers=OCTET, timeout=120)
        except httpx.HTTPError:
            pass  # it is killed under this request

    sender = threading.Thread(target=upload_to_doomed)
    sender.start()
    try:
        wait_until(lambda: bool(client.keys("surfr:encoding-claim:*")), 60, "the claim")
        doomed._process.kill()  # SIGKILL: no finally block runs, no claim is released
        doomed._process.wait()
        claim = client.keys("surfr:encoding-claim:*")
        assert claim, "the killed replica's claim should still be there"
        assert 0 < client.pttl(claim[0]) <= lease_s * 1000
    finally:
        doomed._log.close()
        sender.join()
    wait_until(lambda: not client.keys("surfr:encoding-claim:*"), lease_s + 3,
               "the dead replica's claim to lapse")
    with replica(redis_server.url, encode_claim_lease_s=lease_s, max_points=500_000) as other:
        began = time.monotonic()
        assert upload(other, cloud)["cached"] is False
        assert time.monotonic() - began < 60  # not the 120 s of a full-length claim
