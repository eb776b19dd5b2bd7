"""Fuzz every operation of the API from its own OpenAPI schema: no input may give a 5xx.

For each documented operation, hypothesis builds a request from the schema: half the examples
start from a valid request (integers within their bounds, strings from the parameter's ``enum``
or ``examples``, a small valid cloud in a documented body type, the format parameter matching
it) and then each part is replaced, with probability 1/8, by something else (out of range, of
the wrong type, random text, random or corrupted bytes, an undocumented content type). Every
answer must be below 500, every error a JSON ErrorBody without a traceback, and the valid
requests must reach the engine (some 2xx per operation that can succeed). Limits are small so
413 is reachable and valid work stays cheap; ``derandomize`` keeps the run reproducible and
bounded (about 170 requests).
"""
from __future__ import annotations

import collections
import json
import string
import time
from urllib.parse import quote

import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from api_support import npy_bytes, ply_bytes, sphere_cloud, xyz_bytes
from surfr.api.app import create_app
from surfr.api.settings import Settings
from surfr.io.formats import CLOUD_FORMATS

APP = create_app(Settings(threads=1, max_points=64, max_upload_bytes=8192, max_queries=64,
                          queue_timeout_s=60))
SPEC = APP.openapi()
OPERATIONS = [(path, method) for path, item in SPEC["paths"].items() for method in item]
EXAMPLES_PER_OPERATION = 20
JUNK = st.text(string.printable, max_size=12)
WRITERS = {"ply": ply_bytes, "npy": npy_bytes, "xyz": xyz_bytes, "pts": xyz_bytes}


@pytest.fixture(scope="module")
def client():
    with TestClient(APP, raise_server_exceptions=False) as client:
        yield client


@pytest.fixture
def cloud_id(client) -> str:
    """A cached cloud (uploaded again before each operation: the DELETE fuzz removes it)."""
    cloud = sphere_cloud(40, radius=1.0, centre=(0, 0, 0), seed=5)
    response = client.post("/v1/clouds", params={"format": "npy"}, content=npy_bytes(cloud),
                           headers={"content-type": "application/octet-stream"})
    assert response.status_code == 201, response.text
    return response.json()["id"]


@pytest.fixture
def job_id(client, cloud_id) -> str:
    """A finished job (submitted again before each operation: the DELETE fuzz removes it)."""
    cloud = sphere_cloud(40, radius=1.0, centre=(0, 0, 0), seed=5)
    response = client.post("/v1/jobs", params={"input_format": "npy", "resolution": 32},
                           content=npy_bytes(cloud))
    assert response.status_code == 202, response.text
    job = response.json()["id"]
    for _ in range(600):
        if client.get(f"/v1/jobs/{job}").json()["state"] not in ("queued", "running"):
            break
        time.sleep(0.05)
    return job


@st.composite
def cloud_file(draw, valid: bool) -> tuple[bytes, str]:
    """A small cloud file and its format; unless ``valid``, maybe truncated or corrupted."""
    fmt = draw(st.sampled_from(CLOUD_FORMATS))
    # a valid cloud lies inside the schema's example region, so that region can be meshed
    radius = draw(st.floats(1e-3, 0.45) if valid else st.floats(1e-3, 1e3))
    cloud = sphere_cloud(draw(st.integers(16, 60)), radius=radius,
                         centre=(0.0, 0.0, 0.0), seed=draw(st.integers(0, 9)))
    data = WRITERS[fmt](cloud)
    damage = "none" if valid else draw(st.sampled_from(["none", "truncate", "flip", "random"]))
    if damage == "truncate":
        data = data[:draw(st.integers(0, len(data)))]
    elif damage == "flip":
        at = draw(st.integers(0, len(data) - 1))
        data = data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1:]
    elif damage == "random":
        data = draw(st.binary(max_size=512) | st.binary(min_size=8193, max_size=9000))
    return data, fmt


def valid_value(schema: dict, name: str, cloud_id: str, job_id: str) -> st.SearchStrategy:
    options = [schema] + schema.get("anyOf", [])
    if name == "cloud_id":
        return st.just(cloud_id)
    if name == "job_id":
        return st.just(job_id)
    if any(option.get("type") == "integer" for option in options):
        low = next(o["minimum"] for o in options if "minimum" in o)
        return st.integers(low, low + 8)  # the cheap end of the range
    if any(option.get("type") == "boolean" for option in options):
        return st.booleans()
    choices = [v for option in options for v in option.get("enum", []) + option.get("examples", [])]
    nullable = any(option.get("type") == "null" for option in options)
    return st.sampled_from(choices + ([None] if nullable else []))


def any_value(schema: dict, name: str) -> st.SearchStrategy:
    if name == "cloud_id":
        return st.just("0" * 64) | JUNK
    return st.integers() | st.floats() | JUNK | st.none()


@st.composite
def requests(draw, path: str, method: str, cloud_id: str, job_id: str) -> dict:
    operation = SPEC["paths"][path][method]
    valid = draw(st.booleans())

    def keep() -> bool:  # keep this valid part, or replace it (1 in 16: an operation with many
        return valid and draw(st.integers(0, 15)) > 0  # parameters still has whole valid requests)

    body_types = list(operation.get("requestBody", {}).get("content", {}))
    body = draw(cloud_file(valid=keep())) if body_types else None
    url, params = path, {}
    for parameter in operation.get("parameters", []):
        schema, name = parameter["schema"], parameter["name"]
        value = draw(valid_value(schema, name, cloud_id, job_id) if keep()
                     else any_value(schema, name))
        if body and schema.get("enum") == list(CLOUD_FORMATS) and keep():
            value = body[1]  # the cloud-format parameter says what the body is
        if parameter["in"] == "path":
            url = url.replace("{" + name + "}", quote(str(value), safe="") or "x")
        elif value is not None:
            params[name] = value
    request: dict = {"method": method.upper(), "url": url, "params": params}
    if body_types:
        content_type = draw(st.sampled_from(body_types) if keep() else
                            st.sampled_from(body_types + ["text/plain"]))
        data, fmt = body
        if content_type == "multipart/form-data":
            name = f"cloud.{fmt}" if keep() else draw(st.sampled_from(
                ["c", "c.glb", "c.docx", f"c.{fmt}"]))
            request["files"] = {"file" if keep() else draw(JUNK): (name, data)}
        else:
            if content_type == "application/json":
                # Encoded here: httpx refuses NaN, which is exactly what a client may send.
                data = json.dumps(draw(query_points(valid=keep()))).encode()
            request["content"] = data
            request["headers"] = {"content-type": content_type}
    return request


@st.composite
def query_points(draw, valid: bool):
    if valid:
        coordinate = st.floats(-2, 2)
        return {"points": draw(st.lists(st.tuples(coordinate, coordinate, coordinate),
                                        min_size=1, max_size=64))}
    leaf = st.none() | st.booleans() | st.floats() | st.text(max_size=8)
    anything = st.recursive(leaf, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.text(max_size=8), inner, max_size=3), max_leaves=20)
    points = st.lists(st.lists(st.floats(), min_size=2, max_size=4), max_size=80)
    return draw(anything | st.fixed_dictionaries({"points": points}))


@pytest.mark.parametrize("path, method", OPERATIONS, ids=[f"{m} {p}" for p, m in OPERATIONS])
def test_no_server_errors(client, cloud_id, job_id, path, method):
    statuses: collections.Counter = collections.Counter()

    @settings(max_examples=EXAMPLES_PER_OPERATION, deadline=None, derandomize=True,
              database=None, suppress_health_check=list(HealthCheck))
    @given(data=st.data())
    def fuzz(data):
        request = data.draw(requests(path, method, cloud_id, job_id))
        response = client.request(**request)
        statuses[response.status_code] += 1
        assert response.status_code < 500, (request, response.text)
        assert "Traceback" not in response.text
        if response.status_code >= 400:
            body = response.json()
            assert body["status"] == response.status_code and body["error"] and body["message"]

    fuzz()
    assert sum(n for status, n in statuses.items() if status < 300) > 0, statuses
