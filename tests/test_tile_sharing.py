"""The tiles of one scene job shared by every worker on the queue: two real `surfr worker`
processes on a real redis-server both refine tiles of one job, the mesh has the bytes of the
same job run in one process, and a worker killed (SIGKILL) mid-job loses nothing: a helper's
tile goes to another worker, a job whose own worker died is run again by the survivor."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import io

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient
from rq import Worker
from rq.job import Job

from api_support import REPO, RedisServer, npy_bytes, stop_process, wait_for_job, wait_until
from surfr.api.app import create_app
from surfr.api.settings import Settings
from surfr.api.tile_work import TileBoard
from surfr.model.engine import Engine
from surfr.options import DEFAULT_MESH
from surfr.scene.levels import level_bytes, level_from_bytes
from surfr.scene.mesh import refine_tile, scene_meshing
from surfr.scene.tiles import TileFields
from surfr.timing import StageTimer
from test_tiles import scanned_ground

pytestmark = pytest.mark.skipif(RedisServer.binary is None, reason="redis-server is not installed")

PARAMS = {"resolution": 48, "format": "ply", "input_format": "xyz"}
LEASE_S = 2.0
HEARTBEAT_S = 0.5


def start_worker(env: dict, log_path) -> subprocess.Popen:
    log = open(log_path, "wb")
    return subprocess.Popen([sys.executable, "-m", "surfr.cli", "worker"], cwd=REPO, env=env,
                            stdout=log, stderr=subprocess.STDOUT)


def test_a_tile_level_survives_bytes():
    engine = Engine(threads=2)
    tiled = engine.encode(scanned_ground(70_000))
    options = scene_meshing(DEFAULT_MESH)
    tile = tiled.plan.tiles[0]
    level = refine_tile(TileFields(engine, tiled, StageTimer()), tile, 48, options, StageTimer())
    data = level_bytes(level)
    assert len(data) < level.values.nbytes / 4  # mostly one voxel's magnitude: it compresses
    back = level_from_bytes(data, tiled.plan, tile, 48, options)
    assert back.values.dtype == level.values.dtype
    np.testing.assert_array_equal(back.values, level.values)
    np.testing.assert_array_equal(back.first, level.first)
    with pytest.raises(ValueError, match="another grid"):
        level_from_bytes(data, tiled.plan, tiled.plan.tiles[1], 48, options)


def test_a_lost_claim_goes_back_on_the_board():
    server = RedisServer().start()
    try:
        board = TileBoard(server.client(), "a" * 32, 48, 60)
        board.post([(0, 0, 0), (1, 0, 0)])
        assert board.take("w1", lease_s=0.2) == (0, 0, 0)
        assert board.put_back_lost([(0, 0, 0), (1, 0, 0)]) == 0  # claimed, on the board
        time.sleep(0.3)
        assert board.put_back_lost([(0, 0, 0), (1, 0, 0)]) == 1  # the claim ran out
        assert board.take("w2", 5) == (1, 0, 0) and board.take("w2", 5) == (0, 0, 0)
        board.finish((0, 0, 0), "w2", b"level")
        assert board.finished([(0, 0, 0), (1, 0, 0)]) == {(0, 0, 0)}
        assert board.tiles_by_worker() == {"w2": 1}
    finally:
        server.close()


def coloured_xyz(points: np.ndarray) -> bytes:
    """An XYZ cloud with a header line and colour columns: red east of x = 0, blue west."""
    rows = [f"{x!r} {y!r} {z!r} {255 if x > 0 else 0} 0 {0 if x > 0 else 255}"
            for x, y, z in points.tolist()]
    return ("x y z r g b\n" + "\n".join(rows) + "\n").encode()


def test_two_workers_share_a_scene_and_a_killed_one_loses_nothing(tmp_path):
    cloud = coloured_xyz(scanned_ground(70_000))
    settings = Settings(threads=1, warm_up=False, spool_dir=tmp_path / "local")
    with TestClient(create_app(settings)) as local:
        job = local.post("/v1/jobs", params=PARAMS, content=cloud).json()
        done = wait_for_job(local, job["id"])
        assert done["state"] == "finished", done
        one_process = local.get(f"/v1/jobs/{job['id']}/result").content
    assert done["result"]["tiles"]["tiles"] >= 8
    colours = trimesh.load(io.BytesIO(one_process), file_type="ply").visual.vertex_colors
    assert {(255, 0, 0), (0, 0, 255)} <= {tuple(c[:3]) for c in colours.tolist()}

    server = RedisServer().start()
    env = {**os.environ, "SURFR_REDIS_URL": server.url, "SURFR_SPOOL_DIR": str(tmp_path),
           "SURFR_THREADS": "1", "SURFR_WARM_UP": "false", "SURFR_TILE_LEASE_S": str(LEASE_S),
           "SURFR_WORKER_HEARTBEAT_S": str(HEARTBEAT_S)}
    workers = [start_worker(env, tmp_path / f"worker-{i}.log") for i in range(2)]
    redis = server.client()
    try:
        wait_until(lambda: Worker.count(connection=redis) == 2, 60, "two workers")
        remote_settings = Settings(threads=1, warm_up=False, redis_url=server.url,
                                   spool_dir=tmp_path)
        with TestClient(create_app(remote_settings)) as remote:
            job = remote.post("/v1/jobs", params=PARAMS, content=cloud)
            assert job.status_code == 202, job.text
            done = wait_for_job(remote, job.json()["id"])
            logs = "".join(p.read_text() for p in tmp_path.glob("worker-*.log"))
            assert done["state"] == "finished", (done, logs)
            shared = done["progress"]["workers"]
            assert len(shared) == 2 and min(shared.values()) >= 1, shared
            assert sum(shared.values()) == done["progress"]["tiles_total"]
            pieces = done["result"]["pieces_by_worker"]  # extracted and coloured by both
            assert len(pieces) == 2 and min(pieces.values()) >= 1, pieces
            assert remote.get(f"/v1/jobs/{done['id']}/result").content == one_process

            # the same job again; the worker that did not take it is killed mid-job
            job_id = remote.post("/v1/jobs", params=PARAMS, content=cloud).json()["id"]
            wait_until(lambda: (remote.get(f"/v1/jobs/{job_id}").json()["progress"]
                                .get("tiles_done") or 0) >= 2, 60, "two tiles refined")
            owner = Job.fetch(job_id, connection=redis).worker_name
            helper = next(w for w in Worker.all(connection=redis) if w.name != owner)
            os.kill(helper.pid, signal.SIGKILL)
            done = wait_for_job(remote, job_id)
            assert done["state"] == "finished", done
            assert remote.get(f"/v1/jobs/{job_id}/result").content == one_process
            logs = "".join(p.read_text() for p in tmp_path.glob("worker-*.log"))
            assert "lost by its worker: back on the board" in logs  # it died holding a tile

            # a fresh worker joins; the job's own worker is killed mid-job: RQ runs the job
            # again on the survivor (its heartbeat stopped), which keeps the tiles refined
            known = {w.name for w in Worker.all(connection=redis)}
            workers.append(start_worker(env, tmp_path / "worker-2.log"))
            wait_until(lambda: {w.name for w in Worker.all(connection=redis)} - known, 60,
                       "a third worker")
            job_id = remote.post("/v1/jobs", params=PARAMS, content=cloud).json()["id"]
            wait_until(lambda: (remote.get(f"/v1/jobs/{job_id}").json()["progress"]
                                .get("tiles_done") or 0) >= 2, 60, "two tiles refined")
            owner = Job.fetch(job_id, connection=redis).worker_name
            os.kill(next(w.pid for w in Worker.all(connection=redis) if w.name == owner),
                    signal.SIGKILL)
            done = wait_for_job(remote, job_id)
            assert done["state"] == "finished", done
            assert Job.fetch(job_id, connection=redis).worker_name != owner
            assert Job.fetch(job_id, connection=redis).retries_left == Settings().job_retries - 1
            assert remote.get(f"/v1/jobs/{job_id}/result").content == one_process
    finally:
        for process in workers:
            stop_process(process)
        server.close()


def test_redis_killed_mid_job_fails_cleanly_and_serves_no_half_result(tmp_path):
    server = RedisServer().start()
    env = {**os.environ, "SURFR_REDIS_URL": server.url, "SURFR_SPOOL_DIR": str(tmp_path),
           "SURFR_THREADS": "1", "SURFR_WARM_UP": "false"}
    worker = start_worker(env, tmp_path / "worker.log")
    try:
        wait_until(lambda: Worker.count(connection=server.client()) == 1, 60, "the worker")
        settings = Settings(threads=1, warm_up=False, redis_url=server.url, spool_dir=tmp_path,
                            redis_timeout_s=0.5)
        with TestClient(create_app(settings)) as client:
            job_id = client.post("/v1/jobs", params={**PARAMS, "input_format": "npy"},
                                 content=npy_bytes(scanned_ground(70_000))).json()["id"]
            wait_until(lambda: (client.get(f"/v1/jobs/{job_id}").json()["progress"]
                                .get("tiles_done") or 0) >= 1, 60, "a tile refined")
            server._process.kill()  # Redis dies mid-job, its memory with it
            server._process.wait()
            down = client.get(f"/v1/jobs/{job_id}")
            assert down.status_code == 503 and down.headers.get("retry-after"), down.text
            server.start()  # back, empty
            gone = client.get(f"/v1/jobs/{job_id}")
            assert gone.status_code == 404 and gone.json()["error"] == "unknown_job"
            assert client.get(f"/v1/jobs/{job_id}/result").status_code == 404
            # the worker drops the job and its files (no half result anywhere), and never
            # writes the job back into the Redis that forgot it
            wait_until(lambda: not (tmp_path / job_id).exists(), 60, "the lost job dropped")
            assert client.get(f"/v1/jobs/{job_id}").status_code == 404
            assert not server.client().keys(f"rq:job:{job_id}*")
            # and goes on taking jobs from the new Redis
            again = client.post("/v1/jobs", params={**PARAMS, "input_format": "npy"},
                                content=npy_bytes(scanned_ground(4_000))).json()["id"]
            assert wait_for_job(client, again)["state"] == "finished"
    finally:
        stop_process(worker)
        server.close()
