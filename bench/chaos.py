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

    python -m bench.chaos hardening [--out bench/results/chaos_hardening.json]
    python -m bench.chaos survey [--out bench/results/chaos_survey.json]

``survey``: a 10 GB chunked ``POST /v1/jobs`` body, sent over a raw socket to a real
``surfr serve`` with a 1 GiB spool: the 413 and when it came, the bytes sent by then, what the
spool holds afterwards (nothing) and the server's RSS growth.

``hardening``: real ``surfr serve`` processes (and a real ``redis-server``), one table.
*parse*: hostile bodies within the upload limit (a 60 MB XYZ that is one line, alone and three
at once; 60M newlines; a 64 MB JSON ``/sdf`` body of 8M points) with ``/healthz`` probed every
20 ms: statuses, seconds, the slowest ``/healthz``, the server's RSS peak above idle. *work*:
1M queries × ensemble 8 (over the decoding budget); a 150k × 4 request whose client gives up
after 3 s (seconds until its slot is free); a second heavy request and three small meshes while
one heavy request runs. *freeze*: two keyed replicas sharing Redis, four clients meshing ids
held only in Redis, Redis SIGSTOPped for 12 s: statuses before, during and after, median
latency, seconds from SIGCONT to the first 200. *crash*: a replica SIGKILLed while encoding,
the same upload sent to the other replica: the dead claim's PTTL, seconds from the kill until
the other replica has encoded it.
"""
from __future__ import annotations

import argparse
import io
import json
import math
import multiprocessing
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


# ------------------------------------------------------- hardening: parse, work, freeze, crash

def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024
    return 0.0


def _probe_loop(url: str, pid: int, stop: "multiprocessing.synchronize.Event",
                slowest: "multiprocessing.sharedctypes.Synchronized",
                peak_mib: "multiprocessing.sharedctypes.Synchronized") -> None:
    with httpx.Client(timeout=30) as http:
        while not stop.is_set():
            began = time.perf_counter()
            try:
                http.get(f"{url}/healthz")
            except httpx.HTTPError:
                pass
            slowest.value = max(slowest.value, time.perf_counter() - began)
            peak_mib.value = max(peak_mib.value, rss_mib(pid))
            time.sleep(0.02)


class Probe:
    """/healthz every 20 ms and the server's RSS beside it, from a process of its own (so the
    senders' GIL does not delay it), until ``stop()``: the slowest answer and the peak RSS
    (MiB) while it ran."""

    def __init__(self, url: str, pid: int):
        self._stop = multiprocessing.Event()
        self._slowest = multiprocessing.Value("d", 0.0)
        self._peak = multiprocessing.Value("d", rss_mib(pid))
        self._process = multiprocessing.Process(
            target=_probe_loop, args=(url, pid, self._stop, self._slowest, self._peak))
        self._process.start()
        time.sleep(0.2)

    def stop(self) -> "Probe":
        self._stop.set()
        self._process.join()
        self.slowest, self.peak_mib = self._slowest.value, self._peak.value
        return self


def hardened_replica(env: dict[str, str]) -> tuple[subprocess.Popen, str]:
    """``surfr serve`` (the image's command) with one engine thread and no warm-up."""
    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "surfr.cli", "serve", "--port", str(port)],
                               cwd=REPO, env={**os.environ, "SURFR_THREADS": "1",
                                              "SURFR_WARM_UP": "false", **env},
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    wait_for(url)
    return process, url


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def concurrent(calls) -> list[str]:
    """Run the callables at once; their statuses (or error names)."""
    out: list[str] = [""] * len(calls)

    def run(i: int) -> None:
        try:
            out[i] = str(calls[i]().status_code)
        except httpx.HTTPError as error:
            out[i] = type(error).__name__

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(calls))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return out


def parse_cases(url: str) -> list[tuple[str, list]]:
    one_line = b"0.5 " * 15_000_000
    upload = lambda data, fmt: (lambda: httpx.post(  # noqa: E731
        f"{url}/v1/clouds", params={"format": fmt}, content=data, headers=OCTET, timeout=120))
    cloud = httpx.post(f"{url}/v1/clouds", params={"format": "npy"}, content=npy(sphere(3, 2000)),
                       headers=OCTET, timeout=60).json()["id"]
    json_body = b'{"points": [' + b"[0,0,0]," * 7_999_999 + b"[0,0,0]]}"
    sdf = lambda: httpx.post(f"{url}/v1/clouds/{cloud}/sdf", content=json_body,  # noqa: E731
                             headers={"content-type": "application/json"}, timeout=120)
    return [("60 MB XYZ, one line", [upload(one_line, "xyz")]),
            ("60 MB XYZ, one line, 3 at once", [upload(one_line, "xyz")] * 3),
            ("60 MB XYZ, 60M newlines", [upload(b"\n" * 60_000_000, "xyz")]),
            ("64 MB JSON /sdf, 8M points", [sdf])]


def parse_bench() -> list[dict]:
    process, url = hardened_replica({})
    rows = []
    try:
        cases = parse_cases(url)
        time.sleep(1)
        idle = rss_mib(process.pid)
        for name, calls in cases:
            probe, began = Probe(url, process.pid), time.perf_counter()
            statuses = concurrent(calls)
            seconds = time.perf_counter() - began
            probe.stop()
            rows.append({"scenario": "parse", "case": name, "statuses": " ".join(statuses),
                         "seconds": round(seconds, 2), "healthz_max_s": round(probe.slowest, 3),
                         "rss_above_idle_mib": round(probe.peak_mib - idle)})
    finally:
        stop(process)
    return rows


def jobs_running(url: str) -> float:
    for line in httpx.get(f"{url}/metrics", timeout=10).text.splitlines():
        if line.startswith("surfr_jobs_running "):
            return float(line.split()[-1])
    return 0.0


def work_bench() -> list[dict]:
    process, url = hardened_replica({"SURFR_QUEUE_TIMEOUT_S": "2"})
    rows, background = [], None
    try:
        cloud = sphere(5, 2000)
        cloud_id = httpx.post(f"{url}/v1/clouds", params={"format": "npy"}, content=npy(cloud),
                              headers=OCTET, timeout=60).json()["id"]
        sdf_url = f"{url}/v1/clouds/{cloud_id}/sdf"
        near = npy(cloud[np.random.default_rng(0).integers(0, len(cloud), 1_000_000)] * 0.999)
        began = time.perf_counter()
        over = httpx.post(sdf_url, params={"ensemble": 8}, content=near, headers=OCTET,
                          timeout=120)
        rows.append({"scenario": "work", "case": "1M queries × ensemble 8 (12 MB NPY)",
                     "statuses": str(over.status_code),
                     "seconds": round(time.perf_counter() - began, 2)})
        heavy = npy(cloud[np.random.default_rng(1).integers(0, len(cloud), 150_000)] * 0.999)
        began = time.perf_counter()
        try:
            httpx.post(sdf_url, params={"ensemble": 4}, content=heavy, headers=OCTET,
                       timeout=httpx.Timeout(60, read=3))
            status = "answered"
        except httpx.ReadTimeout:
            status = "client gave up at 3 s"
        gave_up = time.perf_counter()
        while jobs_running(url) > 0 and time.perf_counter() - gave_up < 120:
            time.sleep(0.1)
        rows.append({"scenario": "work", "case": "150k × 4 abandoned: slot freed after",
                     "statuses": status,
                     "recover_s": round(time.perf_counter() - gave_up, 2)})
        background = threading.Thread(target=lambda: httpx.post(
            sdf_url, params={"ensemble": 4}, content=heavy, headers=OCTET, timeout=300))
        background.start()
        time.sleep(1)
        began = time.perf_counter()
        second = httpx.post(sdf_url, params={"ensemble": 4}, content=heavy, headers=OCTET,
                            timeout=60)
        second_s = time.perf_counter() - began
        began = time.perf_counter()
        meshes = [httpx.get(f"{url}/v1/clouds/{cloud_id}/mesh",
                            params={"resolution": 32, "format": "stl"}, timeout=60).status_code
                  for _ in range(3)]
        rows.append({"scenario": "work", "case": "2nd heavy while one runs",
                     "statuses": str(second.status_code), "seconds": round(second_s, 2)})
        rows.append({"scenario": "work", "case": "3 meshes at 32 while heavy runs",
                     "statuses": " ".join(map(str, meshes)),
                     "seconds": round(time.perf_counter() - began, 2)})
    finally:
        stop(process)
        if background is not None:
            background.join(timeout=30)
    return rows


def freeze_bench(freeze_s: float = 12.0) -> list[dict]:
    if shutil.which("redis-server") is None:
        raise SystemExit("redis-server is not installed")
    folder, redis_port = tempfile.mkdtemp(prefix="surfr-chaos-"), free_port()
    redis = start_redis(redis_port, folder)
    env = {"SURFR_REDIS_URL": f"redis://127.0.0.1:{redis_port}/0", "SURFR_REDIS_TIMEOUT_S": "1",
           "SURFR_REDIS_RETRY_S": "3", "SURFR_API_KEYS": "chaos-key",
           "SURFR_OWNER_SECRET": "chaos"}
    key = {"X-API-Key": "chaos-key"}
    replicas = [hardened_replica(env) for _ in range(2)]
    rows, phase, lock = [], "before", threading.Lock()
    counts: dict[str, Counter] = {p: Counter() for p in ("before", "frozen", "after")}
    latencies: dict[str, list[float]] = {p: [] for p in counts}
    first_ok_after: list[float] = []
    thawed_at = [0.0]
    stop_flag = threading.Event()
    try:
        ids = [httpx.post(f"{replicas[0][1]}/v1/clouds", params={"format": "npy"},
                          content=npy(sphere(20 + i)), headers={**OCTET, **key},
                          timeout=60).json()["id"] for i in range(4)]

        def client(index: int) -> None:
            with httpx.Client(timeout=30) as http:
                n = index
                while not stop_flag.is_set():
                    _, url = replicas[n % 2]
                    began = time.perf_counter()
                    try:
                        status = http.get(f"{url}/v1/clouds/{ids[n % len(ids)]}/mesh",
                                          params={"resolution": 32, "format": "stl"},
                                          headers=key).status_code
                    except httpx.HTTPError as error:
                        status = type(error).__name__
                    with lock:
                        counts[phase][str(status)] += 1
                        latencies[phase].append(time.perf_counter() - began)
                        if phase == "after" and status == 200 and not first_ok_after:
                            first_ok_after.append(time.monotonic() - thawed_at[0])
                    n += 1

        threads = [threading.Thread(target=client, args=(i,)) for i in range(4)]
        for thread in threads:
            thread.start()
        time.sleep(4)
        redis.send_signal(signal.SIGSTOP)
        phase = "frozen"
        time.sleep(freeze_s)
        redis.send_signal(signal.SIGCONT)
        thawed_at[0] = time.monotonic()
        phase = "after"
        time.sleep(6)
        stop_flag.set()
        for thread in threads:
            thread.join(timeout=60)
    finally:
        stop_flag.set()
        for process, _ in replicas:
            stop(process)
        redis.send_signal(signal.SIGCONT)
        redis.terminate()
        redis.wait(timeout=10)
        shutil.rmtree(folder, ignore_errors=True)
    for name in ("before", "frozen", "after"):
        median = float(np.median(latencies[name])) if latencies[name] else 0.0
        rows.append({"scenario": "freeze", "case": f"keyed meshes, Redis {name}"
                     + (f" ({freeze_s:g} s SIGSTOP)" if name == "frozen" else ""),
                     "statuses": " ".join(f"{k}×{v}" for k, v in sorted(counts[name].items())),
                     "seconds": round(median, 3),
                     **({"recover_s": round(first_ok_after[0], 2)} if name == "after"
                        and first_ok_after else {})})
    return rows


def crash_bench(points: int = 60_000) -> list[dict]:
    import redis as redis_client

    folder, redis_port = tempfile.mkdtemp(prefix="surfr-chaos-"), free_port()
    redis = start_redis(redis_port, folder)
    env = {"SURFR_REDIS_URL": f"redis://127.0.0.1:{redis_port}/0"}
    client = redis_client.Redis(port=redis_port)
    doomed, doomed_url = hardened_replica(env)
    other, other_url = hardened_replica(env)
    data = npy(sphere(40, points))
    rows = []
    try:
        sender = threading.Thread(target=lambda: concurrent([lambda: httpx.post(
            f"{doomed_url}/v1/clouds", params={"format": "npy"}, content=data, headers=OCTET,
            timeout=120)]))
        sender.start()
        deadline = time.monotonic() + 60
        while not client.keys("surfr:encoding-claim:*") and time.monotonic() < deadline:
            time.sleep(0.05)
        doomed.send_signal(signal.SIGKILL)
        doomed.wait()
        killed = time.monotonic()
        sender.join()
        claim = client.keys("surfr:encoding-claim:*")
        pttl = client.pttl(claim[0]) if claim else -2
        response = httpx.post(f"{other_url}/v1/clouds", params={"format": "npy"}, content=data,
                              headers=OCTET, timeout=300)
        rows.append({"scenario": "crash", "case": f"kill -9 mid-encode ({points // 1000}k "
                     "points), same upload to the other replica",
                     "statuses": f"{response.status_code} (claim PTTL at kill {pttl} ms)",
                     "recover_s": round(time.monotonic() - killed, 2)})
    finally:
        stop(doomed)
        stop(other)
        redis.terminate()
        redis.wait(timeout=10)
        shutil.rmtree(folder, ignore_errors=True)
    return rows


COLUMNS = ("scenario", "case", "statuses", "seconds", "healthz_max_s", "rss_above_idle_mib",
           "recover_s")


def survey_upload(gigabytes: float = 10.0, quota_mib: int = 1024) -> dict:
    """A chunked ``POST /v1/jobs`` body of ``gigabytes`` sent over a raw socket to a real
    ``surfr serve`` whose spool holds ``quota_mib``: the answer, when it came, the bytes sent
    until then, the spool afterwards and the server's RSS growth."""
    spool = tempfile.mkdtemp(prefix="chaos-survey-spool-")
    process, url = hardened_replica({"SURFR_SPOOL_DIR": spool,
                                     "SURFR_SPOOL_BYTES": str(quota_mib * 2**20),
                                     "SURFR_MAX_JOB_BYTES": str(64 * 2**30)})
    port = int(url.rsplit(":", 1)[1])
    block = b"512345.125 4212345.250 150.375\n" * 32768  # 1 MiB of XYZ lines
    chunk = f"{len(block):x}\r\n".encode() + block + b"\r\n"
    idle_rss = rss_mib(process.pid)
    answer: dict = {}
    sent = 0
    start = time.perf_counter()
    with socket.create_connection(("127.0.0.1", port)) as connection:
        connection.sendall(b"POST /v1/jobs?input_format=xyz&resolution=64 HTTP/1.1\r\n"
                           b"Host: localhost\r\nTransfer-Encoding: chunked\r\n"
                           b"Content-Type: application/octet-stream\r\n\r\n")

        def read_answer() -> None:
            data = b""
            while b"\r\n\r\n" not in data:
                part = connection.recv(65536)
                if not part:
                    break
                data += part
            answer.update(at=time.perf_counter() - start, head=data.split(b"\r\n")[0].decode(),
                          body=data.split(b"\r\n\r\n", 1)[-1][:300].decode(errors="replace"))

        reader = threading.Thread(target=read_answer, daemon=True)
        reader.start()
        peak = idle_rss
        try:
            while sent < gigabytes * 2**30 and reader.is_alive():
                connection.sendall(chunk)
                sent += len(block)
                if sent % (256 * 2**20) == 0:
                    peak = max(peak, rss_mib(process.pid))
        except OSError as error:  # the server closed the connection after answering
            answer.setdefault("send_error", type(error).__name__)
        reader.join(timeout=30)
    time.sleep(0.5)
    left = sum(f.stat().st_size for f in Path(spool).rglob("*") if f.is_file())
    row = {"case": f"{gigabytes:g} GB chunked job body, {quota_mib} MiB spool",
           "status": answer.get("head", "no answer"), "seconds": round(answer.get("at", math.nan), 2),
           "sent_mib": round(sent / 2**20), "spool_bytes_left": left,
           "rss_growth_mib": round(peak - idle_rss, 1), "message": answer.get("body", "")}
    stop(process)
    shutil.rmtree(spool, ignore_errors=True)
    text = "\n".join(["| " + " | ".join(row) + " |", "|" + "---|" * len(row),
                      "| " + " | ".join(str(v) for v in row.values()) + " |"])
    return {"rows": [row], "table": text,
            "failed": not row["status"].startswith("HTTP/1.1 413") or left > 0}


def table(rows: list[dict]) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for row in rows:
        lines.append("| " + " | ".join(str(row.get(column, "")) for column in COLUMNS) + " |")
    return "\n".join(lines)


def hardening() -> dict:
    rows = parse_bench() + work_bench() + freeze_bench() + crash_bench()
    return {"rows": rows, "table": table(rows)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", choices=["redis", "oversize", "hardening", "survey"])
    parser.add_argument("--seconds", type=float, default=60)
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--uploads", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.scenario == "redis":
        report = redis_chaos(args.seconds, args.clients)
    elif args.scenario == "hardening":
        report = hardening()
    elif args.scenario == "survey":
        report = survey_upload()
    else:
        report = oversize(args.uploads)
    text = json.dumps(report, indent=1)
    print(report["table"] if "table" in report else text)
    out = args.out or RESULTS / f"chaos_{args.scenario}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text + "\n")
    return 1 if report.get("failed") else 0


if __name__ == "__main__":
    sys.exit(main())
