"""A public deployment: optional API keys (401, Bearer or X-API-Key, open health checks, /metrics and /docs per setting), clouds owned by the keys that uploaded them,
CORS origins, and the per-key rate limit (429 + Retry-After)."""
from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from api_support import npy_bytes, sphere_cloud
from surfr.api.app import create_app
from surfr.api.ratelimit import TokenBuckets
from surfr.api.settings import Settings

OCTET = {"content-type": "application/octet-stream"}
KEY_A, KEY_B = {"X-API-Key": "alpha-key"}, {"Authorization": "Bearer beta-key"}


@pytest.fixture(scope="module")
def client():
    settings = Settings(threads=1, api_keys="alpha-key, beta-key",
                        cors_origins="https://viewer.example")
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        yield client


def upload(client, cloud, headers) -> dict:
    response = client.post("/v1/clouds", params={"format": "npy"}, content=npy_bytes(cloud),
                           headers={**OCTET, **headers})
    assert response.status_code == 201, response.text
    return response.json()


@pytest.mark.parametrize("headers", [{}, {"X-API-Key": "wrong"}, {"Authorization": "Bearer x"},
                                     {"Authorization": "Basic alpha-key"}])
def test_requests_without_a_valid_key_get_401(client, headers):
    cached_before = len(client.app.state.cache)
    response = client.post("/v1/clouds", params={"format": "npy"}, headers={**OCTET, **headers},
                           content=npy_bytes(sphere_cloud(100, seed=1)))
    assert response.status_code == 401
    assert response.json()["error"] == "unauthorized"
    assert response.headers["www-authenticate"] == "Bearer"
    assert len(client.app.state.cache) == cached_before  # nothing was encoded


def test_health_is_open_metrics_needs_a_key_docs_are_open_by_default(client):
    assert client.get("/healthz").status_code == 200
    assert client.get("/readyz").status_code == 200
    assert client.get("/metrics").status_code == 401
    assert client.get("/metrics", headers=KEY_B).status_code == 200
    assert client.get("/openapi.json").status_code == 200


def test_docs_can_require_a_key():
    with TestClient(create_app(Settings(threads=1, api_keys="k", docs_need_key=True,
                                        metrics_need_key=False))) as client:
        assert client.get("/openapi.json").status_code == 401
        assert client.get("/openapi.json", headers={"X-API-Key": "k"}).status_code == 200
        assert client.get("/metrics").status_code == 200


def test_a_cloud_belongs_to_the_keys_that_uploaded_it(client):
    cloud = sphere_cloud(150, seed=2)
    body = upload(client, cloud, KEY_A)
    path = f"/v1/clouds/{body['id']}"
    assert client.get(path, headers=KEY_A).status_code == 200
    for request in (lambda: client.get(path, headers=KEY_B),
                    lambda: client.get(f"{path}/mesh", params={"resolution": 32}, headers=KEY_B),
                    lambda: client.post(f"{path}/sdf", json={"points": [[0, 0, 0]]},
                                        headers=KEY_B),
                    lambda: client.delete(path, headers=KEY_B)):
        assert request().status_code == 404  # another key cannot see it, nor delete it
    assert client.get(path, headers=KEY_A).status_code == 200

    assert upload(client, cloud, KEY_B)["cached"] is True  # the same scan, uploaded by B
    assert client.delete(path, headers=KEY_A).status_code == 204
    assert client.get(path, headers=KEY_A).status_code == 404  # A's claim is gone
    assert client.get(path, headers=KEY_B).status_code == 200  # B still has it
    assert client.delete(path, headers=KEY_B).status_code == 204
    assert not client.app.state.cache.contains(body["id"])  # the last owner deleted it


def test_cors_preflight_from_an_allowed_origin(client):
    preflight = client.options("/v1/clouds", headers={
        "Origin": "https://viewer.example", "Access-Control-Request-Method": "POST",
        "Access-Control-Request-Headers": "x-api-key,content-type"})
    assert preflight.status_code == 200
    assert preflight.headers["access-control-allow-origin"] == "https://viewer.example"
    other = client.options("/v1/clouds", headers={
        "Origin": "https://evil.example", "Access-Control-Request-Method": "POST"})
    assert "access-control-allow-origin" not in other.headers
    simple = client.get("/healthz", headers={"Origin": "https://viewer.example"})
    assert simple.headers["access-control-allow-origin"] == "https://viewer.example"


def test_rate_limit_answers_429_with_retry_after_per_key():
    settings = Settings(threads=1, api_keys="a,b", rate_limit_per_minute=3)
    with TestClient(create_app(settings)) as client:
        statuses = [client.get(f"/v1/clouds/{'0' * 64}", headers={"X-API-Key": "a"}).status_code
                    for _ in range(4)]
        assert statuses == [404, 404, 404, 429]
        limited = client.get(f"/v1/clouds/{'0' * 64}", headers={"X-API-Key": "a"})
        assert limited.status_code == 429 and int(limited.headers["retry-after"]) >= 1
        assert limited.json()["error"] == "rate_limited"
        # Another key has its own bucket; health checks are never limited.
        assert client.get(f"/v1/clouds/{'0' * 64}", headers={"X-API-Key": "b"}).status_code == 404
        assert client.get("/healthz").status_code == 200


def test_token_buckets_refill_at_the_rate():
    now = [0.0]
    buckets = TokenBuckets(per_minute=60, clock=lambda: now[0])
    assert all(buckets.take("k") == 0 for _ in range(60))
    assert buckets.take("k") == pytest.approx(1.0)  # one token a second
    now[0] = 1.0
    assert buckets.take("k") == 0 and buckets.take("k") > 0
