"""A survey-sized LAZ (UTM coordinates, RGB) through `surfr reconstruct` and through
`POST /v1/jobs` on real workers: peak memory per process, progress, colours, coordinates.

    python -m bench.survey [--points 20000000] [--resolution 48] [--workers 2] [--one-worker]
                           [--pairs 1] [--out bench/results/survey.json]

The survey is the yard of ``bench.scenes`` scanned by its terrestrial scanner to ``--points``,
moved to UTM-like coordinates (``UTM``) and coloured with a 1 m checkerboard (``checker``), then
written as LAZ by laspy at millimetre scale. *cli*: `surfr reconstruct survey.laz mesh.ply` in a
pseudo-terminal (its progress bar is read from it; peak memory from its ``--verbose`` lines). *jobs*:
a real ``redis-server``, ``--workers`` one-thread `surfr worker` processes and a `surfr serve`
process; the LAZ is streamed to ``POST /v1/jobs`` and polled until it ends (the progress figures
are recorded); each process's peak resident memory is read before it is stopped. Checked on
the results: the job's GLB and the CLI's PLY (and an OBJ written from it) reloaded agree to
1 mm and lie on the scan; the vertices carry the checkerboard's colours.
"""
from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import logging
import os
import pty
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.jobs import peak_rss_mb

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
log = logging.getLogger("bench.survey")

UTM = np.array([512345.0, 4212345.0, 150.0])
"""Where the survey is moved to: an easting, northing and height as a UTM survey has them."""
SQUARE_M = 1.0
COLOURS = np.array([[200, 60, 40], [40, 90, 200]], dtype=np.uint16)
"""The checkerboard's two colours (8-bit values)."""
EDGE_M = 0.08
"""Vertices this close to a square's edge are not checked (colours blend across it)."""


def checker(points: np.ndarray) -> np.ndarray:
    """0 or 1 per point [P, 3] (relative to ``UTM``): its checkerboard square's colour."""
    squares = np.floor(points[:, :2] / SQUARE_M).astype(np.int64)
    return (squares.sum(axis=1) % 2).astype(np.int64)


def write_survey(path: Path, points: int) -> dict:
    """The survey LAZ of ``points`` points or more; what the JSON records about it."""
    import laspy

    from bench.scenes import scan_scene

    _, scan, info = scan_scene("yard", quick=False, points=points)
    local = scan.points
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.offsets, header.scales = UTM, np.array([0.001, 0.001, 0.001])
    las = laspy.LasData(header)
    las.x, las.y, las.z = local[:, 0] + UTM[0], local[:, 1] + UTM[1], local[:, 2] + UTM[2]
    rgb = COLOURS[checker(local)] * 257
    las.red, las.green, las.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    las.write(str(path))
    return {"points": len(local), "size_m": info["size_m"], "objects": info["objects"],
            "laz_mb": round(path.stat().st_size / 2**20, 1)}


def run_cli(survey: Path, out: Path, resolution: int, threads: int) -> dict:
    """`surfr reconstruct` in a pseudo-terminal: seconds, peak MB, the bar's frames."""
    import fcntl
    import struct
    import termios

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))  # 120 wide
    start = time.perf_counter()
    process = subprocess.Popen([sys.executable, "-m", "surfr.cli", "reconstruct", str(survey),
                                "-o", str(out), "--resolution", str(resolution), "--threads",
                                str(threads), "--verbose"], cwd=REPO, stdin=slave, stdout=slave,
                               stderr=slave)
    os.close(slave)
    screen = bytearray()

    def read() -> None:
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:
                return
            if not data:
                return
            screen.extend(data)
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    _, status, _ = os.wait4(process.pid, 0)
    seconds = time.perf_counter() - start
    reader.join(timeout=5)
    os.close(master)
    text = screen.decode(errors="replace")
    frames = [f.strip() for f in re.split(r"[\r\n]", text) if "tiles" in f or "it/s" in f]
    tile_frames = [f for f in frames if re.search(r"\d+/\d+ tiles", f)]
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"surfr reconstruct failed: {text[-2000:]}")
    # the command's own figure (VmHWM): the kernel's rusage of a child started from this big
    # process keeps this process's peak from before the child's exec
    peaks = re.findall(r"\(peak memory(?: so far)?: (\d+) MiB\)", text)
    stage_peaks = dict(re.findall(r"surfr.cli: (\w[\w ]*) \(peak memory so far: (\d+) MiB\)",
                                  text))
    return {"seconds": round(seconds, 1), "peak_mb": float(peaks[-1]) if peaks else None,
            "peak_mb_before_stage": {k: int(v) for k, v in stage_peaks.items()},
            "bar_frames": len(frames), "tile_frames": len(tile_frames),
            "stages_seen": sorted({s for s in ("read", "encode", "mesh", "colour", "write")
                                   if re.search(rf"\b{s}\b", text)}),
            "last_tile_frame": tile_frames[-1] if tile_frames else None}


def run_jobs(survey: Path, folder: Path, resolution: int, workers: int) -> dict:
    """The LAZ through `surfr serve` and ``workers`` `surfr worker` processes on Redis."""
    import httpx

    from bench.chaos import free_port, stop, wait_for
    from bench.jobs import Deployment

    deployment = Deployment(workers, 1, folder)
    port = free_port()
    env = {**os.environ, "SURFR_REDIS_URL": deployment.redis_url, "SURFR_SPOOL_DIR": str(folder),
           "SURFR_THREADS": "1", "SURFR_WARM_UP": "false"}
    api_log = open(folder / "api.log", "wb")
    api = subprocess.Popen([sys.executable, "-m", "surfr.cli", "serve", "--port", str(port)],
                           cwd=REPO, env=env, stdout=api_log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_for(url)
        progress: list[dict] = []
        start = time.perf_counter()

        def body():
            with open(survey, "rb") as file:
                while chunk := file.read(1 << 20):
                    yield chunk
        answer = httpx.post(f"{url}/v1/jobs", params={"resolution": resolution, "format": "glb",
                                                      "input_format": "laz"},
                            content=body(), timeout=600)
        answer.raise_for_status()
        submitted = time.perf_counter() - start
        job_id = answer.json()["id"]
        while True:
            state = httpx.get(f"{url}/v1/jobs/{job_id}", timeout=30).json()
            if not progress or state["progress"] != progress[-1]:
                progress.append(state["progress"])
            if state["state"] in ("finished", "failed", "cancelled"):
                break
            time.sleep(1.0)
        seconds = time.perf_counter() - start
        if state["state"] != "finished":
            raise RuntimeError(f"the job ended {state['state']}: {state.get('error')}")
        data = httpx.get(f"{url}/v1/jobs/{job_id}/result", timeout=120).content
        worker_seconds = state["result"].get("seconds")
        peaks = {name: round(peak_rss_mb(pid), 1) for name, pid in deployment.pids().items()}
        peaks["api"] = round(peak_rss_mb(api.pid), 1)
    finally:
        stop(api)
        api_log.close()
        deployment.close()
    (folder / f"mesh-{workers}.glb").write_bytes(data)
    last = progress[-1]
    meshing = [p for p in progress if p.get("tiles_total")]
    return {"seconds": round(seconds, 1), "upload_s": round(submitted, 1),
            "job_s": round(seconds - submitted, 1), "worker_seconds": worker_seconds,
            "peak_mb": peaks, "tiles": last.get("tiles_total"),
            "tiles_by_worker": last.get("workers"),
            "progress_reports": len(progress), "stages_seen": sorted({p["stage"] for p in progress}),
            "meshing_reports": len(meshing),
            "etas_seen": sum(p.get("eta_s") is not None for p in meshing),
            "faces": state["result"]["faces"], "sha256": hashlib.sha256(data).hexdigest()}


def pair_row(two: dict, one: dict) -> dict:
    """One pair of runs: each one's seconds (from the upload, and after it) and their ratio."""
    return {"two_seconds": two["seconds"], "one_seconds": one["seconds"],
            "two_job_s": two["job_s"], "one_job_s": one["job_s"],
            "ratio": round(two["seconds"] / one["seconds"], 3),
            "same_bytes": two["sha256"] == one["sha256"]}


def load_vertices(path: Path) -> tuple[np.ndarray, np.ndarray | None, int]:
    """A mesh file's float64 vertices (world frame), their colours and its face count."""
    import trimesh

    loaded = trimesh.load(str(path), process=False)
    mesh = loaded.dump(concatenate=True) if isinstance(loaded, trimesh.Scene) else loaded
    colours = getattr(mesh.visual, "vertex_colors", None)
    return (np.asarray(mesh.vertices, dtype=np.float64),
            None if colours is None else np.asarray(colours)[:, :3], len(mesh.faces))


def check_meshes(folder: Path, scan_points: np.ndarray) -> dict:
    """The GLB (job), the PLY (CLI) and an OBJ written from the PLY: agreement and colours."""
    import trimesh
    from scipy.spatial import cKDTree

    from surfr.io.formats import write_mesh
    from surfr.result import Mesh

    ply = trimesh.load(str(folder / "mesh.ply"), process=False)
    mesh = Mesh(vertices=np.asarray(ply.vertices, dtype=np.float64),
                faces=np.asarray(ply.faces), colors=np.asarray(ply.visual.vertex_colors)[:, :3])
    (folder / "mesh.obj").write_bytes(write_mesh(mesh, "obj"))
    reference = np.asarray(ply.vertices, dtype=np.float64)
    tree = cKDTree(reference - UTM)
    out = {}
    for name in ("mesh.glb", "mesh.ply", "mesh.obj"):
        vertices, colours, faces = load_vertices(folder / name)
        gap, _ = tree.query(vertices - UTM, 1, workers=-1)
        local = vertices - UTM
        kind = checker(local)
        phase = np.abs((local[:, :2] / SQUARE_M) - np.round(local[:, :2] / SQUARE_M))
        inner = np.all(phase * SQUARE_M > EDGE_M, axis=1)
        expected = COLOURS[kind].astype(int)
        match = (np.abs(colours.astype(int) - expected).max(axis=1) <= 24
                 if colours is not None else np.zeros(len(vertices), dtype=bool))
        out[name] = {"vertices": len(vertices), "faces": faces,
                     "max_gap_to_ply_mm": round(float(gap.max()) * 1000, 3),
                     "colour_match_share": round(float(match[inner].mean()), 4)}
    rows = np.random.default_rng(0).choice(len(reference), min(len(reference), 200_000), False)
    distance, _ = cKDTree(scan_points - UTM).query(reference[rows] - UTM, 1, workers=-1)
    out["vertex_to_scan_mm"] = {"median": round(float(np.median(distance)) * 1000, 2),
                                "p90": round(float(np.quantile(distance, 0.9)) * 1000, 2)}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=20_000_000)
    parser.add_argument("--resolution", type=int, default=48)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2, help="threads of the CLI")
    parser.add_argument("--one-worker", action="store_true",
                        help="also run the job on one one-thread worker (time ratio, bytes)")
    parser.add_argument("--pairs", type=int, default=1,
                        help="with --one-worker: runs of the two-worker and the one-worker job "
                             "(later pairs alternate the order; the ratio is of the medians)")
    parser.add_argument("--out", type=Path, default=RESULTS / "survey.json")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    folder = Path(tempfile.mkdtemp(prefix="bench-survey-"))
    survey = folder / "survey.laz"
    report = {"date": datetime.date.today().isoformat(), "resolution": args.resolution,
              "survey": write_survey(survey, args.points)}
    log.info("survey: %s", report["survey"])
    report["cli"] = run_cli(survey, folder / "mesh.ply", args.resolution, args.threads)
    log.info("cli: %s", report["cli"])
    report["jobs"] = run_jobs(survey, folder, args.resolution, args.workers)
    log.info("jobs: %s", report["jobs"])
    shutil.copy(folder / f"mesh-{args.workers}.glb", folder / "mesh.glb")
    if args.one_worker:
        one = run_jobs(survey, folder, args.resolution, 1)
        report["one_worker"] = {**one, "same_bytes": one["sha256"] == report["jobs"]["sha256"],
                                "ratio": round(report["jobs"]["seconds"] / one["seconds"], 3),
                                "job_ratio": round(report["jobs"]["job_s"] / one["job_s"], 3)}
        log.info("one worker: %s", report["one_worker"])
        report["pairs"] = [pair_row(report["jobs"], one)]
        for index in range(1, args.pairs):
            order = (1, args.workers) if index % 2 else (args.workers, 1)
            runs = {n: run_jobs(survey, folder, args.resolution, n) for n in order}
            report["pairs"].append(pair_row(runs[args.workers], runs[1]))
            log.info("pair %d: %s", index + 1, report["pairs"][-1])
        report["median_ratio"] = {
            key: round(float(np.median([p[f"two_{key}"] for p in report["pairs"]])
                             / np.median([p[f"one_{key}"] for p in report["pairs"]])), 3)
            for key in ("seconds", "job_s")}
    import laspy

    las = laspy.read(str(survey))
    scan_points = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    del las
    report["meshes"] = check_meshes(folder, scan_points)
    log.info("meshes: %s", report["meshes"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(table(report))
    return 0


def table(report: dict) -> str:
    cli, jobs = report["cli"], report["jobs"]
    shares = jobs["tiles_by_worker"] or {}
    total = sum(shares.values()) or 1
    lines = ["| path | seconds | peak MB per process | tiles | progress |", "|---|---|---|---|---|",
             f"| surfr reconstruct (2 threads) | {cli['seconds']} | {cli['peak_mb']} | "
             f"{cli['last_tile_frame']} | {cli['tile_frames']} bar frames |",
             f"| POST /v1/jobs, {len(shares)} one-thread workers | {jobs['seconds']} | "
             + ", ".join(f"{k[:8]} {v}" for k, v in jobs["peak_mb"].items())
             + f" | {jobs['tiles']} ({', '.join(f'{n / total:.0%}' for n in shares.values())})"
             f" | {jobs['meshing_reports']} reports |"]
    lines.append(f"| vertex to scan | | | | median {report['meshes']['vertex_to_scan_mm']['median']}"
                 f" mm, p90 {report['meshes']['vertex_to_scan_mm']['p90']} mm |")
    if "one_worker" in report:
        one = report["one_worker"]
        lines.append(f"| POST /v1/jobs, 1 one-thread worker | {one['seconds']} | "
                     + ", ".join(f"{k[:8]} {v}" for k, v in one["peak_mb"].items())
                     + f" | {one['tiles']} | two/one {one['ratio']} (after the upload "
                     f"{one['job_ratio']}), same bytes {one['same_bytes']} |")
    if "median_ratio" in report:
        ratios = ", ".join(str(p["ratio"]) for p in report["pairs"])
        lines.append(f"| {len(report['pairs'])} pairs of runs | | | | two/one of the medians "
                     f"{report['median_ratio']['seconds']} (after the upload "
                     f"{report['median_ratio']['job_s']}); each pair {ratios} |")
    for name, row in report["meshes"].items():
        if isinstance(row, dict) and "faces" in row:
            lines.append(f"| {name} | | | {row['faces']} faces | gap {row['max_gap_to_ply_mm']}"
                         f" mm, colours {row['colour_match_share']:.1%} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
