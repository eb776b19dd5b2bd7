"""Fuzz the cloud parsers (PLY ascii and binary, XYZ, PTS, NPY) with hypothesis: whatever the
bytes, ``read_cloud`` returns a float64 [P, 3] array or raises the project's InputError, never
anything else (MemoryError, IndexError, numpy's own errors); and through the API such a file
never gets a 500.

Files start valid and are then damaged the way hostile or broken clients damage them: cut,
bytes flipped or inserted, lines repeated, and header fields (PLY vertex count and property
types, NPY shape and dtype) replaced by extreme values. ``derandomize`` keeps runs reproducible.
"""
from __future__ import annotations

import re

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from api_support import npy_bytes, ply_bytes, xyz_bytes
from surfr.api.app import create_app
from surfr.api.settings import Settings
from surfr.errors import InputError
from surfr.io.formats import CLOUD_FORMATS, read_cloud

EXTREME_COUNTS = st.sampled_from([0, 1, 15, 2**31 - 1, 2**31, 2**32 + 3, 2**40, 2**63 - 1,
                                  10**30, -1])
PLY_TYPES = st.sampled_from(["float", "double", "uchar", "int", "list uchar int", "float128",
                             "", "float x"])
NPY_DESCR = st.sampled_from(["<f8", ">f4", "<i2", "|u1", "|b1", "<c16", "|O", "<U3", "<f2",
                             "[('x', '<f4')]", "bogus"])


@st.composite
def cloud_bytes(draw) -> tuple[bytes, str]:
    fmt = draw(st.sampled_from(CLOUD_FORMATS + ("ply-ascii",)))
    count = draw(st.integers(1, 40))
    points = np.random.default_rng(draw(st.integers(0, 99))).normal(size=(count, 3))
    if fmt == "ply":
        data = ply_bytes(points)
    elif fmt == "ply-ascii":
        fmt, data = "ply", ply_bytes(points, ascii=True)
    elif fmt == "npy":
        data = npy_bytes(points.astype(draw(st.sampled_from([np.float32, np.float64]))))
    else:
        data = (f"{count}\n".encode() if fmt == "pts" else b"") + xyz_bytes(points)
    return draw(damaged(data, fmt)), fmt


@st.composite
def damaged(draw, data: bytes, fmt: str) -> bytes:
    for _ in range(draw(st.integers(0, 3))):
        damage = draw(st.sampled_from(["cut", "flip", "insert", "repeat", "header"]))
        if damage == "cut" and data:
            data = data[:draw(st.integers(0, len(data)))]
        elif damage == "flip" and data:
            at = draw(st.integers(0, len(data) - 1))
            data = data[:at] + bytes([data[at] ^ draw(st.integers(1, 255))]) + data[at + 1:]
        elif damage == "insert":
            at = draw(st.integers(0, len(data)))
            data = data[:at] + draw(st.binary(min_size=1, max_size=16)) + data[at:]
        elif damage == "repeat":
            lines = data.split(b"\n")
            at = draw(st.integers(0, len(lines) - 1))
            data = b"\n".join(lines[:at + 1] + lines[at:at + 1] * draw(st.integers(1, 5))
                              + lines[at + 1:])
        elif damage == "header" and fmt == "ply":
            data = re.sub(rb"element vertex \d+",
                          f"element vertex {draw(EXTREME_COUNTS)}".encode(), data, count=1)
            data = re.sub(rb"property float (\w)",
                          lambda m: f"property {draw(PLY_TYPES)} ".encode() + m.group(1), data,
                          count=1)
        elif damage == "header" and fmt == "npy":
            data = re.sub(rb"'shape': \(\d+, \d+\)",
                          f"'shape': ({draw(EXTREME_COUNTS)}, {draw(EXTREME_COUNTS)})".encode(),
                          data, count=1)
            data = re.sub(rb"'descr': '[^']*'", f"'descr': '{draw(NPY_DESCR)}'".encode(), data,
                          count=1)
    return data


@settings(max_examples=600, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
@given(cloud_bytes(), st.sampled_from([None, 64]))
def test_parsers_return_points_or_raise_input_error(case, max_points):
    data, fmt = case
    try:
        points = read_cloud(data, fmt, max_points)
    except InputError:
        return
    assert points.dtype == np.float64 and points.ndim == 2 and points.shape[1] == 3
    assert points.flags.c_contiguous
    if max_points is not None:
        assert len(points) <= max_points


@pytest.fixture(scope="module")
def client():
    app = create_app(Settings(threads=1, max_points=64, max_upload_bytes=16384,
                              queue_timeout_s=60))
    with TestClient(app, raise_server_exceptions=False) as client:
        yield client


def test_damaged_files_never_get_a_500_through_the_api(client):
    statuses: dict[int, int] = {}

    @settings(max_examples=60, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(case=cloud_bytes(), multipart=st.booleans())
    def fuzz(case, multipart):
        data, fmt = case
        if multipart:
            response = client.post("/v1/clouds", files={"file": (f"cloud.{fmt}", data)})
        else:
            response = client.post("/v1/clouds", params={"format": fmt}, content=data,
                                   headers={"content-type": "application/octet-stream"})
        statuses[response.status_code] = statuses.get(response.status_code, 0) + 1
        assert response.status_code in (201, 400, 413, 422), response.text
        if response.status_code != 201:
            assert response.json()["error"] and "Traceback" not in response.text

    fuzz()
    assert statuses.get(201, 0) > 0 and statuses.get(400, 0) > 0, statuses
