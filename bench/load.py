"""Load test: N concurrent clients against a real uvicorn service on loopback.

    python -m bench.load [--clients 4] [--clouds 8] [--remeshes 2] [--resolution 64]
                         [--points 3000] [--time-limit 600] [--url http://127.0.0.1:8000]
                         [--out bench/results/load.json]

Without ``--url`` it starts ``uvicorn surfr.api.app:app`` on a free 127.0.0.1 port (in-process
cache, ``SURFR_*`` settings from the environment, with a queue timeout long enough that waiting
for a slot is not an error) and stops it afterwards. ``--clouds`` synthetic clouds (noisy
samples of spheres, tori and boxes, each at its own position and scale) are shared out among
``--clients`` threads; for each cloud a client times the cold path (upload, then mesh) and then
``--remeshes`` re-meshes at the same resolution from the cached encoding. Before that, one
untimed warm-up cloud, then one more cloud alone (the unloaded probe) go through the same steps,
so the run gives the cold/re-mesh ratio both without and under contention. The run is bounded:
at most (clouds + 2) × (2 + remeshes) requests, and no new cloud is started after
``--time-limit`` seconds.

Reported, from this one run: errors (any non-2xx or failed request; the exit status is 1 when
there is one), p50/p95/p99 latency per kind of request, throughput, the cache hit ratio of the
loaded phase as the clients saw it (an upload hits when it answers ``cached: true``, a mesh when
it finds its id; this holds behind a load balancer too), cold upload+mesh against a re-mesh from
the cache as the ratio of their medians, and the mean engine stage times from the /metrics of
the service that answers the scrape (behind a balancer: one replica's).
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
PROBE = "unloaded: "
"""Prefix of the kinds timed in the unloaded probe."""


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
            [sys.executable, "-m", "uvicorn", "surfr.api.app:app", "--host", "127.0.0.1",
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


def scrape_stages(url: str) -> dict[str, float]:
    """Stage-time sums and counts from /metrics."""
    text = httpx.get(f"{url}/metrics", timeout=10).text
    values: dict[str, float] = defaultdict(float)
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name in ("surfr_stage_seconds_sum", "surfr_stage_seconds_count"):
                values[f"{sample.name}:{sample.labels['stage']}"] += sample.value
    return values


class Recorder:
    def __init__(self) -> None:
        self.latencies: dict[str, list[float]] = defaultdict(list)
        self.errors: list[str] = []
        self.requests = 0
        self.cache_hits = self.cache_misses = 0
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

    def lookup(self, hit: bool) -> None:
        with self._lock:
            if hit:
                self.cache_hits += 1
            else:
                self.cache_misses += 1


def run_client(url: str, clouds: list[bytes], args: argparse.Namespace, deadline: float,
               recorder: Recorder, progress: tqdm | None, prefix: str = "") -> None:
    """Each cloud: upload, mesh (together: the cold path), then re-mesh from the cache."""
    mesh_params = {"resolution": args.resolution, "format": "glb"}
    with httpx.Client(base_url=url, timeout=args.time_limit + 60) as client:
        for data in clouds:
            if time.monotonic() > deadline:
                return
            start = time.perf_counter()
            uploaded = recorder.request(client, prefix + "upload", "POST", "/v1/clouds",
                                        params={"format": "npy"}, content=data,
                                        headers={"content-type": "application/octet-stream"})
            if uploaded is None:
                continue
            recorder.lookup(uploaded.json()["cached"])
            mesh_path = f"/v1/clouds/{uploaded.json()['id']}/mesh"
            for attempt in range(1 + args.remeshes):
                kind = "mesh (cold)" if attempt == 0 else "re-mesh (cache)"
                meshed = recorder.request(client, prefix + kind, "GET", mesh_path,
                                          params=mesh_params)
                recorder.lookup(meshed is not None)
                if meshed is None:
                    break
                if attempt == 0:
                    recorder.add(prefix + "cold upload+mesh", time.perf_counter() - start)
            if progress is not None:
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

    clouds = [npy(synthetic_cloud(i, args.points)) for i in range(args.clouds + 2)]
    warm_up_cloud, probe_cloud, clouds = clouds[-2], clouds[-1], clouds[:-2]
    process = None
    if args.url:
        url = args.url.rstrip("/")
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        process, url = start_service(args.out.with_suffix(".service.log"))
    try:
        ready = httpx.get(f"{url}/readyz", timeout=10).json()
        # Untimed: the first encoder and decoder runs pay one-off allocation costs.
        run_client(url, [warm_up_cloud], args, time.monotonic() + args.time_limit, Recorder(),
                   None)
        probe = Recorder()
        run_client(url, [probe_cloud], args, time.monotonic() + args.time_limit, probe, None,
                   prefix=PROBE)
        before = scrape_stages(url)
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
        after = scrape_stages(url)
    finally:
        if process is not None:
            process.terminate()
            process.wait(timeout=30)

    delta = {key: after.get(key, 0.0) - before.get(key, 0.0) for key in after}
    stats = {kind: percentiles(recorder.latencies[kind]) for kind in KINDS}
    stats.update({PROBE + kind: percentiles(probe.latencies[PROBE + kind]) for kind in KINDS})
    lookups = recorder.cache_hits + recorder.cache_misses

    def ratio(prefix: str) -> float | None:
        cold, warm = stats[prefix + "cold upload+mesh"], stats[prefix + "re-mesh (cache)"]
        return cold["p50_s"] / warm["p50_s"] if cold.get("n") and warm.get("n") else None

    stages = {key.split(":", 1)[1]: delta[key] / delta[key.replace("_sum", "_count")]
              for key in delta if key.startswith("surfr_stage_seconds_sum:")
              and delta.get(key.replace("_sum", "_count"))}
    report = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "load_average_1_5_15min": os.getloadavg()},
        "service": url, "model_version": ready.get("model_version"),
        "cache_backend": ready.get("cache", {}).get("backend"),
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "requests": recorder.requests + probe.requests,
        "errors": len(recorder.errors) + len(probe.errors),
        "error_samples": (probe.errors + recorder.errors)[:10], "wall_s": wall,
        "throughput_rps": recorder.requests / wall,
        "clouds_completed": stats["cold upload+mesh"].get("n", 0),
        "cache_hit_ratio": recorder.cache_hits / lookups if lookups else None,
        "cache_hits": recorder.cache_hits, "cache_misses": recorder.cache_misses,
        "cold_over_remesh_p50": ratio(""),
        "cold_over_remesh_p50_unloaded": ratio(PROBE),
        "latency": stats,
        "server_stage_mean_s": stages,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(format_table(report))
    print(f"wrote {args.out}")
    return 1 if report["errors"] else 0


def format_table(report: dict) -> str:
    load = ", ".join(f"{x:.1f}" for x in report["machine"]["load_average_1_5_15min"])
    lines = [f"machine: {report['machine']['cpus']} CPUs, load average {load} (1/5/15 min)",
             f"SurfR load: {report['config']['clients']} clients, {report['clouds_completed']}/"
             f"{report['config']['clouds']} clouds of {report['config']['points']} points, "
             f"resolution {report['config']['resolution']}, cache {report['cache_backend']}",
             f"{'request':<30}{'n':>5}{'p50 s':>9}{'p95 s':>9}{'p99 s':>9}{'max s':>9}"]
    for kind, s in report["latency"].items():
        if s.get("n"):
            lines.append(f"{kind:<30}{s['n']:>5}{s['p50_s']:>9.3f}{s['p95_s']:>9.3f}"
                         f"{s['p99_s']:>9.3f}{s['max_s']:>9.3f}")
    def times(value: float | None) -> str:
        return f"{value:.2f}x" if value else "-"

    hit_ratio = report["cache_hit_ratio"]
    lines += [f"requests {report['requests']}, errors {report['errors']}, loaded phase: "
              f"wall {report['wall_s']:.1f} s, throughput {report['throughput_rps']:.2f} req/s",
              f"cache hit ratio (loaded phase) {hit_ratio:.3f}" if hit_ratio is not None
              else "cache hit ratio -",
              "cold upload+mesh / re-mesh from cache (p50): "
              f"{times(report['cold_over_remesh_p50'])} under load, "
              f"{times(report['cold_over_remesh_p50_unloaded'])} unloaded",
              "server stage means (s): " + ", ".join(
                  f"{k} {v:.3f}" for k, v in sorted(report["server_stage_mean_s"].items()))]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
