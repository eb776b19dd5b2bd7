"""Peak and kept memory of one service process for one large upload.

    python -m bench.memory [--points 500000] [--format ply] [--trim both|on|off]
                           [--out bench/results/memory.json]

For each malloc_trim setting (``SURFR_TRIM_MEMORY``) it starts ``uvicorn surfr.api.app:app``
on a free loopback port (one job slot, in-process cache), uploads ``--points`` uniform random
points in a box (binary PLY), then DELETEs it, and reads the
server's ``/proc/<pid>/status`` at each step: VmRSS (resident now) and VmHWM (the peak resident
size since start). Linux only. Another job on the machine (training) does not change these
figures, only the times printed beside them.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
MIB = 2**20


def status_mib(pid: int) -> dict[str, float]:
    """VmRSS and VmHWM of a process, in MiB."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        name, _, value = line.partition(":")
        if name in ("VmRSS", "VmHWM"):
            fields[name] = int(value.split()[0]) / 1024
    return fields


def cloud_file(num_points: int, fmt: str) -> bytes:
    points = np.random.default_rng(0).uniform(-1.0, 1.0, (num_points, 3)).astype("<f4")
    if fmt == "npy":
        import io
        buffer = io.BytesIO()
        np.save(buffer, points)
        return buffer.getvalue()
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {num_points}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n").encode()
    return header + points.tobytes()


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def measure(data: bytes, fmt: str, trim: bool, num_points: int) -> dict:
    port = free_port()
    env = {**os.environ, "SURFR_TRIM_MEMORY": "1" if trim else "0",
           "SURFR_MAX_CONCURRENT_JOBS": "1", "SURFR_QUEUE_TIMEOUT_S": "600",
           "SURFR_MAX_POINTS": str(max(num_points, 500_000))}
    server = subprocess.Popen([sys.executable, "-m", "uvicorn", "surfr.api.app:app",
                               "--host", "127.0.0.1", "--port", str(port)], cwd=REPO, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(600):
            try:
                if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        steps = {"started": status_mib(server.pid)}
        start = time.perf_counter()
        response = httpx.post(f"{url}/v1/clouds", params={"format": fmt}, content=data,
                              headers={"content-type": "application/octet-stream"},
                              timeout=600)
        upload_s = time.perf_counter() - start
        response.raise_for_status()
        steps["after upload"] = status_mib(server.pid)
        httpx.delete(f"{url}/v1/clouds/{response.json()['id']}", timeout=60).raise_for_status()
        time.sleep(1.0)
        steps["after delete"] = status_mib(server.pid)
        return {"trim": trim, "upload_s": round(upload_s, 2),
                "encode_ms": round(response.json()["encode_ms"]), "steps": steps}
    finally:
        server.terminate()
        server.wait(timeout=30)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=500_000)
    parser.add_argument("--format", choices=["ply", "npy"], default="ply")
    parser.add_argument("--trim", choices=["both", "on", "off"], default="both")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "memory.json")
    args = parser.parse_args(argv)
    data = cloud_file(args.points, args.format)
    trims = {"both": [False, True], "on": [True], "off": [False]}[args.trim]
    runs = [measure(data, args.format, trim, args.points) for trim in trims]
    report = {"points": args.points, "format": args.format, "body_bytes": len(data),
              "runs": runs}
    for run in runs:
        steps = run["steps"]
        print(f"malloc_trim {'on ' if run['trim'] else 'off'}: peak (VmHWM) "
              f"{steps['after delete']['VmHWM']:.0f} MiB, resident after upload "
              f"{steps['after upload']['VmRSS']:.0f} MiB, after DELETE "
              f"{steps['after delete']['VmRSS']:.0f} MiB (at start "
              f"{steps['started']['VmRSS']:.0f} MiB); upload {run['upload_s']} s")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
