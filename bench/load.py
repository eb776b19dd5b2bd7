"""Load test: N concurrent clients against a real uvicorn service on loopback.

    python -m bench.load [--clients 4] [--clouds 8] [--remeshes 2] [--resolution 64]
                         [--points 3000] [--time-limit 600] [--url http://127.0.0.1:8000]
                         [--out bench/results/load.json]

Without ``--url`` it starts ``uvicorn service.api.app:app`` on a free 127.0.0.1 port (in-process
cache, ``SURFR_*`` settings from the environment, with a queue timeout long enough that waiting
for a slot is not an error) and stops it afterwards. ``--clouds`` synthetic clouds (noisy
samples of spheres, tori and boxes, each at its own position and scale) are shared out among
``--clients`` threads; for each cloud a client times the cold path (upload, then mesh) and then
``--remeshes`` re-meshes at the same resolution from the cached encoding. The run is bounded:
at most clouds × (2 + remeshes) requests, and no new cloud is started after ``--time-limit``
seconds.

Reported, from this one run: errors (any non-2xx or failed request; the exit status is 1 when
there is one), p50/p95/p99 latency per kind of request, throughput, the server's cache hit ratio
(``surfr_cache_hits`` / lookups, from /metrics before and after), and cold upload+mesh against a
re-mesh from the cache as the ratio of their medians.
"""
from __future__ import annotations

import argparse
import datetime
import io
import json
import logging
import os
import platform
import socket
import subprocess
import sys
import threading
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import trimesh
from prometheus_client.parser import text_string_to_metric_families
from tqdm import tqdm

log = logging.getLogger("surfr.bench.load")

RESULTS = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parents[1]
KINDS = ("upload", "mesh (cold)", "cold upload+mesh", "re-mesh (cache)")


def synthetic_cloud(index: int, num_points: int) -> np.ndarray:
    """A noisy sample of a sphere, torus or box (by index), placed and scaled by the index."""
    rng = np.random.default_rng(index)
    shape = [trimesh.creation.icosphere(subdivisions=4),
             trimesh.creation.torus(major_radius=1.0, minor_radius=0.4),
             trimesh.creation.box(extents=(2.0, 1.4, 1.0))][index % 3]
    points, _ = trimesh.sample.sample_surface(shape, num_points, seed=rng)
    points = points + rng.normal(0.0, 0.005, points.shape)
    return points * rng.uniform(0.5, 20.0) + rng.uniform(-100.0, 100.0, 3)


def npy(points: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, points.astype(np.float32))
    return buffer.getvalue()


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def start_service(log_path: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {"SURFR_QUEUE_TIMEOUT_S": "600", **os.environ}
    with open(log_path, "wb") as log_file:
        process = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "service.api.app:app", "--host", "127.0.0.1",
             "--port", str(port), "--no-access-log"],
            cwd=REPO, env=env, stdout=log_file, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the service exited; see {log_path}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return process, url
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    process.terminate()
    raise TimeoutError("the service did not become ready within 120 s")


def scrape(url: str) -> dict[str, float]:
    """Cache lookups and stage-time sums/counts from /metrics."""
    text = httpx.get(f"{url}/metrics", timeout=10).text
    values: dict[str, float] = defaultdict(float)
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name in ("surfr_cache_hits_total", "surfr_cache_misses_total"):
                values[sample.name] += sample.value
            elif sample.name in ("surfr_stage_seconds_sum", "surfr_stage_seconds_count"):
                values[f"{sample.name}:{sample.labels['stage']}"] += sample.value
    return values


class Recorder:
    def __init__(self) -> None:
        self.latencies: dict[str, list[float]] = defaultdict(list)
        self.errors: list[str] = []
        self.requests = 0
        self._lock = threading.Lock()

    def request(self, client: httpx.Client, kind: str, method: str, url: str,
                **kwargs) -> httpx.Response | None:
        start = time.perf_counter()
        try:
            response = client.request(method, url, **kwargs)
        except httpx.HTTPError as error:
            with self._lock:
                self.requests += 1
                self.errors.append(f"{kind}: {type(error).__name__}: {error}")
            return None
        seconds = time.perf_counter() - start
        with self._lock:
            self.requests += 1
            if response.is_success:
                self.latencies[kind].append(seconds)
            else:
                self.errors.append(f"{kind}: HTTP {response.status_code} {response.text[:200]}")
        return response if response.is_success else None

    def add(self, kind: str, seconds: float) -> None:
        with self._lock:
            self.latencies[kind].append(seconds)


def run_client(url: str, clouds: list[bytes], args: argparse.Namespace, deadline: float,
               recorder: Recorder, progress: tqdm) -> None:
    mesh_params = {"resolution": args.resolution, "format": "glb"}
    with httpx.Client(base_url=url, timeout=args.time_limit + 60) as client:
        for data in clouds:
            if time.monotonic() > deadline:
                return
            start = time.perf_counter()
            uploaded = recorder.request(client, "upload", "POST", "/v1/clouds",
                                        params={"format": "npy"}, content=data,
                                        headers={"content-type": "application/octet-stream"})
            if uploaded is None:
                continue
            mesh_path = f"/v1/clouds/{uploaded.json()['id']}/mesh"
            if recorder.request(client, "mesh (cold)", "GET", mesh_path,
                                params=mesh_params) is None:
                continue
            recorder.add("cold upload+mesh", time.perf_counter() - start)
            for _ in range(args.remeshes):
                recorder.request(client, "re-mesh (cache)", "GET", mesh_path, params=mesh_params)
            progress.update(1)


def percentiles(seconds: list[float]) -> dict[str, float]:
    if not seconds:
        return {"n": 0}
    values = np.asarray(seconds)
    p50, p95, p99 = np.percentile(values, [50, 95, 99])
    return {"n": len(values), "p50_s": float(p50), "p95_s": float(p95), "p99_s": float(p99),
            "mean_s": float(values.mean()), "max_s": float(values.max())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--clouds", type=int, default=8, help="distinct clouds in the run")
    parser.add_argument("--remeshes", type=int, default=2, help="re-meshes per cloud")
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--points", type=int, default=3000, help="points per cloud")
    parser.add_argument("--time-limit", type=float, default=600.0,
                        help="seconds after which no new cloud is started")
    parser.add_argument("--url", help="an already running service (default: start one)")
    parser.add_argument("--out", type=Path, default=RESULTS / "load.json")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per request otherwise

    clouds = [npy(synthetic_cloud(i, args.points)) for i in range(args.clouds)]
    process = None
    if args.url:
        url = args.url.rstrip("/")
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        process, url = start_service(args.out.with_suffix(".service.log"))
    try:
        before = scrape(url)
        ready = httpx.get(f"{url}/readyz", timeout=10).json()
        recorder = Recorder()
        shares = [clouds[i::args.clients] for i in range(args.clients)]
        start = time.perf_counter()
        deadline = time.monotonic() + args.time_limit
        with tqdm(total=len(clouds), desc="clouds", unit="cloud") as progress, \
                ThreadPoolExecutor(args.clients) as pool:
            for future in [pool.submit(run_client, url, share, args, deadline, recorder,
                                       progress) for share in shares]:
                future.result()
        wall = time.perf_counter() - start
        after = scrape(url)
    finally:
        if process is not None:
            process.terminate()
            process.wait(timeout=30)

    delta = {key: after.get(key, 0.0) - before.get(key, 0.0) for key in after}
    hits = delta.get("surfr_cache_hits_total", 0.0)
    misses = delta.get("surfr_cache_misses_total", 0.0)
    stats = {kind: percentiles(recorder.latencies[kind]) for kind in KINDS}
    cold, warm = stats["cold upload+mesh"], stats["re-mesh (cache)"]
    stages = {key.split(":", 1)[1]: delta[key] / delta[key.replace("_sum", "_count")]
              for key in delta if key.startswith("surfr_stage_seconds_sum:")
              and delta.get(key.replace("_sum", "_count"))}
    report = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "service": url, "model_version": ready.get("model_version"),
        "cache_backend": ready.get("cache", {}).get("backend"),
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "requests": recorder.requests, "errors": len(recorder.errors),
        "error_samples": recorder.errors[:10], "wall_s": wall,
        "throughput_rps": recorder.requests / wall,
        "clouds_completed": cold.get("n", 0),
        "cache_hit_ratio": hits / (hits + misses) if hits + misses else None,
        "cache_hits": hits, "cache_misses": misses,
        "cold_over_remesh_p50": (cold["p50_s"] / warm["p50_s"]
                                 if cold.get("n") and warm.get("n") else None),
        "latency": stats,
        "server_stage_mean_s": stages,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(format_table(report))
    print(f"wrote {args.out}")
    return 1 if recorder.errors else 0


def format_table(report: dict) -> str:
    lines = [f"SurfR load: {report['config']['clients']} clients, {report['clouds_completed']}/"
             f"{report['config']['clouds']} clouds of {report['config']['points']} points, "
             f"resolution {report['config']['resolution']}, cache {report['cache_backend']}",
             f"{'request':<20}{'n':>5}{'p50 s':>9}{'p95 s':>9}{'p99 s':>9}{'max s':>9}"]
    for kind, s in report["latency"].items():
        if s.get("n"):
            lines.append(f"{kind:<20}{s['n']:>5}{s['p50_s']:>9.3f}{s['p95_s']:>9.3f}"
                         f"{s['p99_s']:>9.3f}{s['max_s']:>9.3f}")
    ratio = report["cold_over_remesh_p50"]
    hit_ratio = report["cache_hit_ratio"]
    lines += [f"requests {report['requests']}, errors {report['errors']}, "
              f"wall {report['wall_s']:.1f} s, throughput {report['throughput_rps']:.2f} req/s",
              f"cache hit ratio {hit_ratio:.3f}" if hit_ratio is not None else "cache hit ratio -",
              f"cold upload+mesh / re-mesh from cache (p50): {ratio:.2f}x" if ratio else
              "cold upload+mesh / re-mesh: -",
              "server stage means (s): " + ", ".join(
                  f"{k} {v:.3f}" for k, v in sorted(report["server_stage_mean_s"].items()))]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
