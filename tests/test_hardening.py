"""Hostile requests against the real app (in-process, no Redis): oversized, malformed, slow,
stalled and vanishing clients each get their documented answer, and none may answer 500.

Requests that need a slow, stalled or vanishing client are driven through the ASGI interface
directly (:func:`asgi_request`), on the TestClient's event loop, so the test controls every
message the app receives.
"""
from __future__ import annotations

import asyncio
import logging
import threading

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api_support import npy_bytes, ply_bytes, sphere_cloud
from surfr.api.app import create_app
from surfr.api.settings import Settings
from surfr.cli import main as cli_main

OCTET = {"content-type": "application/octet-stream"}
CLOUD = sphere_cloud(300, seed=91)
FLAT_GRID = np.array([[x, y, 0.0] for x in np.linspace(-1, 1, 4) for y in np.linspace(-1, 1, 4)])
"""16 coplanar points on a 4 × 4 grid: a cloud the model finds no surface in."""
ASGI_TIMEOUT_S = 30
"""How long :func:`asgi_request` waits for the app (a stalled app is a failure, not a hang)."""


def huge_npy_header(rows: int = 2**40, columns: int = 3) -> bytes:
    """An NPY file whose header claims shape (rows, columns) float64, with 96 bytes of data."""
    header = f"{{'descr': '<f8', 'fortran_order': False, 'shape': ({rows}, {columns}), }}"
    header = header.ljust(118) + "\n"
    return b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header.encode() + bytes(96)


@pytest.fixture(scope="module")
def client():
    settings = Settings(threads=1, max_points=5000, max_upload_bytes=4 << 20, max_queries=1000)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        yield client


@pytest.fixture(scope="module")
def cloud_id(client) -> str:
    response = client.post("/v1/clouds", params={"format": "npy"}, content=npy_bytes(CLOUD),
                           headers=OCTET)
    assert response.status_code == 201, response.text
    return response.json()["id"]


def status_count(client, status: int) -> float:
    """How many requests /metrics has counted with this status (all routes)."""
    total = 0.0
    for line in client.get("/metrics").text.splitlines():
        if line.startswith("surfr_requests_total{") and f'status="{status}"' in line:
            total += float(line.split()[-1])
    return total


async def asgi_request(app, method: str, path: str, query: str = "",
                       headers: dict[str, str] | None = None, chunks=(), complete: bool = True,
                       then=None) -> tuple[int, dict[str, str], bytes, int]:
    """Call the ASGI app: the body comes as ``chunks``, the last one ending it if ``complete``
    (else the client stalls: more is announced, none comes). After them ``then()`` (an async
    callable) gives every further message (default: wait forever). Returns (status, headers,
    body, number of body chunks the app asked for)."""
    chunks = list(chunks)
    asked = 0

    async def receive() -> dict:
        nonlocal asked
        if asked < len(chunks):
            asked += 1
            return {"type": "http.request", "body": chunks[asked - 1],
                    "more_body": asked < len(chunks) or not complete}
        if then is None:
            await asyncio.Event().wait()
        return await then()

    start: dict = {}
    body = bytearray()

    async def send(message: dict) -> None:
        if message["type"] == "http.response.start":
            start.update(message)
        elif message["type"] == "http.response.body":
            body.extend(message.get("body", b""))

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1",
             "method": method, "scheme": "http", "path": path, "raw_path": path.encode(),
             "query_string": query.encode(), "root_path": "", "client": ("127.0.0.1", 5000),
             "server": ("testserver", 80),
             "headers": [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]}
    try:
        await asyncio.wait_for(app(scope, receive, send), timeout=ASGI_TIMEOUT_S)
    except TimeoutError:
        return 0, {}, b"the app did not answer", asked  # what a stalled app fails with
    response_headers = {k.decode(): v.decode() for k, v in start.get("headers", [])}
    return start.get("status", 0), response_headers, bytes(body), asked


# ---------------------------------------------------------------- 1: NPY headers claiming 2^40 rows

@pytest.mark.parametrize("where", ["upload", "reconstruct", "sdf"])
def test_npy_header_claiming_2_to_the_40_rows_is_refused_not_500(client, cloud_id, where):
    url = {"upload": "/v1/clouds?format=npy", "reconstruct": "/v1/reconstruct?input_format=npy",
           "sdf": f"/v1/clouds/{cloud_id}/sdf"}[where]
    response = client.post(url, content=huge_npy_header(), headers=OCTET)
    assert response.status_code == 413, response.text
    assert response.json()["error"] == "too_large" and "1099511627776" in response.json()["message"]


def test_npy_header_larger_than_its_data_is_malformed(client):
    response = client.post("/v1/clouds", params={"format": "npy"},
                           content=huge_npy_header(rows=400), headers=OCTET)
    assert response.status_code == 400 and "truncated" in response.json()["message"]


# -------------------------------------------------------------- 2: SDF far away is finite, bounded

@pytest.mark.parametrize("x", [1e30, 1e38, 3.4e38, 1e300])
def test_sdf_at_huge_coordinates_is_a_finite_lower_bound(client, cloud_id, x):
    response = client.post(f"/v1/clouds/{cloud_id}/sdf", json={"points": [[x, 0.0, 0.0]]})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["lower_bounds"] == 1
    (value,) = body["sdf"]
    assert value is not None and np.isfinite(value)
    assert value >= 0.99 * (x - CLOUD[:, 0].max())  # the distance to the cloud's box


def test_sdf_far_from_the_cloud_grows_with_the_distance(client, cloud_id):
    box_hi = CLOUD.max(axis=0)
    offsets = np.array([2.0, 5.0, 1e6])
    queries = [[box_hi[0] + d, CLOUD[:, 1].mean(), CLOUD[:, 2].mean()] for d in offsets]
    body = client.post(f"/v1/clouds/{cloud_id}/sdf", json={"points": queries}).json()
    np.testing.assert_allclose(body["sdf"], offsets, rtol=1e-6)  # exactly the box distance
    lo, hi = np.array(body["distance_box"]["min"]), np.array(body["distance_box"]["max"])
    assert np.all(lo < CLOUD.min(axis=0)) and np.all(hi > CLOUD.max(axis=0))
    inside = client.post(f"/v1/clouds/{cloud_id}/sdf", json={"points": [CLOUD.mean(0).tolist()]})
    assert inside.json()["lower_bounds"] == 0


# ------------------------------------------------- 3: an over-limit PLY is refused from its header

def test_over_limit_ascii_ply_is_refused_from_its_header_before_the_body(client):
    header = (b"ply\nformat ascii 1.0\nelement vertex 2300000\nproperty float x\n"
              b"property float y\nproperty float z\nend_header\n")
    first_lines = b"".join(b"0.5 0.25 0.125\n" for _ in range(1000))
    status, _, body, asked = client.portal.call(lambda: asgi_request(
        client.app, "POST", "/v1/clouds", "format=ply", OCTET, [header + first_lines],
        complete=False))
    # The app answered after the first chunk, although the client had not finished its body.
    assert status == 413 and asked == 1, body
    assert b"2300000" in body and b"SURFR_MAX_POINTS" in body


def test_over_limit_ply_in_a_multipart_form_is_refused_from_its_header(client):
    header = (b"ply\nformat binary_little_endian 1.0\nelement vertex 900000\n"
              b"property float x\nproperty float y\nproperty float z\nend_header\n")
    form = (b"--B\r\nContent-Disposition: form-data; name=\"file\"; filename=\"big.ply\"\r\n"
            b"Content-Type: application/octet-stream\r\n\r\n" + header + bytes(4096))
    status, _, body, asked = client.portal.call(lambda: asgi_request(
        client.app, "POST", "/v1/clouds", "",
        {"content-type": "multipart/form-data; boundary=B"}, [form], complete=False))
    assert status == 413 and asked == 1, body


def test_clouds_are_parsed_off_the_event_loop(client, monkeypatch):
    import surfr.api.uploads as uploads

    threads = []
    real_parse = uploads.parse_cloud

    def recording_parse(*args):
        threads.append(threading.current_thread())
        return real_parse(*args)

    monkeypatch.setattr(uploads, "parse_cloud", recording_parse)
    loop_thread = client.portal.call(lambda: asyncio.sleep(0, threading.current_thread()))
    response = client.post("/v1/clouds", params={"format": "ply"}, content=ply_bytes(CLOUD),
                           headers=OCTET)
    assert response.status_code == 201
    assert threads and all(thread is not loop_thread for thread in threads)


# ---------------------------------------------------- 5: slow bodies, bytes of bodies in flight

def test_a_body_slower_than_the_timeout_gets_408():
    settings = Settings(threads=1, body_timeout_s=0.3)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        status, _, body, _ = client.portal.call(lambda: asgi_request(
            client.app, "POST", "/v1/clouds", "format=xyz", OCTET, [b"1 2 3\n" * 100],
            complete=False))
        assert status == 408 and b"body_timeout" in body
        assert client.app.state.body_budget.held == 0  # its bytes were given back


def test_bodies_in_flight_are_capped_with_503_and_retry_after():
    settings = Settings(threads=1, max_body_bytes_in_flight=100_000, retry_after_s=3)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        release = asyncio.Event()

        async def two_uploads():
            async def stall() -> dict:  # the first client keeps its 80 kB and sends no more
                await release.wait()
                return {"type": "http.disconnect"}

            first = asyncio.ensure_future(asgi_request(
                client.app, "POST", "/v1/clouds", "format=xyz", OCTET, [b"1 2 3\n" * 13_000],
                complete=False, then=stall))
            await asyncio.sleep(0.2)
            second = await asgi_request(client.app, "POST", "/v1/clouds", "format=xyz", OCTET,
                                        [b"1 2 3\n" * 13_000])
            release.set()
            return second, await first

        (status, headers, body, _), (first_status, *_) = client.portal.call(two_uploads)
        assert status == 503 and headers["retry-after"] == "3" and b"saturated" in body
        assert first_status == 499
        assert client.app.state.body_budget.held == 0


# ---------------------------------------------------------------------- 6: one encode per cloud

def test_six_identical_uploads_at_once_encode_once(monkeypatch):
    import surfr.api.uploads as uploads

    with TestClient(create_app(Settings(threads=1)), raise_server_exceptions=False) as client:
        engine = client.app.state.engine
        real_encode, encodes = engine.encode, []
        parsed, gate = [], threading.Event()
        real_parse = uploads.parse_cloud

        def counting_parse(*args):
            parsed.append(1)
            return real_parse(*args)

        def gated_encode(points):
            encodes.append(len(points))
            assert gate.wait(timeout=60)
            return real_encode(points)

        monkeypatch.setattr(uploads, "parse_cloud", counting_parse)
        engine.encode = gated_encode
        data = npy_bytes(sphere_cloud(250, seed=92))
        results: list = []
        workers = [threading.Thread(target=lambda: results.append(client.post(
            "/v1/clouds", params={"format": "npy"}, content=data, headers=OCTET)))
            for _ in range(6)]
        for worker in workers:
            worker.start()
        while len(parsed) < 6:  # every request is past parsing: the encode is still held
            threading.Event().wait(0.05)
        threading.Event().wait(0.3)
        gate.set()
        for worker in workers:
            worker.join(timeout=120)
        engine.encode = real_encode
        assert [r.status_code for r in results] == [201] * 6
        assert len(encodes) == 1
        assert len({r.json()["id"] for r in results}) == 1
        assert sorted(r.json()["cached"] for r in results) == [False] + [True] * 5


# ------------------------------------------------------------------------- 8: clients that go away

def test_client_gone_mid_upload_is_499_in_metrics_and_one_log_line(client, caplog):
    async def disconnect() -> dict:
        return {"type": "http.disconnect"}

    before = status_count(client, 499)
    with caplog.at_level(logging.INFO, logger="surfr.api"):  # the CLI tests quiet "surfr"
        status, *_ = client.portal.call(lambda: asgi_request(
            client.app, "POST", "/v1/clouds", "format=xyz", OCTET, [b"1 2 3\n" * 50],
            complete=False, then=disconnect))
    assert status == 499
    assert status_count(client, 499) == before + 1
    gone = [r for r in caplog.records if "went away" in r.getMessage()]
    assert len(gone) == 1 and gone[0].exc_info is None
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def test_queued_job_of_a_gone_client_is_dropped():
    settings = Settings(threads=1, max_concurrent_jobs=1, queue_timeout_s=60)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        cloud_id = client.post("/v1/clouds", params={"format": "npy"}, headers=OCTET,
                               content=npy_bytes(CLOUD)).json()["id"]
        engine = client.app.state.engine
        real_mesh, meshes, gate, entered = engine.mesh, [], threading.Event(), threading.Event()

        def gated_mesh(*args, **kwargs):
            meshes.append(1)
            entered.set()
            assert gate.wait(timeout=60)
            return real_mesh(*args, **kwargs)

        engine.mesh = gated_mesh
        first: dict = {}
        worker = threading.Thread(target=lambda: first.update(response=client.get(
            f"/v1/clouds/{cloud_id}/mesh", params={"resolution": 32})))
        worker.start()
        assert entered.wait(timeout=60)

        deadline: list[float] = []

        async def gone_after_a_while() -> dict:
            # Starlette polls with a cancelled scope: answer by a deadline, not by one sleep.
            loop = asyncio.get_running_loop()
            deadline.append(deadline[0] if deadline else loop.time() + 0.5)
            if loop.time() < deadline[0]:
                await asyncio.sleep(deadline[0] - loop.time())
            return {"type": "http.disconnect"}  # like uvicorn once the socket closed: no await

        status, _, body, _ = client.portal.call(lambda: asgi_request(
            client.app, "GET", f"/v1/clouds/{cloud_id}/mesh", "resolution=32", {}, [b""],
            then=gone_after_a_while))
        gate.set()
        worker.join(timeout=120)
        engine.mesh = real_mesh
        assert status == 499, body
        assert first["response"].status_code == 200
        assert len(meshes) == 1  # the gone client's mesh never ran
        assert client.get(f"/v1/clouds/{cloud_id}/mesh", params={"resolution": 32}
                          ).status_code == 200  # and its slot was not kept


# ----------------------------------------------------------------------------- 9: no surface

def test_a_cloud_without_surface_is_422_no_surface(client):
    response = client.post("/v1/reconstruct", params={"input_format": "npy", "resolution": 64},
                           content=npy_bytes(FLAT_GRID), headers=OCTET)
    assert response.status_code == 422, response.status_code
    assert response.json()["error"] == "no_surface"
    assert "no surface" in response.json()["message"]


def test_the_cli_exits_nonzero_on_a_cloud_without_surface(tmp_path, capsys):
    cloud = tmp_path / "flat.npy"
    cloud.write_bytes(npy_bytes(FLAT_GRID))
    status = cli_main(["reconstruct", str(cloud), "-o", str(tmp_path / "flat.glb"),
                       "--resolution", "64", "--threads", "1"])
    assert status != 0
    assert "no surface" in capsys.readouterr().err
    assert not (tmp_path / "flat.glb").exists()


# ------------------------------------------------------------------------- 10: parser messages

def test_ascii_ply_with_more_vertex_lines_than_declared_is_400(client):
    data = ply_bytes(CLOUD, ascii=True) + b"0.1 0.2 0.3\n0.4 0.5 0.6\n"
    response = client.post("/v1/clouds", params={"format": "ply"}, content=data, headers=OCTET)
    assert response.status_code == 400 and "more vertex lines" in response.json()["message"]


def test_random_bytes_as_npy_are_not_called_a_pickle(client):
    data = np.random.default_rng(3).bytes(400)
    response = client.post("/v1/clouds", params={"format": "npy"}, content=data, headers=OCTET)
    assert response.status_code == 400
    assert "not an NPY file" in response.json()["message"]
    assert "pickle" not in response.json()["message"]
