"""RQ, Dramatiq and Celery on one real ``redis-server`` with one real worker process each: what
a job costs before it does any work.

    python -m bench.queues --jobs 100

Per library: the worker's start-up (its process started until it takes a first job), the
enqueue→start latency of jobs sent one at a time to an idle worker (median and 95th percentile),
and the per-job overhead of a burst of ``--jobs`` no-op jobs drained by the one worker (drain
time / jobs). Each job records the time it started in Redis; nothing is timed inside a library.
``rq`` is RQ's SimpleWorker (jobs in the worker process), ``rq-fork`` its default Worker (a
forked process per job). Last, the SurfR engine's load and warm-up (what a process that cannot
keep the engine between jobs pays for each), and small jobs through the SurfR API against
``POST /v1/reconstruct``, on a ``surfr worker`` and in process (:func:`surfr_jobs`).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import redis

log = logging.getLogger("bench.queues")

REPO = Path(__file__).resolve().parents[1]
STARTS = "bench:queues:starts"
URL_ENV = "BENCH_QUEUES_REDIS_URL"


def record_start(sent_at: float) -> None:
    """The job: push (sent, started) to Redis."""
    started = time.time()
    client = redis.Redis.from_url(os.environ[URL_ENV])
    client.rpush(STARTS, json.dumps([sent_at, started]))
    client.close()


# Each library's task object, made only when that library is benchmarked.
def dramatiq_actor():
    import dramatiq
    from dramatiq.brokers.redis import RedisBroker

    dramatiq.set_broker(RedisBroker(url=os.environ[URL_ENV]))
    return dramatiq.actor(record_start, max_retries=0, queue_name="bench")


def celery_app():
    from celery import Celery

    app = Celery("bench.queues", broker=os.environ[URL_ENV])
    app.conf.update(task_ignore_result=True, worker_prefetch_multiplier=1,
                    broker_connection_retry_on_startup=True)
    app.task(name="record_start")(record_start)
    return app


if os.environ.get("BENCH_QUEUES_LIB") == "dramatiq":
    actor = dramatiq_actor()
elif os.environ.get("BENCH_QUEUES_LIB") == "celery":
    celery = celery_app()


def worker_command(lib: str) -> list[str]:
    python = sys.executable
    return {
        "rq": [python, "-m", "rq.cli", "worker", "--url", os.environ[URL_ENV], "bench",
               "--worker-class", "rq.worker.SimpleWorker"],
        "rq-fork": [python, "-m", "rq.cli", "worker", "--url", os.environ[URL_ENV], "bench"],
        "dramatiq": [python, "-m", "dramatiq", "bench.queues", "--processes", "1",
                     "--threads", "1", "--queues", "bench"],
        "celery": [python, "-m", "celery", "-A", "bench.queues:celery", "worker", "--pool",
                   "solo", "--concurrency", "1", "--loglevel", "WARNING"],
    }[lib]


def enqueuer(lib: str):
    """A function sending one job (its argument: the time it is sent)."""
    if lib.startswith("rq"):
        from rq import Queue

        queue = Queue("bench", connection=redis.Redis.from_url(os.environ[URL_ENV]))
        return lambda: queue.enqueue(record_start, time.time(), result_ttl=0)
    if lib == "dramatiq":
        return lambda: actor.send(time.time())
    return lambda: celery.send_task("record_start", args=(time.time(),))


def wait_for_starts(client: redis.Redis, count: int, timeout_s: float = 120) -> None:
    deadline = time.monotonic() + timeout_s
    while client.llen(STARTS) < count:
        if time.monotonic() > deadline:
            raise TimeoutError(f"{client.llen(STARTS)} of {count} jobs started")
        time.sleep(0.002)


def measure(lib: str, jobs: int, single: int) -> dict[str, float]:
    client = redis.Redis.from_url(os.environ[URL_ENV])
    client.flushdb()
    send = enqueuer(lib)
    started = time.monotonic()
    worker = subprocess.Popen(worker_command(lib), cwd=REPO, env=dict(os.environ),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        send()
        wait_for_starts(client, 1)
        start_up = time.monotonic() - started
        latencies = []
        for i in range(single):
            send()
            wait_for_starts(client, 2 + i)
            sent, began = json.loads(client.lindex(STARTS, -1))
            latencies.append(began - sent)
            time.sleep(0.05)  # the worker is idle again, blocked on its queue
        before = client.llen(STARTS)
        burst = time.monotonic()
        for _ in range(jobs):
            send()
        enqueue_s = time.monotonic() - burst
        wait_for_starts(client, before + jobs)
        drain_s = time.monotonic() - burst
    finally:
        worker.terminate()
        try:
            worker.wait(timeout=10)
        except subprocess.TimeoutExpired:  # RQ's forking worker waits on a warm shutdown
            worker.kill()
            worker.wait()
    latencies_ms = np.array(latencies) * 1000
    return {"worker_start_s": round(start_up, 2),
            "latency_median_ms": round(float(np.median(latencies_ms)), 1),
            "latency_p95_ms": round(float(np.percentile(latencies_ms, 95)), 1),
            "enqueue_ms": round(enqueue_s / jobs * 1000, 2),
            "per_job_ms": round(drain_s / jobs * 1000, 1)}


def engine_start() -> dict[str, float]:
    """What a worker that forks a fresh process per job would pay per job: loading the graphs
    (hash-checked) and the warm-up sphere."""
    from surfr.model.engine import Engine

    start = time.perf_counter()
    engine = Engine(threads=2)
    loaded = time.perf_counter() - start
    return {"load_s": round(loaded, 2), "warm_up_s": round(engine.warm_up(), 2)}


def surfr_jobs(redis_url: str, count: int = 5) -> dict[str, float]:
    """Medians over ``count`` fresh 2,000-point spheres at resolution 32: POST /v1/jobs until
    GET says finished (polled every 10 ms), through a `surfr worker` process on Redis and in
    process, against POST /v1/reconstruct in the same app."""
    import io

    from fastapi.testclient import TestClient

    from surfr.api.app import create_app
    from surfr.api.settings import Settings

    def cloud(seed: int) -> bytes:
        directions = np.random.default_rng(seed).normal(size=(2000, 3))
        buffer = io.BytesIO()
        np.save(buffer, directions / np.linalg.norm(directions, axis=1, keepdims=True))
        return buffer.getvalue()

    params = {"resolution": 32, "format": "ply", "input_format": "npy"}

    def job(client: TestClient, seed: int) -> float:
        start = time.perf_counter()
        job_id = client.post("/v1/jobs", params=params, content=cloud(seed)).json()["id"]
        while client.get(f"/v1/jobs/{job_id}").json()["state"] not in ("finished", "failed"):
            time.sleep(0.01)
        return time.perf_counter() - start

    def direct(client: TestClient, seed: int) -> float:
        start = time.perf_counter()
        client.post("/v1/reconstruct", params=params, content=cloud(seed))
        return time.perf_counter() - start

    spool = tempfile.mkdtemp(prefix="bench-queues-spool-")
    env = {**os.environ, "SURFR_REDIS_URL": redis_url, "SURFR_SPOOL_DIR": spool,
           "SURFR_THREADS": "2"}
    worker = subprocess.Popen([sys.executable, "-m", "surfr.cli", "worker"], cwd=REPO, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rows = {}
    try:
        for name, redis_setting in (("rq", redis_url), ("in_process", None)):
            settings = Settings(threads=2, redis_url=redis_setting, spool_dir=Path(spool))
            with TestClient(create_app(settings)) as client:
                job(client, 0)  # the worker has loaded its engine
                rows[f"{name}_job_s"] = round(float(np.median(
                    [job(client, 100 + i) for i in range(count)])), 3)
                rows[f"{name}_reconstruct_s"] = round(float(np.median(
                    [direct(client, 200 + i) for i in range(count)])), 3)
    finally:
        worker.terminate()
        worker.wait(timeout=30)
        shutil.rmtree(spool, ignore_errors=True)
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=100)
    parser.add_argument("--single", type=int, default=20,
                        help="jobs sent one at a time for the latency")
    parser.add_argument("--libs", default="rq,rq-fork,dramatiq,celery")
    parser.add_argument("--no-surfr", dest="surfr", action="store_false",
                        help="skip the engine's start and the jobs through the SurfR API")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # the TestClient's requests
    folder = tempfile.mkdtemp(prefix="bench-queues-")
    port = 6390 + os.getpid() % 500
    server = subprocess.Popen([shutil.which("redis-server"), "--port", str(port), "--bind",
                               "127.0.0.1", "--save", "", "--appendonly", "no", "--dir", folder],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(0.5)
    rows = {}
    try:
        for lib in args.libs.split(","):
            env = {URL_ENV: f"redis://127.0.0.1:{port}/0",
                   "BENCH_QUEUES_LIB": lib.removesuffix("-fork")}
            result = subprocess.run([sys.executable, "-m", "bench.queues", "--measure", lib,
                                     str(args.jobs), str(args.single)], cwd=REPO,
                                    env={**os.environ, **env}, capture_output=True, text=True)
            if result.returncode != 0:
                log.error("%s failed: %s", lib, result.stderr[-2000:])
                continue
            rows[lib] = json.loads(result.stdout.strip().splitlines()[-1])
            log.info("%s: %s", lib, rows[lib])
        if args.surfr:
            log.info("surfr engine: %s", engine_start())
            log.info("surfr jobs: %s", surfr_jobs(f"redis://127.0.0.1:{port}/1"))
    finally:
        server.terminate()
        server.wait(timeout=10)
        shutil.rmtree(folder, ignore_errors=True)
    print("| library | worker start s | enqueue→start median ms | p95 ms | enqueue ms/job | "
          "per-job overhead ms |")
    print("|---|---|---|---|---|---|")
    for lib, row in rows.items():
        print(f"| {lib} | {row['worker_start_s']} | {row['latency_median_ms']} | "
              f"{row['latency_p95_ms']} | {row['enqueue_ms']} | {row['per_job_ms']} |")


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--measure":
        from bench import queues  # the jobs must name bench.queues, not __main__

        print(json.dumps(queues.measure(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))))
    else:
        main()
