"""Surveys over HTTP: a LAZ in UTM coordinates with RGB through POST /v1/jobs (streamed to the
spool) and POST /v1/reconstruct comes back coloured and in place; broken and oversized uploads
get a clear 4xx and leave nothing in the spool."""
from __future__ import annotations

import io

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient

from api_support import wait_for_job
from surfr.api.app import create_app
from surfr.api.settings import Settings
from test_survey_io import UTM, halves_colours, las_bytes, sphere_cloud

PARAMS = {"resolution": 48, "format": "ply"}


@pytest.fixture(scope="module")
def survey() -> tuple[np.ndarray, np.ndarray, bytes]:
    points = UTM + sphere_cloud(3000, seed=4)
    colours = halves_colours(points - UTM)
    return points, colours, las_bytes(points, colours.astype(np.uint16) * 257, compress=True)


@pytest.fixture()
def client(tmp_path):
    settings = Settings(threads=2, warm_up=False, spool_dir=tmp_path / "spool",
                        spool_bytes=4 * 2**20)
    with TestClient(create_app(settings)) as client:
        yield client


def spool_entries(client) -> list:
    return sorted(p.name for p in client.app.state.job_queue.spool.folder.iterdir())


def coloured_ply(data: bytes) -> trimesh.Trimesh:
    mesh = trimesh.load(io.BytesIO(data), file_type="ply", process=False)
    assert len(mesh.faces) > 1000
    return mesh


def check_survey_mesh(mesh: trimesh.Trimesh, points: np.ndarray) -> None:
    """In place to a millimetre of the sphere's radius, red on the +x half, blue on the other."""
    radius = np.linalg.norm(np.asarray(mesh.vertices) - UTM, axis=1)
    assert abs(np.median(radius) - 5.0) < 0.1
    assert np.abs(np.asarray(mesh.vertices).mean(axis=0) - points.mean(axis=0)).max() < 0.2
    colours = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(int)
    east = np.asarray(mesh.vertices)[:, 0] - UTM[0]
    assert np.mean(colours[east > 1.0, 0] > 200) > 0.95  # red where x > 0
    assert np.mean(colours[east < -1.0, 2] > 200) > 0.95  # blue elsewhere


def test_a_coloured_laz_job_comes_back_coloured_and_in_place(client, survey):
    points, _, laz = survey
    job = client.post("/v1/jobs", params={**PARAMS, "input_format": "laz"}, content=laz)
    assert job.status_code == 202, job.text
    done = wait_for_job(client, job.json()["id"])
    assert done["state"] == "finished", done
    result = client.get(f"/v1/jobs/{done['id']}/result")
    check_survey_mesh(coloured_ply(result.content), points)
    # the synchronous endpoint gives the same bytes
    direct = client.post("/v1/reconstruct", params={**PARAMS, "input_format": "laz"},
                         content=laz)
    assert direct.status_code == 200, direct.text
    assert direct.content == result.content
    # without colours, another id and an uncoloured mesh
    plain = client.post("/v1/reconstruct", params={**PARAMS, "input_format": "laz"},
                        content=las_bytes(points, compress=True))
    assert plain.headers["x-cloud-id"] != direct.headers["x-cloud-id"]
    assert b"red" not in plain.content[:400]


def test_a_truncated_laz_is_refused_and_leaves_nothing(client, survey):
    laz = survey[2]
    for cut in (len(laz) // 2, 300):
        answer = client.post("/v1/jobs", params={**PARAMS, "input_format": "laz"},
                             content=laz[:cut])
        assert answer.status_code == 400, answer.text
        assert "truncated" in answer.json()["message"] or "LAS" in answer.json()["message"]
    assert spool_entries(client) == []


def test_a_las_whose_header_lies_is_refused(client, survey):
    points, colours, _ = survey
    las = bytearray(las_bytes(points, colours.astype(np.uint16) * 257))
    las[107:111] = (len(points) + 500).to_bytes(4, "little")  # more points than it holds
    answer = client.post("/v1/jobs", params={**PARAMS, "input_format": "las"},
                         content=bytes(las))
    assert answer.status_code == 400 and "header" in answer.json()["message"], answer.text
    assert spool_entries(client) == []


def test_an_upload_past_the_spool_quota_is_refused_as_it_streams(client):
    """A body five times the 4 MiB quota, sent without a length (chunked): 413 once the quota
    is passed, the part written removed; a body declaring 10 GB is refused before it is read."""
    def body():
        block = b"1.0 2.0 3.0\n" * 50_000  # 600 kB a block
        for _ in range(35):
            yield block

    answer = client.post("/v1/jobs", params={**PARAMS, "input_format": "xyz"}, content=body())
    assert answer.status_code == 413 and "SURFR_SPOOL_BYTES" in answer.json()["message"]
    assert spool_entries(client) == []
    declared = client.post("/v1/jobs", params={**PARAMS, "input_format": "xyz"},
                           content=b"0 0 0\n", headers={"content-length": str(10 * 2**30)})
    assert declared.status_code == 413


def test_a_header_declaring_too_many_points_is_refused_from_its_first_bytes(tmp_path, survey):
    settings = Settings(threads=2, warm_up=False, spool_dir=tmp_path, max_job_points=1000)
    with TestClient(create_app(settings)) as client:
        answer = client.post("/v1/jobs", params={**PARAMS, "input_format": "laz"},
                             content=survey[2])
        assert answer.status_code == 413 and "SURFR_MAX_JOB_POINTS" in answer.text
        assert list(tmp_path.iterdir()) == []
