"""Helpers for the service tests: synthetic clouds and their files, a Redis server and a uvicorn
service process on free loopback ports."""
from __future__ import annotations

import io
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import redis

REPO = Path(__file__).resolve().parents[1]


def sphere_cloud(num_points: int = 2000, radius: float = 2.0,
                 centre: tuple[float, float, float] = (10.0, -5.0, 3.0), seed: int = 0
                 ) -> np.ndarray:
    """Points on a sphere in its own units, float32-exact (so PLY and NPY parse to the same
    numbers and hence the same id)."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(num_points, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return (np.asarray(centre) + radius * directions).astype(np.float32).astype(np.float64)


def ply_bytes(points: np.ndarray, ascii: bool = False) -> bytes:
    """A PLY file of the vertices alone, binary little-endian float32 unless ``ascii``."""
    points = np.asarray(points, dtype=np.float32)
    encoding = "ascii" if ascii else "binary_little_endian"
    header = (f"ply\nformat {encoding} 1.0\nelement vertex {len(points)}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n").encode()
    if ascii:
        return header + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in points.tolist()).encode()
    return header + points.astype("<f4").tobytes()


def npy_bytes(array: np.ndarray, allow_pickle: bool = False) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=allow_pickle)
    return buffer.getvalue()


def xyz_bytes(points: np.ndarray) -> bytes:
    return "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in np.asarray(points).tolist()).encode()


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def wait_until(check, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if check():
            return
        time.sleep(0.1)
    raise TimeoutError(f"{what} not ready within {timeout_s} s")


def wait_for_job(client, job_id: str, timeout_s: float = 120) -> dict:
    """GET /v1/jobs/{id} until the job has ended (finished, failed, cancelled); its body."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        body = client.get(f"/v1/jobs/{job_id}").json()
        if body["state"] in ("finished", "failed", "cancelled"):
            return body
        time.sleep(0.05)
    raise TimeoutError(f"job {job_id} did not end: {body}")


def stop_process(process: subprocess.Popen) -> None:
    """SIGTERM, then SIGKILL after 15 s: a worker finishes its job first."""
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


class RedisServer:
    """A throwaway ``redis-server`` on a loopback port, no persistence."""

    binary = shutil.which("redis-server")

    def __init__(self, port: int | None = None):
        self.port = port or free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self._dir = tempfile.mkdtemp(prefix="surfr-redis-")
        self._process: subprocess.Popen | None = None

    def start(self) -> "RedisServer":
        self._process = subprocess.Popen(
            [self.binary, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
             "--appendonly", "no", "--dir", self._dir],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        client = redis.Redis.from_url(self.url, socket_timeout=0.5)

        def answers() -> bool:
            try:
                return bool(client.ping())
            except redis.RedisError:
                return False

        wait_until(answers, 10, "redis-server")
        client.close()
        return self

    def stop(self) -> None:
        if self._process is not None:
            self._process.terminate()
            self._process.wait(timeout=10)
            self._process = None

    def client(self) -> redis.Redis:
        return redis.Redis.from_url(self.url)

    def close(self) -> None:
        self.stop()
        shutil.rmtree(self._dir, ignore_errors=True)


class ServiceProcess:
    """``uvicorn surfr.api.app:app`` in a subprocess on a free loopback port, configured
    through SURFR_* environment variables like a deployed replica."""

    def __init__(self, env: dict[str, str], log_path: Path):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._log = open(log_path, "wb")
        self._process = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "surfr.api.app:app", "--host", "127.0.0.1",
             "--port", str(self.port)],
            cwd=REPO, env={**os.environ, **env}, stdout=self._log, stderr=subprocess.STDOUT)
        self.log_path = log_path

    def wait_ready(self, timeout_s: float = 120) -> "ServiceProcess":
        def answers() -> bool:
            if self._process.poll() is not None:
                raise RuntimeError(f"the service exited: {self.log_path.read_text()[-2000:]}")
            try:
                return httpx.get(f"{self.url}/healthz", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        wait_until(answers, timeout_s, "the SurfR service")
        return self

    def stop(self) -> None:
        self._process.terminate()
        try:
            self._process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        self._log.close()
