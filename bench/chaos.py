"""Fault and hostile-client runs against real uvicorn replicas.

    python -m bench.chaos redis [--seconds 60] [--clients 4] [--out bench/results/chaos.json]
    python -m bench.chaos oversize [--uploads 3] [--out bench/results/oversize.json]

``redis``: a throwaway ``redis-server`` and two replicas sharing it; ``--clients`` threads upload
small clouds (some shared, so single-flight and the claim are exercised), mesh them at 32 from
the other replica, query their SDF and delete some, for ``--seconds``. Meanwhile Redis is
killed (SIGKILL) and restarted, then frozen (SIGSTOP) and thawed (SIGCONT). Counted: every
answer by status, and failures: a 5xx other than 503 saturated, or no answer at all. A 404
(an id another client deleted, or that only the killed Redis held) is the documented
behaviour, not a failure.

``oversize``: one replica; ``--uploads`` clients at once each send a 62 MB ASCII PLY of 2.3M
vertices (over SURFR_MAX_POINTS) while another client probes ``/healthz`` every 20 ms; then the
same with headers that lie (declaring 400k vertices, body 2.3M lines). Reported: the statuses,
the slowest ``/healthz`` answer while they ran and the server's peak RSS.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
OCTET = {"content-type": "application/octet-stream"}


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def wait_for(url: str, timeout_s: float = 120) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise TimeoutError(f"{url} did not start")


def start_replica(env: dict[str, str]) -> tuple[subprocess.Popen, str]:
    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "uvicorn", "surfr.api.app:app",
                                "--host", "127.0.0.1", "--port", str(port)], cwd=REPO,
                               env={**os.environ, **env}, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    return process, f"http://127.0.0.1:{port}"


def start_redis(port: int, folder: str) -> subprocess.Popen:
    process = subprocess.Popen([shutil.which("redis-server"), "--port", str(port), "--bind",
                                "127.0.0.1", "--save", "", "--appendonly", "no", "--dir", folder],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(0.5)
    return process


def npy(points: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, points.astype(np.float32))
    return buffer.getvalue()


def sphere(seed: int, num_points: int = 300) -> np.ndarray:
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(num_points, 3))
    return directions / np.linalg.norm(directions, axis=1, keepdims=True) + seed


def redis_chaos(seconds: float, clients: int) -> dict:
    if shutil.which("redis-server") is None:
        raise SystemExit("redis-server is not installed")
    folder = tempfile.mkdtemp(prefix="surfr-chaos-")
    redis_port = free_port()
    redis = start_redis(redis_port, folder)
    env = {"SURFR_REDIS_URL": f"redis://127.0.0.1:{redis_port}/0", "SURFR_THREADS": "1",
           "SURFR_REDIS_TIMEOUT_S": "0.5", "SURFR_REDIS_RETRY_S": "1",
           "SURFR_QUEUE_TIMEOUT_S": "30", "SURFR_ENCODE_LOCK_S": "20"}
    replicas = [start_replica(env) for _ in range(2)]
    statuses: Counter = Counter()
    failures: list[str] = []
    lock = threading.Lock()
    stop = threading.Event()
    events: list[tuple[float, str]] = []
    start = time.monotonic()

    def record(what: str, response: httpx.Response | None, error: Exception | None = None):
        with lock:
            if response is None:
                statuses["no answer"] += 1
                failures.append(f"{what}: {type(error).__name__}")
                return
            statuses[response.status_code] += 1
            if response.status_code >= 500 and response.status_code != 503:
                failures.append(f"{what}: {response.status_code} {response.text[:120]}")

    def client(index: int) -> None:
        rng = np.random.default_rng(index)
        with httpx.Client(timeout=60) as http:
            while not stop.is_set():
                first, second = (url for _, url in (replicas[::-1] if rng.random() < 0.5
                                                    else replicas))
                data = npy(sphere(int(rng.integers(0, 12))))  # 12 clouds shared by all
                try:
                    up = http.post(f"{first}/v1/clouds", params={"format": "npy"},
                                   content=data, headers=OCTET)
                except httpx.HTTPError as error:
                    record("upload", None, error)
                    continue
                record("upload", up)
                if up.status_code != 201:
                    continue
                cloud_id = up.json()["id"]
                for what, call in (
                        ("mesh", lambda: http.get(f"{second}/v1/clouds/{cloud_id}/mesh",
                                                  params={"resolution": 32, "format": "stl"})),
                        ("sdf", lambda: http.post(f"{second}/v1/clouds/{cloud_id}/sdf",
                                                  json={"points": [[0.0, 0.0, 0.0]]})),
                        ("delete", lambda: http.delete(f"{first}/v1/clouds/{cloud_id}"))):
                    if what == "delete" and rng.random() < 0.7:
                        continue
                    try:
                        record(what, call())
                    except httpx.HTTPError as error:
                        record(what, None, error)

    try:
        for _, url in replicas:
            wait_for(url)
        threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
        for thread in threads:
            thread.start()
        phase = seconds / 5
        time.sleep(phase)
        redis.send_signal(signal.SIGKILL)
        redis.wait()
        events.append((time.monotonic() - start, "redis killed"))
        time.sleep(phase)
        redis = start_redis(redis_port, folder)
        events.append((time.monotonic() - start, "redis restarted (empty)"))
        time.sleep(phase)
        redis.send_signal(signal.SIGSTOP)
        events.append((time.monotonic() - start, "redis frozen"))
        time.sleep(phase)
        redis.send_signal(signal.SIGCONT)
        events.append((time.monotonic() - start, "redis thawed"))
        time.sleep(phase)
        stop.set()
        for thread in threads:
            thread.join(timeout=120)
    finally:
        stop.set()
        for process, _ in replicas:
            process.terminate()
            process.wait(timeout=30)
        redis.send_signal(signal.SIGCONT)
        redis.terminate()
        redis.wait(timeout=10)
        shutil.rmtree(folder, ignore_errors=True)
    return {"seconds": seconds, "clients": clients, "events": events,
            "statuses": {str(k): v for k, v in sorted(statuses.items(), key=str)},
            "requests": sum(statuses.values()), "failed": len(failures),
            "failures": failures[:20]}


def oversize(uploads: int) -> dict:
    process, url = start_replica({"SURFR_THREADS": "1"})
    results = {}
    try:
        wait_for(url)
        line = b"0.123456 -0.654321 0.987654\n"
        body = line * 2_300_000
        for case, declared in (("honest header (2.3M vertices)", 2_300_000),
                               ("lying header (400k declared)", 400_000)):
            header = (f"ply\nformat ascii 1.0\nelement vertex {declared}\nproperty float x\n"
                      "property float y\nproperty float z\nend_header\n").encode()
            data = header + body
            latencies, statuses, stop = [], Counter(), threading.Event()

            def probe() -> None:
                with httpx.Client(timeout=30) as http:
                    while not stop.is_set():
                        began = time.perf_counter()
                        http.get(f"{url}/healthz")
                        latencies.append(time.perf_counter() - began)
                        time.sleep(0.02)

            def send() -> None:
                try:
                    response = httpx.post(f"{url}/v1/clouds", params={"format": "ply"},
                                          content=data, headers=OCTET, timeout=120)
                    statuses[response.status_code] += 1
                except httpx.HTTPError as error:
                    statuses[type(error).__name__] += 1

            prober = threading.Thread(target=probe)
            prober.start()
            time.sleep(0.3)
            began = time.perf_counter()
            senders = [threading.Thread(target=send) for _ in range(uploads)]
            for sender in senders:
                sender.start()
            for sender in senders:
                sender.join()
            elapsed = time.perf_counter() - began
            stop.set()
            prober.join()
            results[case] = {"body_mb": round(len(data) / 1e6, 1), "uploads": uploads,
                             "statuses": {str(k): v for k, v in statuses.items()},
                             "seconds": round(elapsed, 2), "healthz_probes": len(latencies),
                             "healthz_max_s": round(max(latencies), 3),
                             "healthz_p50_s": round(float(np.median(latencies)), 4)}
        status = Path(f"/proc/{process.pid}/status").read_text()
        results["server_peak_rss_mib"] = int(next(line.split()[1] for line in
                                                  status.splitlines()
                                                  if line.startswith("VmHWM"))) // 1024
    finally:
        process.terminate()
        process.wait(timeout=30)
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", choices=["redis", "oversize"])
    parser.add_argument("--seconds", type=float, default=60)
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--uploads", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.scenario == "redis":
        report = redis_chaos(args.seconds, args.clients)
    else:
        report = oversize(args.uploads)
    text = json.dumps(report, indent=1)
    print(text)
    out = args.out or RESULTS / f"chaos_{args.scenario}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text + "\n")
    return 1 if report.get("failed") else 0


if __name__ == "__main__":
    sys.exit(main())
