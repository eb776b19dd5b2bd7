"""One scene job on one and on two `surfr worker` processes sharing its tiles, and with one of
two workers killed mid-job.

    python -m bench.jobs [--points 300000] [--resolution 128] [--threads 1]
                         [--out bench/results/jobs.json]

The scene is the yard of ``bench.scenes`` (over 25 m square, six objects and more) scanned by
its simulated terrestrial scanner to ``--points``, which the service's default tile plan cuts
into tiles. Each case starts a fresh ``redis-server``, the workers (``SURFR_THREADS`` =
``--threads`` each) and an API on that Redis, submits ``POST /v1/jobs`` and polls GET until
the job ends. Reported per case: the wall seconds from POST to finished, the tiles each worker
refined, whether the mesh bytes equal the same job's in one process without Redis (the
reference case, run first), and each worker's peak resident memory. *killed*: two workers,
the one that did not take the job SIGKILLed once a third of the tiles are refined. The ratio
of two workers' time to one worker's is printed; the JSON has every figure.
"""
from __future__ import annotations

import argparse
import datetime
import hashlib
import io
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
log = logging.getLogger("bench.jobs")

POLL_S = 0.1
KILL_SHARE = 1 / 3
"""The *killed* case kills the helper once this share of the first round's tiles is refined."""


def npy_bytes(points: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, points)
    return buffer.getvalue()


def peak_rss_mb(pid: int) -> float:
    """The process's peak resident set (VmHWM), MB; NaN once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


class Deployment:
    """A throwaway redis-server, ``workers`` `surfr worker` processes and an API app on it."""

    def __init__(self, workers: int, threads: int, folder: Path):
        from bench.chaos import free_port, start_redis

        self.folder = folder
        port = free_port()
        self.redis_url = f"redis://127.0.0.1:{port}/0"
        self.redis_process = start_redis(port, str(folder))
        env = {**os.environ, "SURFR_REDIS_URL": self.redis_url, "SURFR_SPOOL_DIR": str(folder),
               "SURFR_THREADS": str(threads), "SURFR_WARM_UP": "true",
               "SURFR_TILE_LEASE_S": "10"}
        self.logs = [open(folder / f"worker-{i}.log", "wb") for i in range(workers)]
        self.workers = [subprocess.Popen([sys.executable, "-m", "surfr.cli", "worker"],
                                         cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)
                        for out in self.logs]
        import redis
        from rq import Worker

        self.redis = redis.Redis.from_url(self.redis_url)
        deadline = time.monotonic() + 120
        while Worker.count(connection=self.redis) < workers:
            if time.monotonic() > deadline:
                raise TimeoutError("the workers did not register")
            time.sleep(0.2)
        time.sleep(1.0)  # registered before warmed up: let the engines load

    def pids(self) -> dict[str, int]:
        from rq import Worker

        return {w.name: w.pid for w in Worker.all(connection=self.redis)}

    def close(self) -> None:
        from bench.chaos import stop

        for process in self.workers:
            stop(process)
        for out in self.logs:
            out.close()
        stop(self.redis_process)


def run_job(client, cloud: bytes, params: dict, on_progress=None) -> tuple[dict, bytes, float]:
    """POST /v1/jobs, poll until it ends; the final state, the mesh bytes and the seconds."""
    start = time.perf_counter()
    answer = client.post("/v1/jobs", params=params, content=cloud)
    answer.raise_for_status()
    job_id = answer.json()["id"]
    while True:
        state = client.get(f"/v1/jobs/{job_id}").json()
        if on_progress is not None:
            on_progress(job_id, state)
        if state["state"] in ("finished", "failed", "cancelled"):
            break
        time.sleep(POLL_S)
    seconds = time.perf_counter() - start
    if state["state"] != "finished":
        raise RuntimeError(f"the job ended {state['state']}: {state.get('error')}")
    return state, client.get(f"/v1/jobs/{job_id}/result").content, seconds


def case(name: str, workers: int, threads: int, cloud: bytes, params: dict,
         kill: bool = False) -> tuple[dict, bytes]:
    from fastapi.testclient import TestClient
    from rq.job import Job

    from surfr.api.app import create_app
    from surfr.api.settings import Settings

    folder = Path(tempfile.mkdtemp(prefix=f"bench-jobs-{name}-"))
    deployment = Deployment(workers, threads, folder) if workers else None
    killed: dict = {}

    def kill_helper(job_id: str, state: dict) -> None:
        progress = state["progress"]
        if killed or not progress.get("tiles_total"):
            return
        if progress.get("tiles_done", 0) >= KILL_SHARE * progress["tiles_total"]:
            owner = Job.fetch(job_id, connection=deployment.redis).worker_name
            name, pid = next((n, p) for n, p in deployment.pids().items() if n != owner)
            killed.update(worker=name, at_tiles=progress["tiles_done"],
                          peak_mb=round(peak_rss_mb(pid), 1))
            os.kill(pid, signal.SIGKILL)
            log.info("killed worker %s (pid %d) at %d tiles", name, pid, progress["tiles_done"])

    try:
        settings = Settings(threads=threads, warm_up=True, spool_dir=folder,
                            redis_url=deployment.redis_url if deployment else None)
        with TestClient(create_app(settings)) as client:
            state, data, seconds = run_job(client, cloud, params,
                                           kill_helper if kill else None)
            peaks = {} if deployment is None else {
                n: round(peak_rss_mb(p), 1) for n, p in deployment.pids().items()}
    finally:
        if deployment is not None:
            deployment.close()
        shutil.rmtree(folder, ignore_errors=True)
    progress = state["progress"]
    row = {"case": name, "workers": workers, "threads_each": threads,
           "seconds": round(seconds, 2), "tiles": progress.get("tiles_total"),
           "tiles_by_worker": progress.get("workers"), "faces": state["result"]["faces"],
           "sha256": hashlib.sha256(data).hexdigest(), "peak_mb_by_worker": peaks}
    if killed:
        row["killed"] = killed
    return row, data


def table(rows: list[dict]) -> str:
    lines = ["| case | workers | seconds | tiles | tiles per worker | same bytes | peak MB |",
             "|---|---|---|---|---|---|---|"]
    for row in rows:
        shares = row["tiles_by_worker"] or {}
        total = sum(shares.values()) or 1
        per = ", ".join(f"{n / total:.0%}" for n in sorted(shares.values(), reverse=True))
        peaks = ", ".join(f"{v:.0f}" for v in row["peak_mb_by_worker"].values()) or "-"
        lines.append(f"| {row['case']} | {row['workers']} | {row['seconds']:.1f} | "
                     f"{row['tiles']} | {per or '-'} | {row['same_bytes']} | {peaks} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=300_000)
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--threads", type=int, default=1, help="threads of each worker")
    parser.add_argument("--out", type=Path, default=RESULTS / "jobs.json")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per poll otherwise
    from bench.scenes import scan_scene

    _, scan, scene_info = scan_scene("yard", quick=False, points=args.points)
    cloud = npy_bytes(scan.points)
    params = {"resolution": args.resolution, "format": "ply", "input_format": "npy"}
    rows = []
    reference, _ = case("one process, no Redis", 0, args.threads, cloud, params)
    rows.append(reference)
    for name, workers, kill in (("one worker", 1, False), ("two workers", 2, False),
                                ("two workers, one killed", 2, True)):
        log.info("case: %s", name)
        row, data = case(name, workers, args.threads, cloud, params, kill)
        rows.append(row)
    for row in rows:
        row["same_bytes"] = row["sha256"] == reference["sha256"]
    one, two = rows[1]["seconds"], rows[2]["seconds"]
    report = {"benchmark": "jobs",
              "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "scene": {"kind": "yard", "points": scene_info["points"],
                        "size_m": scene_info["size_m"]},
              "resolution": args.resolution, "cpus": os.cpu_count(), "rows": rows,
              "two_over_one": round(two / one, 3)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    print(table(rows))
    print(f"two workers / one worker: {two / one:.2f} of the wall time "
          f"({scene_info['points']:,} points, resolution {args.resolution}); {args.out}")
    return 0 if all(row["same_bytes"] for row in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
