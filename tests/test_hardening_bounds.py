"""Bounds on what one request may cost: any finite cloud gets a 2xx or a clear 422 (never a
500), a body's parse is bounded in memory and in event-loop time whatever its shape, and a
request's engine work is bounded (a budget, cancellation once its client has gone, slots kept
for short requests). In-process app, no Redis.
"""
from __future__ import annotations

import asyncio
import threading
import time

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from api_support import npy_bytes, sphere_cloud
from surfr.api.app import create_app
from surfr.api.settings import Settings

OCTET = {"content-type": "application/octet-stream"}


@pytest.fixture(scope="module")
def client():
    settings = Settings(threads=1, max_points=5000, max_queries=20_000)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        yield client


# ----------------------------------------------------------- any finite cloud: 2xx or a clear 422

@pytest.mark.parametrize("scale", [1e-300, 1e-200, 1e-170, 1e-160, 1e200, 1e300])
def test_a_finite_cloud_beyond_float32_is_a_clear_422(client, scale):
    cloud = sphere_cloud(400, seed=5) * scale
    response = client.post("/v1/clouds", params={"format": "npy"}, content=npy_bytes(cloud),
                           headers=OCTET)
    assert response.status_code == 422, response.text
    assert response.json()["error"] == "invalid_input"
    assert "float32" in response.json()["message"]


@pytest.mark.parametrize("scale", [1e-20, 1e30])
def test_a_tiny_or_huge_cloud_within_float32_meshes(client, scale):
    cloud = sphere_cloud(400, seed=6) * scale
    response = client.post("/v1/reconstruct", params={"input_format": "npy", "resolution": 32,
                                                      "format": "ply"},
                           content=npy_bytes(cloud), headers=OCTET)
    assert response.status_code == 200, response.text
    assert int(response.headers["x-mesh-faces"]) > 0
