"""Bounds on what one request may cost: any finite cloud gets a 2xx or a clear 422 (never a
500), a body's parse is bounded in memory and in event-loop time whatever its shape, and a
request's engine work is bounded (a budget, cancellation once its client has gone, slots kept
for short requests). In-process app, no Redis.
"""
from __future__ import annotations

import asyncio
import threading
import time
import tracemalloc

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from api_support import ServiceProcess, npy_bytes, sphere_cloud
from surfr.api.app import create_app
from surfr.api.settings import Settings
from surfr.errors import InputError
from surfr.io.formats import read_cloud
from surfr.io.json_points import TooManyRows, read_points_json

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


# ------------------------------------------- a body's parse: bounded memory, bounded loop stalls

def traced_peak_mb(parse) -> tuple[float, Exception | None]:
    """Peak Python/numpy allocation (MB, tracemalloc) while ``parse()`` runs, and what it raised."""
    tracemalloc.start()
    try:
        parse()
        raised = None
    except Exception as error:  # noqa: BLE001 (the caller checks which)
        raised = error
    finally:
        peak = tracemalloc.get_traced_memory()[1] / 1e6
        tracemalloc.stop()
    return peak, raised


ONE_LINE_XYZ = b"0.5 " * 15_000_000
"""60 MB of text without a newline."""


PLY_HEADER = (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
              b"property float z\nend_header\n")
HOSTILE_TEXT = {
    "one 60 MB line": ("xyz", lambda: ONE_LINE_XYZ),
    "one 60 MB line after a point": ("xyz", lambda: b"1 2 3\n" + ONE_LINE_XYZ),
    "one 60 MB vertex line": ("ply", lambda: PLY_HEADER + ONE_LINE_XYZ),
    "60M newlines": ("xyz", lambda: b"\n" * 60_000_000),
    "2M points over a limit of 5000": ("xyz", lambda: b"0.1 0.2 0.3\n" * 2_000_000),
}


@pytest.mark.parametrize("name", list(HOSTILE_TEXT))
def test_a_text_body_is_parsed_in_bounded_memory(name):
    fmt, make = HOSTILE_TEXT[name]
    data = make()
    peak, raised = traced_peak_mb(lambda: read_cloud(data, fmt, 5000))
    assert isinstance(raised, InputError), type(raised)
    assert peak < 20, f"{name}: {peak:.0f} MB"


def test_a_json_body_over_the_query_limit_stops_at_the_limit():
    body = b'{"points": [' + b"[0,0,0]," * 2_000_000 + b"[0,0,0]]}"
    peak, raised = traced_peak_mb(lambda: read_points_json(body, 20_000))
    assert isinstance(raised, TooManyRows), type(raised)
    assert peak < 20, f"{peak:.0f} MB"


@pytest.mark.parametrize("body, status, words", [
    (b'{"points": [[0, 0, 0]], "extra": 1}', 422, "unknown member"),
    (b'{"points": [[0, 0]]}', 422, "three numbers"),
    (b'{"points": [[0, "1", 0]]}', 422, "three numbers"),
    (b'{"points": [[true, 0, 0]]}', 422, "three numbers"),
    (b'{"points": 5}', 422, "array of points"),
    (b'[[0, 0, 0]]', 422, "JSON object"),
    (b'{"points": [[Infinity, 0, 0]]}', 422, "infinite"),
    (b'{"points": [[1e999, 0, 0]]}', 422, "infinite"),
    (b'{}', 422, "required"),
    (b'{"points": [[0, 0, 0]]} trailing', 400, "not valid JSON"),
])
def test_json_queries_are_checked_as_they_stream(client, body, status, words):
    cloud = client.post("/v1/clouds", params={"format": "npy"}, headers=OCTET,
                        content=npy_bytes(sphere_cloud(300, seed=7))).json()["id"]
    response = client.post(f"/v1/clouds/{cloud}/sdf", content=body,
                           headers={"content-type": "application/json"})
    assert response.status_code == status, response.text
    assert words in response.json()["message"]


def slowest_healthz_while(client, request) -> tuple[float, object]:
    """(the slowest /healthz answer, in seconds, while ``request()`` runs in another thread,
    and what it returned)."""
    outcome, slowest, done = {}, 0.0, threading.Event()

    def run() -> None:
        outcome["response"] = request()
        done.set()

    worker = threading.Thread(target=run)
    worker.start()
    while not done.is_set():
        began = time.perf_counter()
        assert client.get("/healthz").status_code == 200
        slowest = max(slowest, time.perf_counter() - began)
        time.sleep(0.02)
    worker.join()
    return slowest, outcome["response"]


@pytest.mark.parametrize("what", ["one-line xyz", "8M-point json"])
def test_healthz_answers_while_a_hostile_body_is_parsed(what):
    settings = Settings(threads=1, max_points=500_000, max_queries=1_000_000)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        if what == "one-line xyz":
            def request():
                return client.post("/v1/clouds", params={"format": "xyz"}, content=ONE_LINE_XYZ,
                                   headers=OCTET)
            expected = 400
        else:
            cloud = client.post("/v1/clouds", params={"format": "npy"}, headers=OCTET,
                                content=npy_bytes(sphere_cloud(300, seed=8))).json()["id"]
            body = b'{"points": [' + b"[0,0,0]," * 7_999_999 + b"[0,0,0]]}"

            def request():
                return client.post(f"/v1/clouds/{cloud}/sdf", content=body,
                                   headers={"content-type": "application/json"})
            expected = 413
        slowest, response = slowest_healthz_while(client, request)
        assert response.status_code == expected, response.text
        assert slowest < 1.0, f"/healthz waited {slowest:.2f} s"


# ------------------------------------------------ a request's engine work: budget, slots, cancel

def upload_sphere(client, seed: int, points: int = 300) -> str:
    response = client.post("/v1/clouds", params={"format": "npy"}, headers=OCTET,
                           content=npy_bytes(sphere_cloud(points, seed=seed)))
    assert response.status_code == 201, response.text
    return response.json()["id"]


def test_sdf_work_over_the_budget_is_413_before_any_decoding():
    """600k queries × ensemble 8 is 4.8M decoder queries, over the default budget (4M): refused
    at once, not run for minutes in a slot."""
    with TestClient(create_app(Settings(threads=1)), raise_server_exceptions=False) as client:
        cloud = upload_sphere(client, 9)
        queries = np.random.default_rng(0).uniform(-1, 1, (600_000, 3))
        began = time.perf_counter()
        response = client.post(f"/v1/clouds/{cloud}/sdf", params={"ensemble": 8},
                               content=npy_bytes(queries), headers=OCTET)
        assert response.status_code == 413, response.text
        assert "SURFR_MAX_DECODER_QUERIES" in response.json()["message"]
        assert time.perf_counter() - began < 30  # not minutes of decoding
        assert client.app.state.metrics.jobs_running._value.get() == 0


def test_a_mesh_past_the_budget_stops_with_413():
    settings = Settings(threads=1, max_decoder_queries=5000)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        cloud = upload_sphere(client, 10)
        response = client.get(f"/v1/clouds/{cloud}/mesh", params={"resolution": 64})
        assert response.status_code == 413, response.text
        assert "decoder queries" in response.json()["message"]
        small = client.post(f"/v1/clouds/{cloud}/sdf", json={"points": [[0, 0, 0]] * 10})
        assert small.status_code == 200  # the budget is per request


def test_heavy_requests_cannot_take_every_slot():
    """Two slots, two heavy /sdf requests: the second waits (503 after the queue timeout) while
    a mesh still runs in the slot kept for short jobs."""
    settings = Settings(threads=1, max_concurrent_jobs=2, queue_timeout_s=1.0)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        cloud = upload_sphere(client, 11)
        engine, release, started = client.app.state.engine, threading.Event(), threading.Event()
        real_sdf = engine.sdf

        def slow_sdf(*args):
            started.set()
            release.wait(60)
            return real_sdf(*args)

        engine.sdf = slow_sdf
        heavy = np.zeros((200_000, 3))
        results = {}

        def post(name):
            results[name] = client.post(f"/v1/clouds/{cloud}/sdf", params={"ensemble": 4},
                                        content=npy_bytes(heavy), headers=OCTET)

        first = threading.Thread(target=post, args=("first",))
        first.start()
        assert started.wait(30)
        post("second")
        mesh = client.get(f"/v1/clouds/{cloud}/mesh", params={"resolution": 32})
        release.set()
        first.join()
        engine.sdf = real_sdf
        assert results["second"].status_code == 503, results["second"].text
        assert mesh.status_code == 200, mesh.text
        assert results["first"].status_code == 200


def jobs_running(url: str) -> float:
    for line in httpx.get(f"{url}/metrics", timeout=10).text.splitlines():
        if line.startswith("surfr_jobs_running "):
            return float(line.split()[-1])
    raise AssertionError("no surfr_jobs_running in /metrics")


def test_the_work_of_a_client_that_gave_up_stops(tmp_path):
    """A real uvicorn process: an /sdf request of 600k decoder queries whose client gives up
    after 2 s stops at its next decoder batch and frees its slot, instead of decoding on."""
    service = ServiceProcess({"SURFR_THREADS": "1", "SURFR_WARM_UP": "false"},
                             tmp_path / "service.log").wait_ready()
    try:
        cloud = sphere_cloud(2000, seed=12)
        upload = httpx.post(f"{service.url}/v1/clouds", params={"format": "npy"},
                            content=npy_bytes(cloud), headers=OCTET, timeout=60)
        assert upload.status_code == 201, upload.text
        near = cloud[np.random.default_rng(1).integers(0, len(cloud), 150_000)] * 0.999
        with pytest.raises(httpx.ReadTimeout):
            httpx.post(f"{service.url}/v1/clouds/{upload.json()['id']}/sdf",
                       params={"ensemble": 4}, content=npy_bytes(near), headers=OCTET,
                       timeout=httpx.Timeout(60, read=2))
        deadline = time.monotonic() + 20
        while jobs_running(service.url) > 0 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert jobs_running(service.url) == 0, "the abandoned job is still decoding"
        assert "the job was stopped" in service.log_path.read_text()
    finally:
        service.stop()
