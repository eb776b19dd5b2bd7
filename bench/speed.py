"""Where SurfR's time goes, per resolution: cold (encode + mesh) and from an Encoding (re-mesh).

    python -m bench.speed [--data ../shared/data] [--resolutions 64,128,256] [--limit 4]
                          [--repeats 3] [--out bench/results/speed.json]

On the first ``--limit`` famous no-noise clouds, ``--repeats`` times each: encode the cloud, mesh it
(cold = encode + mesh), then mesh the same Encoding again (re-mesh, what a cached request costs).
Every figure is the median over clouds × repeats. Stages: encode (timed here) and the engine's
own stage timings (kNN, decode, sign propagation, marching cubes, the rest as "other").

Decoder efficiency: queries/s is decoder queries ÷ decode seconds; achieved GFLOP/s multiplies it
by the decoder graph's FLOPs per query (``bench.flops``), and is divided by the float32 matmul peak
measured in the same run. One untimed encode + mesh first takes the sessions' first-run costs
(allocation, kernel selection) out of the figures.
"""
from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import platform
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.flops import decoder_flops, matmul_peak_gflops
from bench.testsets import DEFAULT_DATA, RESULTS, cloud_path, load_cloud, shape_names

log = logging.getLogger("surfr.bench.speed")

STAGES: tuple[str, ...] = ("knn", "decode", "sign_propagation", "marching_cubes")
"""The engine's stage timings shown in their own columns; any other stage is summed as "other"."""

TARGETS: dict[int, dict[str, float]] = {64: {"cold": 0.2}, 128: {"cold": 1.0, "remesh": 0.6},
                                        256: {"cold": 5.0}}
"""DESIGN.md §7, seconds on 2 CPU cores."""


def mesh_figures(result, seconds: float) -> dict:
    """Stage seconds of one mesh call (its total measured here) and its decoder query count."""
    stages = {stage: float(result.timings.get(stage, 0.0)) for stage in STAGES}
    stages["other"] = max(seconds - sum(stages.values()), 0.0)
    return {"seconds": seconds, "stages": stages, "queries": int(result.num_queries)}


def time_resolution(engine, clouds: dict[str, np.ndarray], resolution: int, repeats: int,
                    progress: tqdm) -> list[dict]:
    runs = []
    for shape, points in clouds.items():
        for repeat in range(repeats):
            start = time.perf_counter()
            encoding = engine.encode(points)
            encode_seconds = time.perf_counter() - start
            start = time.perf_counter()
            cold = engine.mesh(encoding, resolution)
            cold_mesh = mesh_figures(cold, time.perf_counter() - start)
            start = time.perf_counter()
            remesh = engine.mesh(encoding, resolution)
            remesh_mesh = mesh_figures(remesh, time.perf_counter() - start)
            runs.append({"shape": shape, "repeat": repeat, "points": len(points),
                         "encode": encode_seconds, "cold": encode_seconds + cold_mesh["seconds"],
                         "cold_mesh": cold_mesh, "remesh": remesh_mesh,
                         "faces": len(remesh.faces)})
            progress.update()
    return runs


def summarise(resolution: int, runs: list[dict], flops_per_query: float,
              peak_gflops: float) -> dict:
    """Medians over clouds × repeats; decoder rates over every mesh call (cold and re-mesh)."""
    meshes = [run[key] for run in runs for key in ("cold_mesh", "remesh")]
    queries = sum(m["queries"] for m in meshes)
    decode_seconds = sum(m["stages"]["decode"] for m in meshes)
    queries_per_s = queries / decode_seconds if decode_seconds > 0 else float("nan")
    achieved = flops_per_query * queries_per_s / 1e9
    return {
        "resolution": resolution,
        "cold": float(np.median([run["cold"] for run in runs])),
        "remesh": float(np.median([run["remesh"]["seconds"] for run in runs])),
        "stages": {"encode": float(np.median([run["encode"] for run in runs])),
                   **{stage: float(np.median([m["stages"][stage] for m in meshes]))
                      for stage in (*STAGES, "other")}},
        "queries": float(np.median([m["queries"] for m in meshes])),
        "faces": float(np.median([run["faces"] for run in runs])),
        "decoder_queries_per_s": queries_per_s,
        "decoder_gflops": achieved,
        "decoder_share_of_peak": achieved / peak_gflops,
        "targets": TARGETS.get(resolution, {}),
    }


def format_table(rows: list[dict], peak_gflops: float, flops_per_query: float) -> str:
    header = (f"{'res':>4} {'encode':>7} {'knn':>6} {'decode':>7} {'signs':>6} {'mcubes':>7} "
              f"{'other':>6} {'cold':>6} {'remesh':>7} {'queries':>8} {'q/s':>8} {'GFLOP/s':>8} "
              f"{'%peak':>6}  targets")
    lines = [f"medians, seconds; decoder {flops_per_query / 1e6:.2f} MFLOP/query; "
             f"float32 matmul peak {peak_gflops:.1f} GFLOP/s", header, "-" * len(header)]
    for row in rows:
        s = row["stages"]
        targets = ", ".join(f"{k} ≤ {v:g} s" for k, v in row["targets"].items())
        lines.append(f"{row['resolution']:>4} {s['encode']:7.3f} {s['knn']:6.3f} {s['decode']:7.3f} "
                     f"{s['sign_propagation']:6.3f} {s['marching_cubes']:7.3f} {s['other']:6.3f} "
                     f"{row['cold']:6.3f} {row['remesh']:7.3f} {row['queries']:8.0f} "
                     f"{row['decoder_queries_per_s']:8.0f} {row['decoder_gflops']:8.1f} "
                     f"{100 * row['decoder_share_of_peak']:5.1f}%  {targets}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA,
                        help="the shared data folder holding testsets/ (default: %(default)s)")
    parser.add_argument("--resolutions", default="64,128,256")
    parser.add_argument("--limit", type=int, default=4, help="famous no-noise clouds to time")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--artifacts", type=Path, default=None,
                        help="a folder of exported graphs and model.json to time instead of the "
                             "shipped model_artifacts (e.g. a candidate export)")
    parser.add_argument("--precision", choices=["fp32", "int8"], default="fp32",
                        help="decoder graph")
    parser.add_argument("--out", type=Path, default=RESULTS / "speed.json")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        resolutions = [int(r) for r in args.resolutions.split(",")]
    except ValueError:
        raise SystemExit(f"--resolutions takes comma-separated integers, not {args.resolutions!r}")

    from service.engine import Engine, load_artifacts
    engine = Engine(args.artifacts, decoder_precision=args.precision)
    clouds = {shape: load_cloud(cloud_path(args.data, "famous", "no-noise", shape))
              for shape in shape_names(args.data, "famous", args.limit)}
    flops = decoder_flops(load_artifacts(args.artifacts)[1]["decoder"])
    peak = matmul_peak_gflops()
    log.info("decoder: %.2f MFLOP/query; float32 matmul peak %.1f GFLOP/s",
             flops.per_query / 1e6, peak)

    engine.mesh(engine.encode(next(iter(clouds.values()))), min(resolutions))
    progress = tqdm(total=len(resolutions) * len(clouds) * args.repeats, desc="runs", unit="run")
    rows, runs = [], {}
    for resolution in resolutions:
        runs[resolution] = time_resolution(engine, clouds, resolution, args.repeats, progress)
        rows.append(summarise(resolution, runs[resolution], flops.per_query, peak))
    progress.close()
    peak_after = matmul_peak_gflops()

    print(format_table(rows, peak, flops.per_query))
    result = {
        "meta": {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                 "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                             "processor": platform.processor()},
                 "model": {"version": engine.model_version,
                           "artifacts": str(args.artifacts or "model_artifacts"),
                           "training": engine.model_card.get("training", {})},
                 "clouds": {shape: len(points) for shape, points in clouds.items()},
                 "repeats": args.repeats,
                 "float32_matmul_peak_gflops": peak,
                 "float32_matmul_peak_gflops_after": peak_after,
                 "decoder_flops_per_query": flops.per_query,
                 "decoder_flops_nodes": flops.nodes},
        "resolutions": rows,
        "runs": {str(r): v for r, v in runs.items()},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    log.info("wrote %s", args.out)


if __name__ == "__main__":
    main()
