"""Scene benchmark: SurfR and Open3D screened Poisson on terrestrial scans of procedural scenes.

    python -m bench.scenes [--scenes yard,room] [--points 1000000] [--voxel-cm 3 | --resolution 64]
                           [--methods poisson,surfr] [--out bench/results/scenes.json] [--quick]

Builds each scene from its benchmark seed (``training.scenes``, benchmark split), scans it with
the terrestrial scanner (``training.scene_scanner``) at the angular step that gives at least
``--points`` points, and runs each method on the cloud in its own subprocess, so its wall
seconds (from the cloud in memory to the mesh) and its peak resident memory (the child's
``ru_maxrss``, imports included) are its own. Every mesh is scored against the scene's open
truth surface with ``training.scene_metrics`` (accuracy, completeness, F at 2 and 5 cm). A
method that crashes, times out or returns an empty mesh is a failure row, never a skipped one.

- ``poisson``: Open3D screened Poisson at depth ``POISSON_DEPTH``, normals from
  ``NORMAL_NEIGHBOURS`` neighbours oriented towards the scanner station nearest each point
  (the stations are more than SurfR is given), the ``DENSITY_TRIM_QUANTILE`` lowest-density
  vertices trimmed.
- ``surfr``: the public Python API, ``Engine().mesh(Engine().encode(points), R)``, points only.
  A scene is tiled, and R is the resolution whose voxel is the scene's ``SceneSetup.voxel``
  (``TilePlan.resolution_for_voxel``; ``--voxel-cm`` for another) unless ``--resolution`` gives
  R itself (voxels along a tile's span).

``--quick`` builds smaller scenes (``QUICK_SIZES``), scans ~``QUICK_POINTS`` points and writes
next to the full results (``scenes_quick.json``) unless ``--out`` is given.
"""
from __future__ import annotations

import argparse
import datetime
import json
import logging
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

if TYPE_CHECKING:   # the parent imports these when it runs: a child's memory is its method's
    from training import scene_scanner, scenes

log = logging.getLogger("surfr.bench.scenes")

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
METHODS: tuple[str, ...] = ("poisson", "surfr")
DEFAULT_POINTS: int = 1_000_000
QUICK_POINTS: int = 100_000
CHILD_TIMEOUT_S: float = 1800.0
SCAN_STREAM: int = 1
"""The scan's random stream: ``default_rng([scene seed, SCAN_STREAM])``."""

POISSON_DEPTH: int = 10
NORMAL_NEIGHBOURS: int = 16
DENSITY_TRIM_QUANTILE: float = 0.02


@dataclass(frozen=True)
class SceneSetup:
    """A benchmark scene: its kind, which benchmark seed (``training.scenes.benchmark_seed``),
    its size (None: the kind's default) and its station count."""

    kind: str
    seed_index: int
    size: float | None
    stations: int
    voxel: float
    """SurfR's voxel (m): what a user meshing such a scene would ask for."""


SCENES: dict[str, SceneSetup] = {
    "yard": SceneSetup("yard", 0, None, 6, 0.06),  # at 3 cm: 3.7x Poisson's time (docs/results.md)
    "room": SceneSetup("room", 1, None, 3, 0.02),
}
QUICK_SIZES: dict[str, float] = {"yard": 12.0, "room": 4.5}
QUICK_STATIONS: dict[str, int] = {"yard": 3, "room": 2}


# --- the methods (run in the child process) ----------------------------------------------------

def run_poisson(points: np.ndarray, stations: np.ndarray, resolution: int | None,
                voxel: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """Screened Poisson with normals oriented towards the nearest station (``resolution`` and
    ``voxel`` are SurfR's and unused here)."""
    import open3d as o3d
    from scipy.spatial import cKDTree
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=NORMAL_NEIGHBOURS))
    normals = np.asarray(cloud.normals)
    _, nearest = cKDTree(stations).query(points, k=1)
    flip = ((stations[nearest] - points) * normals).sum(axis=1) < 0
    normals[flip] *= -1
    cloud.normals = o3d.utility.Vector3dVector(normals)
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        cloud, depth=POISSON_DEPTH)
    densities = np.asarray(densities)
    if len(densities):
        mesh.remove_vertices_by_mask(densities < np.quantile(densities, DENSITY_TRIM_QUANTILE))
    return (np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, np.int64),
            {"api": f"open3d {o3d.__version__}"})


def run_surfr(points: np.ndarray, stations: np.ndarray, resolution: int | None, voxel: float,
              artifacts: Path | None = None, tile_above_points: int | None = None,
              grid_shift: str | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """SurfR through its public Python API, from the points alone, at ``resolution`` or, when
    that is None, at the resolution whose voxel is ``voxel`` (``artifacts``: another exported
    model; ``tile_above_points``: tile smaller clouds than the default; ``grid_shift``: "x,y,z"
    shares of a core the tile grid moves by, ``TileOptions.grid_shift``)."""
    import surfr
    tiles = surfr.TileOptions()
    if tile_above_points is not None:
        tiles = tiles.replace(tile_above_points=tile_above_points)
    if grid_shift is not None:
        tiles = tiles.replace(grid_shift=parse_shift(grid_shift))
    engine = surfr.Engine(artifacts=artifacts, tiles=tiles)
    encoding = engine.encode(points)
    if resolution is None:
        resolution = surfr.resolution_for_voxel(encoding, voxel)
    mesh = engine.mesh(encoding, resolution)
    return (np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, np.int64),
            {"api": "surfr.Engine", "resolution": resolution,
             "voxel": mesh.tiles["voxel"] if mesh.tiles else None})


def parse_shift(text: str) -> tuple[float, float, float]:
    """``TileOptions.grid_shift`` from "x,y,z"."""
    shares = tuple(float(part) for part in text.split(","))
    if len(shares) != 3:
        raise ValueError(f"--grid-shift takes three shares of a core, x,y,z; got {text!r}")
    return shares


RUNNERS = {"poisson": run_poisson, "surfr": run_surfr}


def child_main(method: str, cloud: Path, mesh_out: Path, resolution: int | None, voxel: float,
               surfr_options: dict) -> int:
    """Load the cloud, run one method, write its mesh, seconds and peak memory."""
    data = np.load(cloud)
    points, stations = data["points"], data["stations"]
    start = time.perf_counter()
    options = surfr_options if method == "surfr" else {}
    vertices, faces, extra = RUNNERS[method](points, stations, resolution, voxel, **options)
    seconds = time.perf_counter() - start
    np.savez(mesh_out, vertices=vertices, faces=faces, seconds=seconds,
             meta=json.dumps(extra),
             ru_maxrss_kib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    return 0


# --- the parent --------------------------------------------------------------------------------

def run_child(method: str, cloud: Path, folder: Path, resolution: int | None, voxel: float,
              timeout: float, extra_args: tuple[str, ...] = ()) -> dict:
    """One method in a fresh process: its mesh and figures, or a failure reason."""
    mesh_out = folder / f"{method}_mesh.npz"
    stderr_path = folder / f"{method}.stderr"
    command = [sys.executable, "-m", "bench.scenes", "--child", method, "--cloud", str(cloud),
               "--mesh-out", str(mesh_out), "--voxel-cm", str(voxel * 100), *extra_args]
    if resolution is not None:
        command += ["--resolution", str(resolution)]
    start = time.perf_counter()
    with open(stderr_path, "wb") as stderr:
        child = subprocess.Popen(command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=stderr)
        deadline = start + timeout
        while True:
            pid, status, usage = os.wait4(child.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() > deadline:
                child.kill()
                _, status, usage = os.wait4(child.pid, 0)
                child.returncode = -9
                return {"failure": f"timed out after {timeout:.0f} s",
                        "peak_mb": usage.ru_maxrss * 1024 / 1e6,
                        "process_seconds": time.perf_counter() - start}
            time.sleep(0.2)
    child.returncode = os.waitstatus_to_exitcode(status)
    record = {"peak_mb": usage.ru_maxrss * 1024 / 1e6,
              "process_seconds": time.perf_counter() - start}
    if child.returncode != 0 or not mesh_out.exists():
        lines = stderr_path.read_text(errors="replace").strip().splitlines()
        last = lines[-1] if lines else "no output"   # the exception, when Python raised one
        return {**record, "failure": f"exit {child.returncode}: {last}"}
    mesh = np.load(mesh_out)
    return {**record, "vertices": mesh["vertices"], "faces": mesh["faces"],
            "seconds": float(mesh["seconds"]), **json.loads(str(mesh["meta"]))}


def scan_scene(name: str, quick: bool, points: int) -> tuple[scenes.Scene, scene_scanner.Scan,
                                                              dict]:
    """The benchmark scene ``name``, its terrestrial scan of at least ``points`` points, and
    what the JSON records about both."""
    from training import scene_scanner, scenes
    setup = SCENES[name]
    size = QUICK_SIZES[name] if quick else setup.size
    stations = QUICK_STATIONS[name] if quick else setup.stations
    seed = scenes.benchmark_seed(setup.seed_index)
    scene = scenes.build_scene(setup.kind, seed, size, split=scenes.BENCHMARK)
    rng = np.random.default_rng([seed, SCAN_STREAM])
    scan, config = scene_scanner.scan_to_count(scene, stations, points, rng)
    info = {"kind": setup.kind, "seed": seed, "size_m": scene.size,
            "objects": sorted(name for name in scene.solids if name not in ("ground", "shell")),
            "truth_area_m2": float(scene.truth.area), "points": len(scan.points),
            "stations": scan.stations.round(4).tolist(), "scanner": asdict(config)}
    return scene, scan, info


def json_safe(value: object) -> object:
    """``value`` with NaN floats as null, so the JSON is standard (NaN marks a failure)."""
    if isinstance(value, dict):
        return {key: json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(item) for item in value]
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def table(rows: list[dict]) -> str:
    from training import scene_metrics
    labels = [scene_metrics.tau_label(tau) for tau in scene_metrics.F_SCORE_TAUS]
    header = (f"{'scene':<6} {'method':<8} {'points':>9} {'accuracy cm':>11} "
              f"{'completeness cm':>15} " + " ".join(f"{'F@' + label:>7}" for label in labels)
              + f" {'seconds':>8} {'peak MB':>8}")
    lines = [header, "-" * len(header)]
    for row in rows:
        line = (f"{row['scene']:<6} {row['method']:<8} {row['points']:>9} "
                f"{row['accuracy_cm']:>11.2f} {row['completeness_cm']:>15.2f} "
                + " ".join(f"{row[f'f_score@{label}']:>7.3f}" for label in labels)
                + f" {row['seconds']:>8.1f} {row['peak_mb']:>8.0f}")
        if row.get("failure"):
            line += f"  FAILED: {row['failure']}"
        lines.append(line)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=",".join(SCENES))
    parser.add_argument("--points", type=int, default=None,
                        help=f"least scan points (default {DEFAULT_POINTS}, quick {QUICK_POINTS})")
    parser.add_argument("--resolution", type=int, default=None,
                        help="SurfR: voxels along a tile's span (default: the scene's voxel)")
    parser.add_argument("--voxel-cm", type=float, default=None,
                        help="SurfR: the voxel in cm, for every scene (default: each "
                             "scene's own, SceneSetup.voxel)")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--timeout", type=float, default=CHILD_TIMEOUT_S,
                        help="seconds one method may run")
    parser.add_argument("--artifacts", type=Path, default=None,
                        help="SurfR: another exported model's folder")
    parser.add_argument("--tile-above-points", type=int, default=None,
                        help="SurfR: tile clouds of more points than this (TileOptions)")
    parser.add_argument("--grid-shift", default=None,
                        help="SurfR: move the tile grid by x,y,z shares of a core "
                             "(TileOptions.grid_shift), a placement the network never saw")
    parser.add_argument("--child", choices=METHODS, help=argparse.SUPPRESS)
    parser.add_argument("--cloud", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--mesh-out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    surfr_options = {"artifacts": args.artifacts, "tile_above_points": args.tile_above_points,
                     "grid_shift": args.grid_shift}
    extra_args = tuple(arg for name, value in surfr_options.items() if value is not None
                       for arg in (f"--{name.replace('_', '-')}", str(value)))
    if args.child:
        return child_main(args.child, args.cloud, args.mesh_out, args.resolution,
                          args.voxel_cm / 100, surfr_options)
    from surfr.options import DEFAULT_TILES
    from training import scene_metrics

    names = [s for s in args.scenes.split(",") if s]
    methods = [m for m in args.methods.split(",") if m]
    for value, known, what in ((names, SCENES, "scene"), (methods, METHODS, "method")):
        unknown = sorted(set(value) - set(known))
        if unknown:
            parser.error(f"unknown {what}(s) {unknown}; choose from {sorted(known)}")
    points = args.points or (QUICK_POINTS if args.quick else DEFAULT_POINTS)
    out = args.out or RESULTS / ("scenes_quick.json" if args.quick else "scenes.json")

    rows, scene_info = [], {}
    progress = tqdm(total=len(names) * len(methods), desc="scene runs", unit="run")
    with tempfile.TemporaryDirectory(prefix="surfr-scenes-") as tmp:
        folder = Path(tmp)
        for name in names:
            log.info("building and scanning the %s", name)
            scene, scan, scene_info[name] = scan_scene(name, args.quick, points)
            cloud = folder / f"{name}_cloud.npz"
            np.savez(cloud, points=scan.points, stations=scan.stations)
            truth = scene_metrics.SceneTruth.from_scan(scene.truth, scan.points)
            scene_info[name]["seen_truth_samples"] = len(truth.seen)
            for method in methods:
                progress.set_postfix_str(f"{name} {method}")
                voxel = SCENES[name].voxel if args.voxel_cm is None else args.voxel_cm / 100
                result = run_child(method, cloud, folder, args.resolution, voxel, args.timeout,
                                   extra_args)
                if "failure" in result:
                    scores = scene_metrics.SceneScores.failed_because(result["failure"])
                else:
                    scores = scene_metrics.score_scene(result["vertices"], result["faces"],
                                                       truth)
                rows.append({"scene": name, "method": method, "points": len(scan.points),
                             "resolution": result.get("resolution"),
                             "voxel_cm": (100 * result["voxel"] if result.get("voxel")
                                          else None),
                             **scores.to_dict(), "seconds": result.get("seconds", math.nan),
                             "peak_mb": result["peak_mb"],
                             "process_seconds": result["process_seconds"],
                             "faces": len(result["faces"]) if "faces" in result else 0,
                             "api": result.get("api")})
                log.info("%s %s: accuracy %.2f cm, completeness %.2f cm, %.1f s, %.0f MB%s",
                         name, method, scores.accuracy_cm, scores.completeness_cm,
                         rows[-1]["seconds"], rows[-1]["peak_mb"],
                         f", failed: {scores.failure}" if scores.failed else "")
                progress.update()
    progress.close()

    report = {"benchmark": "scenes",
              "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "machine": {"cpus": os.cpu_count(), "usable_cpus": len(os.sched_getaffinity(0)),
                          "platform": platform.platform()},
              "settings": {"quick": args.quick, "target_points": points,
                           "surfr_resolution": args.resolution,
                           "surfr_grid_shift": (parse_shift(args.grid_shift)
                                                if args.grid_shift else
                                                list(DEFAULT_TILES.grid_shift)),
                           "surfr_voxel_cm": ({n: 100 * SCENES[n].voxel for n in names}
                                              if args.voxel_cm is None else args.voxel_cm),
                           "poisson": {"depth": POISSON_DEPTH,
                                       "normal_neighbours": NORMAL_NEIGHBOURS,
                                       "orientation": "towards the nearest scanner station",
                                       "density_trim_quantile": DENSITY_TRIM_QUANTILE},
                           "metrics": {"samples": scene_metrics.NUM_SAMPLES,
                                       "box_margin_m": scene_metrics.BOX_MARGIN,
                                       "seen_radius_m": scene_metrics.SEEN_RADIUS,
                                       "f_score_taus_m": list(scene_metrics.F_SCORE_TAUS)}},
              "scenes": scene_info, "rows": rows}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(json_safe(report), indent=1) + "\n")
    print(table(rows))
    log.info("wrote %s", out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
