"""The HTTP API with the real engine: uploads, meshes, SDF, one-shot, errors, health, metrics.

Clouds are small synthetic spheres meshed at low resolution so the suite stays quick on two
shared cores; assertions compare the API's answers with the engine's on the same encoding (so
they hold whatever the model's quality) and check every documented error case.
"""
from __future__ import annotations

import io
import threading

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient

from api_support import npy_bytes, ply_bytes, sphere_cloud, xyz_bytes
from surfr.api.app import create_app
from surfr.api.dependencies import get_engine
from surfr.api.settings import Settings
from surfr.model.artifacts import ModelIntegrityError

MAX_POINTS = 3000
MAX_UPLOAD_BYTES = 1 << 20
CLOUD = sphere_cloud(500, seed=1)


@pytest.fixture(scope="module")
def client():
    settings = Settings(threads=1, max_points=MAX_POINTS, max_upload_bytes=MAX_UPLOAD_BYTES,
                        max_queries=1000)
    with TestClient(create_app(settings)) as client:
        yield client


@pytest.fixture(scope="module")
def encode_calls(client):
    """Counts calls of the real engine's encode (wrapping it, not replacing it)."""
    engine = client.app.state.engine
    real_encode, calls = engine.encode, []

    def counting_encode(points):
        calls.append(len(points))
        return real_encode(points)

    engine.encode = counting_encode
    yield calls
    engine.encode = real_encode


@pytest.fixture(scope="module")
def cloud_id(client, encode_calls):
    response = client.post("/v1/clouds", files={"file": ("sphere.ply", ply_bytes(CLOUD))})
    assert response.status_code == 201, response.text
    return response.json()["id"]


def state(client) -> tuple[int, int]:
    """What a bad request must leave unchanged: how many encodings are cached, and their bytes
    (the tests check the encoder calls beside it)."""
    cache = client.app.state.cache
    return len(cache), cache.nbytes


def upload(client, data: bytes, fmt: str | None = None, **kwargs):
    params = {"format": fmt} if fmt else {}
    return client.post("/v1/clouds", params=params, content=data,
                       headers={"content-type": "application/octet-stream"}, **kwargs)


def load_mesh(data: bytes, fmt: str) -> trimesh.Trimesh:
    loaded = trimesh.load(io.BytesIO(data), file_type=fmt, process=False)
    if isinstance(loaded, trimesh.Scene):
        loaded = loaded.to_geometry()
    return loaded


# ----------------------------------------------------------------------------------- uploads

def test_upload_returns_id_points_bounds_and_encode_time(client, cloud_id):
    info = client.get(f"/v1/clouds/{cloud_id}").json()
    assert len(cloud_id) == 64 and int(cloud_id, 16) >= 0
    assert info["points"] == len(CLOUD) and info["outliers"] == 0
    np.testing.assert_allclose(info["bounds"]["min"], CLOUD.min(axis=0), atol=1e-5)
    np.testing.assert_allclose(info["bounds"]["max"], CLOUD.max(axis=0), atol=1e-5)
    assert info["model_version"] == client.app.state.engine.model_version


def test_same_cloud_again_returns_same_id_without_encoding(client, cloud_id, encode_calls):
    calls_before = len(encode_calls)
    for response in (upload(client, npy_bytes(CLOUD), "npy"),
                     client.post("/v1/clouds", files={"file": ("again.ply",
                                                               ply_bytes(CLOUD, ascii=True))})):
        assert response.status_code == 201, response.text
        body = response.json()
        assert body["id"] == cloud_id
        assert body["cached"] is True and body["encode_ms"] == 0
    assert len(encode_calls) == calls_before


def test_new_cloud_is_encoded_once(client, encode_calls):
    other = sphere_cloud(400, radius=3.0, seed=7)
    calls_before = len(encode_calls)
    first = upload(client, xyz_bytes(other), "xyz")
    assert first.status_code == 201, first.text
    assert first.json()["cached"] is False and first.json()["encode_ms"] > 0
    assert len(encode_calls) == calls_before + 1
    assert first.json()["points"] == 400


def test_an_upload_with_stray_points_says_how_many_were_left_out(client):
    """Five points far off the sphere (a scanner's glitches) are left out of the encoding: the
    answer counts them, and the bounds are the sphere's, as the mesh will be."""
    body = sphere_cloud(600, seed=21)
    direction = np.random.default_rng(22).normal(size=(5, 3))
    far = 10.0 * direction / np.linalg.norm(direction, axis=1, keepdims=True)
    response = upload(client, npy_bytes(np.vstack([body, far])), "npy")
    assert response.status_code == 201, response.text
    created = response.json()
    assert created["points"] == 605 and created["outliers"] == 5
    np.testing.assert_allclose(created["bounds"]["min"], body.min(axis=0), atol=1e-5)
    np.testing.assert_allclose(created["bounds"]["max"], body.max(axis=0), atol=1e-5)
    info = client.get(f"/v1/clouds/{created['id']}").json()
    assert (info["points"], info["outliers"], info["bounds"]) == (605, 5, created["bounds"])


# ------------------------------------------------------------------------------------ meshes

def test_mesh_glb_matches_the_engine_in_upload_coordinates(client, cloud_id):
    response = client.get(f"/v1/clouds/{cloud_id}/mesh", params={"resolution": 32})
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "model/gltf-binary"
    mesh = load_mesh(response.content, "glb")
    engine, cache = client.app.state.engine, client.app.state.cache
    expected = engine.mesh(cache.get(cloud_id), resolution=32)
    assert len(mesh.faces) == len(expected.faces) > 0
    assert int(response.headers["x-mesh-faces"]) == len(expected.faces)
    # GLB stores float32 vertices: equal to the engine's float64 ones to float32 precision.
    np.testing.assert_allclose(np.sort(mesh.vertices, axis=0), np.sort(expected.vertices, axis=0),
                               rtol=1e-6, atol=1e-5)
    assert "decode;dur=" in response.headers["server-timing"]


def test_remesh_at_another_resolution_reuses_the_encoding(client, cloud_id, encode_calls):
    calls_before = len(encode_calls)
    response = client.get(f"/v1/clouds/{cloud_id}/mesh",
                          params={"resolution": 40, "format": "ply"})
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/ply"
    expected = client.app.state.engine.mesh(client.app.state.cache.get(cloud_id), resolution=40)
    assert len(load_mesh(response.content, "ply").faces) == len(expected.faces)
    assert len(encode_calls) == calls_before


def test_a_voxel_size_meshes_at_the_resolution_of_that_voxel(client, cloud_id):
    """``voxel`` instead of ``resolution``: the cloud's box over the voxel, the same bytes as
    asking for that resolution; a voxel too small for any resolution is a 422 that says why."""
    extent = float(np.max(CLOUD.max(axis=0) - CLOUD.min(axis=0)))
    by_voxel = client.get(f"/v1/clouds/{cloud_id}/mesh",
                          params={"voxel": extent / 40, "format": "ply"})
    by_resolution = client.get(f"/v1/clouds/{cloud_id}/mesh",
                               params={"resolution": 40, "format": "ply"})
    assert by_voxel.status_code == by_resolution.status_code == 200, by_voxel.text
    assert by_voxel.content == by_resolution.content and len(by_voxel.content) > 1000
    again = client.get(f"/v1/clouds/{cloud_id}/mesh",
                       params={"voxel": extent / 40, "format": "ply"},
                       headers={"If-None-Match": by_voxel.headers["etag"]})
    assert again.status_code == 304  # the ETag sent names what the 304 check names
    too_fine = client.get(f"/v1/clouds/{cloud_id}/mesh", params={"voxel": extent / 5000})
    assert too_fine.status_code == 422 and "choose one between" in too_fine.text
    assert client.get(f"/v1/clouds/{cloud_id}/mesh", params={"voxel": -1}).status_code == 422


@pytest.mark.parametrize("fmt, media_type", [("obj", "model/obj"), ("stl", "model/stl")])
def test_mesh_formats(client, cloud_id, fmt, media_type):
    response = client.get(f"/v1/clouds/{cloud_id}/mesh",
                          params={"resolution": 32, "format": fmt})
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == media_type
    assert len(load_mesh(response.content, fmt).faces) == int(response.headers["x-mesh-faces"])


def test_region_mesh_stays_in_its_box(client, cloud_id):
    lo, hi = CLOUD.min(axis=0), CLOUD.max(axis=0)
    box = np.concatenate([lo - 0.1, [hi[0] + 0.1, hi[1] + 0.1, (lo[2] + hi[2]) / 2]])
    response = client.get(f"/v1/clouds/{cloud_id}/mesh", params={
        "resolution": 32, "format": "ply", "region": ",".join(map(str, box))})
    assert response.status_code == 200, response.text
    vertices = load_mesh(response.content, "ply").vertices
    expected = client.app.state.engine.mesh(client.app.state.cache.get(cloud_id), resolution=32,
                                            region=tuple(box), use_cache=False)  # as served
    assert len(vertices) == len(expected.vertices)
    assert vertices[:, 2].max() <= box[5] + 0.1 * (hi[2] - lo[2])


# --------------------------------------------------------------------------------------- sdf

def test_sdf_json_and_npy_agree_with_the_engine(client, cloud_id):
    # Inside the model cube (the sphere's box grown by 1/0.9): there the SDF is the network's.
    queries = np.array([[10.0, -5.0, 3.0], [10.0, -5.0, 5.1], [12.1, -5.0, 3.0]])
    expected = client.app.state.engine.sdf(client.app.state.cache.get(cloud_id), queries)
    as_json = client.post(f"/v1/clouds/{cloud_id}/sdf", json={"points": queries.tolist()})
    as_npy = client.post(f"/v1/clouds/{cloud_id}/sdf", content=npy_bytes(queries),
                         headers={"content-type": "application/octet-stream"})
    for response in (as_json, as_npy):
        assert response.status_code == 200, response.text
        assert response.json()["count"] == 3
        np.testing.assert_allclose(response.json()["sdf"], expected, rtol=1e-6)
    ensemble = client.post(f"/v1/clouds/{cloud_id}/sdf", params={"ensemble": 2},
                           json={"points": queries.tolist()})
    assert ensemble.status_code == 200, ensemble.text
    np.testing.assert_allclose(ensemble.json()["sdf"], client.app.state.engine.sdf(
        client.app.state.cache.get(cloud_id), queries, ensemble=2), rtol=1e-6)
    assert not np.allclose(ensemble.json()["sdf"], expected, rtol=1e-6, atol=0)
    refused = client.post(f"/v1/clouds/{cloud_id}/sdf", params={"ensemble": 20},
                          json={"points": queries.tolist()})
    assert refused.status_code == 422


# ---------------------------------------------------------------------------------- one shot

def test_reconstruct_one_shot_caches_the_encoding(client):
    cloud = sphere_cloud(300, radius=0.5, centre=(0, 0, 0), seed=3)
    response = client.post("/v1/reconstruct", params={"resolution": 32, "format": "stl",
                                                      "input_format": "npy"},
                           content=npy_bytes(cloud),
                           headers={"content-type": "application/octet-stream"})
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "model/stl"
    cloud_id = response.headers["x-cloud-id"]
    assert client.get(f"/v1/clouds/{cloud_id}").json()["points"] == 300
    expected = client.app.state.engine.mesh(client.app.state.cache.get(cloud_id), resolution=32)
    assert len(load_mesh(response.content, "stl").faces) == len(expected.faces)


def test_delete_then_unknown(client):
    cloud = sphere_cloud(200, seed=11)
    cloud_id = upload(client, npy_bytes(cloud), "npy").json()["id"]
    assert client.delete(f"/v1/clouds/{cloud_id}").status_code == 204
    for response in (client.get(f"/v1/clouds/{cloud_id}"),
                     client.get(f"/v1/clouds/{cloud_id}/mesh"),
                     client.delete(f"/v1/clouds/{cloud_id}")):
        assert response.status_code == 404
        assert "upload the cloud again" in response.json()["message"]


# ------------------------------------------------------------------------------- bad input

def truncated_binary_ply() -> bytes:
    data = ply_bytes(CLOUD)
    return data[: len(data) - 100]


def chunks(data: bytes, size: int = 65536):
    for start in range(0, len(data), size):
        yield data[start:start + size]


def line(n: int) -> np.ndarray:
    t = np.linspace(0, 1, n)[:, None]
    return np.hstack([t, 2 * t, -t])


BAD_UPLOADS = {
    # name: (status, error code, request kwargs for client.post("/v1/clouds", ...))
    "malformed ply": (400, "malformed_file",
                      dict(params={"format": "ply"}, content=b"ply\nrubbish")),
    "truncated binary ply": (400, "malformed_file",
                             dict(params={"format": "ply"}, content=truncated_binary_ply())),
    "not npy": (400, "malformed_file", dict(params={"format": "npy"}, content=b"\x93NUMPY junk")),
    "truncated npy": (400, "malformed_file",
                      dict(params={"format": "npy"}, content=npy_bytes(CLOUD)[:-64])),
    "npy pickle": (400, "malformed_file", dict(params={"format": "npy"}, content=npy_bytes(
        np.array([{"x": 1.0}] * 20, dtype=object), allow_pickle=True))),
    "xyz words": (400, "malformed_file", dict(params={"format": "xyz"}, content=b"a b c\nd e f\n")),
    "empty body": (400, "malformed_file", dict(params={"format": "ply"}, content=b"")),
    "form without file": (400, "malformed_file", dict(data={"cloud": "1 2 3"},
                                                      files={"other": ("x.xyz", b"1 2 3")})),
    "too many bytes": (413, "too_large", dict(params={"format": "xyz"},
                                              content=b"0" * (MAX_UPLOAD_BYTES + 1))),
    "too many bytes, chunked": (413, "too_large", dict(params={"format": "xyz"}, content=chunks(
        b"0" * (MAX_UPLOAD_BYTES + 1)))),
    "too many points": (413, "too_large", dict(params={"format": "npy"}, content=npy_bytes(
        sphere_cloud(MAX_POINTS + 1)))),
    "unknown format": (415, "unsupported_format", dict(params={"format": "docx"}, content=b"x")),
    "mesh format as cloud": (415, "unsupported_format", dict(params={"format": "obj"},
                                                             content=b"v 0 0 0\n")),
    "no format": (415, "unsupported_format", dict(content=ply_bytes(CLOUD))),
    "unknown file name": (415, "unsupported_format", dict(files={"file": ("c.docx", b"1 2 3")})),
    "broken survey file": (400, "malformed_file", dict(files={"file": ("s.laz", b"LASF")})),
    "NaN": (422, "invalid_input", dict(params={"format": "npy"}, content=npy_bytes(
        np.vstack([CLOUD[:100], [[np.nan, 0.0, 0.0]]])))),
    "inf": (422, "invalid_input", dict(params={"format": "xyz"}, content=xyz_bytes(
        CLOUD[:100]) + b"inf 0 0\n")),
    "15 points": (422, "invalid_input", dict(params={"format": "npy"},
                                             content=npy_bytes(CLOUD[:15]))),
    "all equal": (422, "invalid_input", dict(params={"format": "npy"},
                                             content=npy_bytes(np.ones((50, 3))))),
    "collinear": (422, "invalid_input", dict(params={"format": "npy"},
                                             content=npy_bytes(line(50)))),
}


@pytest.mark.parametrize("case", list(BAD_UPLOADS))
def test_bad_upload_gets_json_error_and_changes_nothing(client, cloud_id, encode_calls, case):
    status, code, kwargs = BAD_UPLOADS[case]
    before, calls_before = state(client), len(encode_calls)
    for path in ("/v1/clouds", "/v1/reconstruct"):
        request = dict(kwargs)
        if path == "/v1/reconstruct" and "params" in request:
            request["params"] = {"input_format": request["params"]["format"], "resolution": 32}
        if "content" in request:
            request.setdefault("headers", {"content-type": "application/octet-stream"})
            if not isinstance(request["content"], bytes):
                request["content"] = chunks(b"0" * (MAX_UPLOAD_BYTES + 1))
        response = client.post(path, **request)
        assert response.status_code == status, (path, response.text)
        body = response.json()
        assert body["status"] == status and body["error"] == code
        assert body["message"] and "Traceback" not in response.text
    assert state(client) == before and len(encode_calls) == calls_before


BAD_MESH_PARAMS = {
    "resolution 0": (422, {"resolution": 0}),
    "resolution 10000": (422, {"resolution": 10000}),
    "resolution abc": (422, {"resolution": "abc"}),
    "region outside": (422, {"region": "100,100,100,101,101,101"}),
    "region not numbers": (422, {"region": "a,b,c,d,e,f"}),
    "region five numbers": (422, {"region": "0,0,0,1,1"}),
    "region inverted": (422, {"region": "12,0,0,8,1,1"}),
    "unknown mesh format": (415, {"format": "fbx"}),
}


@pytest.mark.parametrize("case", list(BAD_MESH_PARAMS))
def test_bad_mesh_parameters(client, cloud_id, case):
    status, params = BAD_MESH_PARAMS[case]
    before = state(client)
    response = client.get(f"/v1/clouds/{cloud_id}/mesh", params={"resolution": 32, **params})
    assert response.status_code == status, response.text
    assert response.json()["status"] == status and response.json()["message"]
    assert state(client) == before


@pytest.mark.parametrize("path", ["", "/mesh"])
def test_unknown_id_is_404_with_upload_again(client, path):
    for cloud_id in ("0" * 64, "not-an-id"):
        response = client.get(f"/v1/clouds/{cloud_id}{path}")
        assert response.status_code == 404
        assert response.json()["error"] == "unknown_cloud"
        assert "upload the cloud again" in response.json()["message"]


BAD_SDF = {
    "unknown id": (404, None, dict(json={"points": [[0, 0, 0]]})),
    "invalid json": (400, "x", dict(content=b"{", headers={"content-type": "application/json"})),
    "NaN query": (422, "x", dict(content=b'{"points": [[NaN, 0, 0]]}',
                                 headers={"content-type": "application/json"})),
    "two coordinates": (422, "x", dict(json={"points": [[0, 0]]})),
    "no points": (422, "x", dict(json={"points": []})),
    "npy no points": (422, "x", dict(content=npy_bytes(np.zeros((0, 3))),
                                     headers={"content-type": "application/octet-stream"})),
    "npy NaN query": (422, "x", dict(content=npy_bytes(np.full((2, 3), np.nan)),
                                     headers={"content-type": "application/octet-stream"})),
    "npy wrong shape": (400, "x", dict(content=npy_bytes(np.zeros((4, 2))),
                                       headers={"content-type": "application/octet-stream"})),
    "npy pickle": (400, "x", dict(content=npy_bytes(np.array([None] * 3, dtype=object), True),
                                  headers={"content-type": "application/octet-stream"})),
    "too many queries": (413, "x", dict(content=npy_bytes(np.zeros((1001, 3))),
                                        headers={"content-type": "application/octet-stream"})),
    "text body": (415, "x", dict(content=b"0 0 0", headers={"content-type": "text/plain"})),
}


@pytest.mark.parametrize("case", list(BAD_SDF))
def test_bad_sdf_requests(client, cloud_id, case):
    status, use_real_id, kwargs = BAD_SDF[case]
    target = cloud_id if use_real_id else "0" * 64
    response = client.post(f"/v1/clouds/{target}/sdf", **kwargs)
    assert response.status_code == status, response.text
    assert response.json()["status"] == status and response.json()["message"]


def test_unknown_route_and_method_are_json(client):
    assert client.get("/v2/nothing").json()["error"] == "not_found"
    response = client.put("/v1/clouds")
    assert response.status_code == 405 and response.json()["error"] == "method_not_allowed"


# -------------------------------------------------------------------- health, metrics, docs

def test_health_and_readiness(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz").json()
    assert ready["status"] == "ready" and ready["cache"]["backend"] == "memory"
    assert ready["model_version"] == client.app.state.engine.model_version


def test_metrics_count_requests_cache_and_stages(client, cloud_id):
    client.get(f"/v1/clouds/{cloud_id}/mesh", params={"resolution": 32})
    client.get(f"/v1/clouds/{'0' * 64}/mesh")
    text = client.get("/metrics").text
    route = "/v1/clouds/{cloud_id}/mesh"
    assert f'surfr_requests_total{{method="GET",route="{route}",status="200"}}' in text
    assert 'surfr_cache_hits_total{operation="mesh"}' in text
    assert 'surfr_cache_misses_total{operation="mesh"}' in text
    assert 'surfr_stage_seconds_count{stage="decode"}' in text
    assert 'surfr_stage_seconds_count{stage="encode"}' in text
    assert "surfr_request_duration_seconds_bucket" in text
    assert "surfr_cache_memory_bytes" in text


def test_openapi_documents_every_endpoint(client):
    spec = client.get("/openapi.json").json()
    assert {"/v1/clouds", "/v1/clouds/{cloud_id}", "/v1/clouds/{cloud_id}/mesh",
            "/v1/clouds/{cloud_id}/sdf", "/v1/reconstruct", "/healthz", "/readyz",
            "/metrics"} <= set(spec["paths"])
    upload_body = spec["paths"]["/v1/clouds"]["post"]["requestBody"]["content"]
    assert {"multipart/form-data", "application/octet-stream"} <= set(upload_body)
    assert client.get("/docs").status_code == 200


# ----------------------------------------------------------------------------- saturation

class GatedEngine:
    """The real engine, except that ``mesh`` waits until the test opens the gate (the one stub
    in this suite: it makes "every slot is busy" deterministic)."""

    def __init__(self, engine):
        self._engine = engine
        self.model_version = engine.model_version
        self.graphs_id, self.precision = engine.graphs_id, engine.precision
        self.values_id = engine.values_id
        self.entered, self.gate = threading.Event(), threading.Event()

    def encode(self, points):
        return self._engine.encode(points)

    def mesh(self, encoding, resolution=128, region=None, **options):
        self.entered.set()
        assert self.gate.wait(timeout=60)
        return self._engine.mesh(encoding, resolution=resolution, region=region, **options)


def test_saturated_service_answers_503_with_retry_after():
    settings = Settings(threads=1, max_concurrent_jobs=1, queue_timeout_s=0, retry_after_s=7)
    app = create_app(settings)
    with TestClient(app) as client:
        gated = GatedEngine(app.state.engine)
        app.dependency_overrides[get_engine] = lambda: gated
        cloud_id = upload(client, npy_bytes(CLOUD), "npy").json()["id"]
        first: dict = {}
        worker = threading.Thread(target=lambda: first.update(response=client.get(
            f"/v1/clouds/{cloud_id}/mesh", params={"resolution": 32})))
        worker.start()
        try:
            assert gated.entered.wait(timeout=60)
            busy = client.get(f"/v1/clouds/{cloud_id}/mesh", params={"resolution": 32})
            assert busy.status_code == 503
            assert busy.headers["retry-after"] == "7"
            assert busy.json()["error"] == "saturated"
            # The event loop is free while the mesh runs in its thread: cheap requests answer.
            assert client.get("/healthz").status_code == 200
            assert client.get(f"/v1/clouds/{cloud_id}").status_code == 200
        finally:
            gated.gate.set()
            worker.join(timeout=120)
        assert first["response"].status_code == 200
        assert "surfr_rejected_busy_total 1.0" in client.get("/metrics").text


def test_a_model_that_fails_its_warm_up_stops_the_service(monkeypatch):
    from surfr.api import app as app_module

    class NoSurfaceEngine(app_module.Engine):
        def warm_up(self) -> float:
            raise ModelIntegrityError("the model finds no surface on a sphere")

    monkeypatch.setattr(app_module, "Engine", NoSurfaceEngine)
    with pytest.raises(ModelIntegrityError, match="no surface"):
        with TestClient(create_app(Settings(threads=1))):
            pass
