"""/v1/jobs: a reconstruction as a job, in-process (no Redis) through the TestClient, and on a
real redis-server with a real `surfr worker` process; the bytes are /v1/reconstruct's."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from rq.job import Job

from api_support import (REPO, RedisServer, npy_bytes, ply_bytes, sphere_cloud, stop_process,
                         wait_for_job, wait_until)
from surfr import cancellation
from surfr.api.app import create_app
from surfr.api.errors import Saturated
from surfr.api.settings import Settings
from surfr.api.spool import Spool
from surfr.model.engine import Engine
from surfr.options import DEFAULT_TILES

PARAMS = {"resolution": 32, "format": "ply"}


@pytest.fixture(scope="module")
def spool_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("spool")


@pytest.fixture(scope="module")
def client(spool_dir):
    settings = Settings(threads=2, warm_up=False, spool_dir=spool_dir)
    with TestClient(create_app(settings)) as client:
        yield client


def direct_type(client) -> str:
    from surfr.io.formats import MESH_MEDIA_TYPES

    return MESH_MEDIA_TYPES["ply"]


def submit(client, data: bytes, **params):
    return client.post("/v1/jobs", params={**PARAMS, "input_format": "ply", **params},
                       content=data)


def test_a_job_gives_the_bytes_of_reconstruct(client):
    data = ply_bytes(sphere_cloud(2000, seed=11))
    answer = submit(client, data)
    assert answer.status_code == 202, answer.text
    job = answer.json()
    assert answer.headers["location"] == f"/v1/jobs/{job['id']}"
    assert job["state"] in ("queued", "running") and job["parameters"]["resolution"] == 32
    done = wait_for_job(client, job["id"])
    assert done["state"] == "finished" and done["progress"]["stage"] == "done", done
    assert done["error"] is None and done["result"]["faces"] > 100
    result = client.get(f"/v1/jobs/{job['id']}/result")
    assert result.status_code == 200 and result.headers["content-type"] == direct_type(client)
    direct = client.post("/v1/reconstruct", params={**PARAMS, "input_format": "ply"},
                         content=data)
    assert direct.status_code == 200
    assert result.content == direct.content
    assert result.headers["etag"] == direct.headers["etag"]
    assert result.headers["x-cloud-id"] == direct.headers["x-cloud-id"] == done["cloud_id"]


def test_a_voxel_size_job_meshes_at_that_voxel_with_the_bytes_of_get_mesh(client):
    """``voxel`` instead of ``resolution``: resolved once the cloud is encoded, the bytes and
    ETag of ``GET /v1/clouds/{id}/mesh?voxel=``, the resolution in the result; a voxel no
    resolution fits fails the job with the sync endpoint's 422."""
    cloud = sphere_cloud(2000, seed=12)
    data = ply_bytes(cloud)
    voxel = float(np.max(cloud.max(axis=0) - cloud.min(axis=0))) / 40
    job = submit(client, data, voxel=voxel).json()
    assert job["parameters"]["voxel"] == voxel
    done = wait_for_job(client, job["id"])
    assert done["state"] == "finished" and done["result"]["resolution"] == 40, done
    result = client.get(f"/v1/jobs/{job['id']}/result")
    assert result.headers["content-disposition"].endswith('-40.ply"')
    cloud_id = client.post("/v1/clouds", files={"file": ("sphere.ply", data)}).json()["id"]
    direct = client.get(f"/v1/clouds/{cloud_id}/mesh", params={"voxel": voxel, "format": "ply"})
    assert direct.status_code == 200 and len(direct.content) > 1000
    assert result.content == direct.content and result.headers["etag"] == direct.headers["etag"]
    too_fine = wait_for_job(client, submit(client, data, voxel=voxel / 200).json()["id"])
    assert too_fine["state"] == "failed" and too_fine["error"]["status"] == 422
    assert "choose one between" in too_fine["error"]["message"]
    assert submit(client, data, voxel=-1).status_code == 422


class GatedEngine:
    """The engine, but a mesh waits for ``gate`` (checking for cancellation meanwhile)."""

    def __init__(self, engine: Engine):
        self.engine, self.gate, self.entered = engine, threading.Event(), threading.Event()

    def __getattr__(self, name):
        return getattr(self.engine, name)

    def mesh(self, *args, **kwargs):
        self.entered.set()
        check = cancellation.current_check()
        while not self.gate.wait(0.01):
            check(1)
        return self.engine.mesh(*args, **kwargs)


def test_result_before_done_is_409_and_cancel_stops_queued_and_running_jobs(client):
    queue = client.app.state.job_queue
    gated = GatedEngine(queue.engine)
    queue.engine = gated
    try:
        running = submit(client, ply_bytes(sphere_cloud(2000, seed=12))).json()["id"]
        assert gated.entered.wait(30)
        body = client.get(f"/v1/jobs/{running}").json()
        assert body["state"] == "running" and body["progress"]["stage"] == "meshing"
        early = client.get(f"/v1/jobs/{running}/result")
        assert early.status_code == 409 and early.json()["error"] == "job_not_finished"
        queued = submit(client, ply_bytes(sphere_cloud(2000, seed=13))).json()["id"]
        assert client.get(f"/v1/jobs/{queued}").json()["state"] == "queued"
        assert "surfr_jobs_waiting 1.0" in client.get("/metrics").text
        cancelled = client.delete(f"/v1/jobs/{queued}")
        assert cancelled.status_code == 200 and cancelled.json()["state"] == "cancelled"
        assert client.delete(f"/v1/jobs/{running}").status_code == 200
        assert wait_for_job(client, running)["state"] == "cancelled"
        assert client.get(f"/v1/jobs/{queued}/result").status_code == 409
    finally:
        queue.engine = gated.engine
        gated.gate.set()
    assert client.delete(f"/v1/jobs/{running}").status_code == 204  # ended: removed
    assert client.get(f"/v1/jobs/{running}").status_code == 404


@pytest.mark.parametrize("path", ["/v1/jobs/{}", "/v1/jobs/{}/result"])
@pytest.mark.parametrize("job_id", ["0" * 32, "not-an-id", "../etc"])
def test_unknown_job_is_404(client, path, job_id):
    answer = client.get(path.format(job_id))
    assert answer.status_code == 404 and answer.json()["error"] in ("unknown_job", "not_found")
    assert client.delete(f"/v1/jobs/{'1' * 32}").json()["error"] == "unknown_job"


@pytest.mark.parametrize("body, params", [
    (ply_bytes(sphere_cloud(200))[:-7], {}),                          # truncated: 400
    (ply_bytes(sphere_cloud(10)), {}),                                # 10 points: 422
    (ply_bytes(sphere_cloud(200)), {"input_format": "las"}),          # 415
    (ply_bytes(sphere_cloud(200)), {"format": "fbx"}),                # 415
    (ply_bytes(sphere_cloud(200)), {"resolution": 8}),                # 422 parameters
    (ply_bytes(sphere_cloud(200)), {"region": "1,2,3"}),              # 422 not a box
])
def test_bad_input_gets_the_error_of_reconstruct(client, body, params):
    query = {**PARAMS, "input_format": "ply", **params}
    direct = client.post("/v1/reconstruct", params=query, content=body)
    job = client.post("/v1/jobs", params=query, content=body)
    assert 400 <= direct.status_code < 500
    assert (job.status_code, job.json()) == (direct.status_code, direct.json())


def test_a_failed_job_reports_the_error_body_of_reconstruct(client):
    data = ply_bytes(sphere_cloud(2000, seed=14))
    query = {**PARAMS, "input_format": "ply", "region": "100,100,100,101,101,101"}
    direct = client.post("/v1/reconstruct", params=query, content=data)
    job = client.post("/v1/jobs", params=query, content=data).json()
    done = wait_for_job(client, job["id"])
    assert done["state"] == "failed" and direct.status_code == 422
    assert done["error"] == direct.json()
    assert client.get(f"/v1/jobs/{job['id']}/result").status_code == 409


def test_a_tiled_cloud_reports_its_tiles(client):
    queue = client.app.state.job_queue
    engine = queue.engine
    queue.engine = Engine(threads=2, tiles=DEFAULT_TILES.replace(tile_above_points=1000,
                                                                  target_model_spacing=0.09))
    try:
        rng = np.random.default_rng(0)
        xy = rng.uniform(-1.5, 1.5, (3000, 2))
        ground = np.column_stack([xy, 0.05 * np.sin(3 * xy[:, 0])])
        job = client.post("/v1/jobs", params={**PARAMS, "input_format": "npy"},
                          content=npy_bytes(ground)).json()
        done = wait_for_job(client, job["id"])
    finally:
        queue.engine = engine
    assert done["state"] == "finished", done
    progress = done["progress"]
    assert progress["tiles_total"] > 4 and progress["tiles_done"] == progress["tiles_total"]
    assert progress["eta_s"] == 0.0 and done["result"]["tiles"]["tiles"] > 4


def test_with_keys_a_job_is_seen_only_by_the_key_that_submitted_it(tmp_path):
    settings = Settings(threads=2, warm_up=False, spool_dir=tmp_path, api_keys="alice,bob")
    with TestClient(create_app(settings)) as client:
        job = client.post("/v1/jobs", params={**PARAMS, "input_format": "ply"},
                          content=ply_bytes(sphere_cloud(2000, seed=17)),
                          headers={"X-API-Key": "alice"}).json()["id"]
        for path in (f"/v1/jobs/{job}", f"/v1/jobs/{job}/result"):
            answer = client.get(path, headers={"X-API-Key": "bob"})
            assert answer.status_code == 404 and answer.json()["error"] == "unknown_job"
        assert client.get(f"/v1/jobs/{job}").status_code == 401
        assert client.get(f"/v1/jobs/{job}", headers={"X-API-Key": "alice"}).status_code == 200


def test_the_spool_refuses_past_its_quota_and_sweeps_expired_entries(tmp_path):
    spool = Spool(tmp_path, max_bytes=60_000, result_ttl_s=10, stale_s=100, retry_after_s=5)
    spool.put_cloud("a" * 32, np.zeros((2000, 3)))
    with pytest.raises(Saturated):
        spool.put_cloud("b" * 32, np.zeros((2000, 3)))
    spool.put_result("a" * 32, "ply", b"mesh")
    spool.end("a" * 32)  # the cloud goes, the mesh stays for its time to live
    spool.put_cloud("b" * 32, np.zeros((2000, 3)))
    assert spool.result("a" * 32, "ply") is not None
    assert spool.sweep(time.time() + 5) == 0
    assert spool.sweep(time.time() + 50) == 1 and spool.result("a" * 32, "ply") is None
    assert spool.sweep(time.time() + 500) == 1  # never ended (a worker lost): stale
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(RedisServer.binary is None, reason="redis-server is not installed")
def test_a_job_runs_on_a_real_worker_with_the_bytes_of_the_in_process_one(client, tmp_path):
    data = ply_bytes(sphere_cloud(2000, seed=15))
    local = wait_for_job(client, submit(client, data).json()["id"])
    local_bytes = client.get(f"/v1/jobs/{local['id']}/result").content
    server = RedisServer().start()
    env = {**os.environ, "SURFR_REDIS_URL": server.url, "SURFR_SPOOL_DIR": str(tmp_path),
           "SURFR_THREADS": "2", "SURFR_WARM_UP": "false"}
    log = open(tmp_path / "worker.log", "wb")
    worker = subprocess.Popen([sys.executable, "-m", "surfr.cli", "worker"], cwd=REPO, env=env,
                              stdout=log, stderr=subprocess.STDOUT)
    try:
        settings = Settings(threads=2, warm_up=False, redis_url=server.url, spool_dir=tmp_path)
        with TestClient(create_app(settings)) as remote:
            job = submit(remote, data)
            assert job.status_code == 202, job.text
            done = wait_for_job(remote, job.json()["id"], timeout_s=90)
            assert done["state"] == "finished", (done, (tmp_path / "worker.log").read_text())
            result = remote.get(f"/v1/jobs/{done['id']}/result")
            assert result.status_code == 200 and result.content == local_bytes
            # a job failing on its own fails once: retries are for a worker that died
            failing = remote.post("/v1/jobs", content=data, params={
                **PARAMS, "input_format": "ply", "region": "100,100,100,101,101,101"}).json()
            failed = wait_for_job(remote, failing["id"], timeout_s=60)
            assert failed["state"] == "failed" and failed["error"]["status"] == 422, failed
            assert Job.fetch(failing["id"], connection=server.client()).retries_left == 0
            # a running job on the worker is stopped by DELETE
            slow = submit(remote, ply_bytes(sphere_cloud(3000, seed=16)), resolution=384)
            slow_id = slow.json()["id"]
            wait_until(lambda: remote.get(f"/v1/jobs/{slow_id}").json()["state"] == "running",
                       30, "the slow job")
            assert remote.delete(f"/v1/jobs/{slow_id}").status_code == 200
            assert wait_for_job(remote, slow_id, timeout_s=30)["state"] == "cancelled"
            assert remote.get("/v1/jobs/" + "2" * 32).status_code == 404
            assert "surfr_jobs_waiting 0.0" in remote.get("/metrics").text
    finally:
        stop_process(worker)
        log.close()
        server.close()
