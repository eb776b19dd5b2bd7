"""Where SurfR's time goes, cold and from the caches, against Poisson on the same clouds.

    python -m bench.speed [--data DATA] [--resolutions 64,128,256] [--limit 4]
                          [--repeats 3] [--precisions fp32,int8] [--big-clouds 200000,500000]
                          [--peak-resolutions 512] [--ensemble 2] [--out bench/results/speed.json]

On the first ``--limit`` famous no-noise clouds, ``--repeats`` times each, for each decoder
precision: encode the cloud, then per resolution R with an empty value cache: mesh (cold =
encode + mesh), mesh the same again (the same-resolution re-mesh: values from the cache), and
with the cache emptied again mesh R/2 then time R (R after R/2: only the new values decoded).
``--ensemble N`` adds the test-time ensemble of N: cold (empty cache), after a single-model mesh
at R (its first member's values cached: only the rotated members decode) and again.
Open3D screened Poisson at depth 8 (``bench.poisson``) runs on the same clouds in the same run.
Every figure is the median over clouds × repeats; ratios are of medians in the same run.

``--big-clouds`` encodes clouds of that many points (the first cloud resampled with jitter) and
``--peak-resolutions`` meshes the first cloud at those resolutions, each in a fresh process
warmed up as the service starts (``Engine.warm_up``), to report its seconds, its peak resident
memory (``VmHWM``) and the seconds of the same work again in that process; ``--resolutions ""``
runs only those.

Decoder efficiency: queries/s is decoder queries ÷ decode seconds over the cold meshes; achieved
GFLOP/s multiplies it by the decoder graph's FLOPs per query (``bench.flops``), divided by the
float32 matmul peak measured in the same run. One untimed encode + mesh per engine first takes
the sessions' first-run costs out of the figures.
"""
from __future__ import annotations

import argparse
import datetime
import json
import logging
import multiprocessing
import os
import platform
import resource
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.flops import decoder_flops, matmul_peak_gflops
from bench.testsets import DEFAULT_DATA, RESULTS, cloud_path, load_cloud, shape_names

log = logging.getLogger("surfr.bench.speed")

STAGES: tuple[str, ...] = ("knn", "decode", "sign_propagation", "open_space", "marching_cubes")
"""The engine's stage timings shown in their own columns; any other stage is summed as "other"."""

TARGETS: dict[str, float] = {"remesh / cold": 0.15, "after half / cold": 0.6,
                             "cold 128 / poisson": 0.8}
"""The speed targets, as same-run ratios on 2 CPU cores: the same resolution again at most 0.15×
the cold mesh, R after R/2 at most 0.6×, a cold mesh at 128 at most 0.8× Poisson's time."""


def timed_mesh(engine, encoding, resolution: int, ensemble: int = 1) -> dict:
    """One mesh call: its seconds, stage seconds, voxels used and decoder queries run."""
    start = time.perf_counter()
    result = engine.mesh(encoding, resolution, ensemble=ensemble)
    seconds = time.perf_counter() - start
    stages = {stage: float(result.timings.get(stage, 0.0)) for stage in STAGES}
    stages["other"] = max(seconds - sum(stages.values()), 0.0)
    return {"seconds": seconds, "stages": stages, "voxels": int(result.num_queries),
            "decoder_queries": int(result.decoder_queries), "faces": len(result.faces)}


def time_cloud(engine, points: np.ndarray, resolutions: list[int], ensemble: int = 0) -> dict:
    """Encode once; per resolution the cold, re-mesh and after-half cases and, with
    ``ensemble`` > 1, the ensemble's cold, after-single and again cases (see module doc)."""
    from surfr.model.lattice import ValueLattice

    start = time.perf_counter()
    encoding = engine.encode(points)
    run = {"encode": time.perf_counter() - start, "resolutions": {}}
    for resolution in resolutions:
        encoding.values = ValueLattice()
        cold = timed_mesh(engine, encoding, resolution)
        remesh = timed_mesh(engine, encoding, resolution)
        encoding.values = ValueLattice()
        engine.mesh(encoding, max(resolution // 2, 32))
        after_half = timed_mesh(engine, encoding, resolution)
        run["resolutions"][str(resolution)] = {"cold_mesh": cold, "remesh": remesh,
                                               "after_half": after_half}
        if ensemble > 1:
            encoding.values = ValueLattice()
            ensemble_cold = timed_mesh(engine, encoding, resolution, ensemble)
            encoding.values = ValueLattice()
            engine.mesh(encoding, resolution)
            run["resolutions"][str(resolution)] |= {
                "ensemble_cold": ensemble_cold,
                "ensemble_after_single": timed_mesh(engine, encoding, resolution, ensemble),
                "ensemble_again": timed_mesh(engine, encoding, resolution, ensemble)}
    return run


def summarise(precision: str, runs: list[dict], poisson_seconds: list[float],
              flops_per_query: float, peak_gflops: float) -> list[dict]:
    rows = []
    encode = float(np.median([run["encode"] for run in runs]))
    for resolution in runs[0]["resolutions"]:
        cases = [run["resolutions"][resolution] for run in runs]
        cold_meshes = [case["cold_mesh"] for case in cases]
        queries = sum(m["decoder_queries"] for m in cold_meshes)
        decode_s = sum(m["stages"]["decode"] for m in cold_meshes)
        queries_per_s = queries / decode_s if decode_s > 0 else float("nan")
        achieved = flops_per_query * queries_per_s / 1e9
        cold = float(np.median([run["encode"] + c["cold_mesh"]["seconds"]
                                for run, c in zip(runs, cases)]))
        remesh = float(np.median([c["remesh"]["seconds"] for c in cases]))
        after_half = float(np.median([c["after_half"]["seconds"] for c in cases]))
        poisson = float(np.median(poisson_seconds)) if poisson_seconds else float("nan")
        rows.append({
            "precision": precision, "resolution": int(resolution), "encode": encode,
            "cold": cold, "remesh": remesh, "after_half": after_half, "poisson": poisson,
            "remesh_over_cold": remesh / cold, "after_half_over_cold": after_half / cold,
            "cold_over_poisson": cold / poisson,
            "stages": {stage: float(np.median([m["stages"][stage] for m in cold_meshes]))
                       for stage in (*STAGES, "other")},
            "voxels": float(np.median([m["voxels"] for m in cold_meshes])),
            "remesh_decoder_queries": float(np.median([c["remesh"]["decoder_queries"]
                                                       for c in cases])),
            "after_half_decoder_queries": float(np.median([c["after_half"]["decoder_queries"]
                                                           for c in cases])),
            "faces": float(np.median([m["faces"] for m in cold_meshes])),
            "decoder_queries_per_s": queries_per_s, "decoder_gflops": achieved,
            "decoder_share_of_peak": achieved / peak_gflops})
        if "ensemble_cold" in cases[0]:
            rows[-1]["ensemble"] = {
                case: {"seconds": float(np.median([c[case]["seconds"] for c in cases])),
                       "decoder_queries": float(np.median([c[case]["decoder_queries"]
                                                           for c in cases]))}
                for case in ("ensemble_cold", "ensemble_after_single", "ensemble_again")}
    return rows


def format_table(rows: list[dict], peak_gflops: float, flops: dict[str, float]) -> str:
    header = (f"{'prec':>5} {'res':>4} {'encode':>7} {'knn':>6} {'decode':>7} {'signs':>6} "
              f"{'mcubes':>7} {'cold':>6} {'remesh':>7} {'r/c':>5} {'after½':>7} {'a/c':>5} "
              f"{'poisson':>8} {'c/p':>5} {'voxels':>7} {'q/s':>7} {'%peak':>6}")
    lines = [f"medians, seconds; float32 matmul peak {peak_gflops:.1f} GFLOP/s; decoder "
             + ", ".join(f"{p} {f / 1e6:.2f} MFLOP/query" for p, f in flops.items()),
             "targets: " + ", ".join(f"{k} ≤ {v:g}" for k, v in TARGETS.items()),
             header, "-" * len(header)]
    for row in rows:
        s = row["stages"]
        lines.append(
            f"{row['precision']:>5} {row['resolution']:>4} {row['encode']:7.3f} {s['knn']:6.3f} "
            f"{s['decode']:7.3f} {s['sign_propagation']:6.3f} {s['marching_cubes']:7.3f} "
            f"{row['cold']:6.3f} {row['remesh']:7.3f} {row['remesh_over_cold']:5.2f} "
            f"{row['after_half']:7.3f} {row['after_half_over_cold']:5.2f} {row['poisson']:8.3f} "
            f"{row['cold_over_poisson']:5.2f} {row['voxels']:7.0f} "
            f"{row['decoder_queries_per_s']:7.0f} {100 * row['decoder_share_of_peak']:5.1f}%")
    ensembles = [row for row in rows if "ensemble" in row]
    if ensembles:
        lines += ["", "ensemble (mesh seconds, ÷ the single model's cold mesh; decoder queries): "
                  "cold, after a single-model mesh, again"]
        for row in ensembles:
            single = row["cold"] - row["encode"]
            cells = [f"{e['seconds']:6.3f} ({e['seconds'] / single:4.2f}×, "
                     f"{e['decoder_queries']:7.0f} q)" for e in row["ensemble"].values()]
            lines.append(f"{row['precision']:>5} {row['resolution']:>4}  " + "   ".join(cells))
    return "\n".join(lines)


def _peak_child(task: tuple, queue) -> None:
    """In a fresh process warmed up as the service starts (``Engine.warm_up``): encode a
    resampled cloud of ``n`` points, or mesh at a resolution, then the same again with new
    jitter (an encode) or an empty value cache (a mesh); puts (first seconds, peak RSS in MB
    after the first, repeat seconds, extra figures)."""
    from surfr.model.engine import Engine
    from surfr.model.lattice import ValueLattice

    kind, n, points, threads = task
    engine = Engine(threads=threads)
    engine.warm_up()
    if kind == "encode":
        rng = np.random.default_rng(0)
        jitter = 1e-4 * float(np.ptp(points, axis=0).max())
        clouds = [points[rng.integers(0, len(points), n)] + rng.normal(0.0, jitter, (n, 3))
                  for _ in range(2)]

        def work() -> dict:
            engine.encode(clouds.pop())
            return {}
    else:
        encoding = engine.encode(points)

        def work() -> dict:
            encoding.values = ValueLattice()
            result = engine.mesh(encoding, n)
            return {"voxels": int(result.num_queries), "faces": len(result.faces)}

    start = time.perf_counter()
    extra = work()
    seconds = time.perf_counter() - start
    peak = peak_resident_mb()
    start = time.perf_counter()
    work()
    queue.put((seconds, peak, time.perf_counter() - start, extra))


def peak_resident_mb() -> float:
    """This process's peak resident memory (``VmHWM``; ``ru_maxrss`` would carry the parent's
    peak over the fork of a spawn), MB."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def peak_run(kind: str, n: int, points: np.ndarray, threads: int | None) -> dict:
    """Seconds and peak resident MB of one encode or mesh in a fresh (spawned) process after
    the service's warm-up, and the seconds of the same again in that process; the peak includes
    the engine's sessions and, for a mesh, the cloud's encode."""
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    child = context.Process(target=_peak_child, args=((kind, n, points, threads), queue))
    child.start()
    seconds, peak_mb, repeat_seconds, extra = queue.get()
    child.join()
    return {"kind": kind, "n": n, "seconds": seconds, "peak_mb": peak_mb,
            "repeat_seconds": repeat_seconds, **extra}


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
    parser.add_argument("--precisions", default="fp32",
                        help="decoder graphs to time in the same run: fp32, int8 or fp32,int8")
    parser.add_argument("--no-poisson", action="store_true", help="skip the Poisson baseline")
    parser.add_argument("--big-clouds", default="",
                        help="point counts to encode in fresh processes (seconds, peak MB)")
    parser.add_argument("--peak-resolutions", default="",
                        help="resolutions to mesh in fresh processes (seconds, peak MB)")
    parser.add_argument("--ensemble", type=int, default=0,
                        help="also time the test-time ensemble of this many members")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--out", type=Path, default=RESULTS / "speed.json")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")

    def integers(text: str, what: str) -> list[int]:
        try:
            return [int(v) for v in text.split(",") if v]
        except ValueError:
            raise SystemExit(f"--{what} takes comma-separated integers, not {text!r}")

    resolutions = integers(args.resolutions, "resolutions")
    precisions = [p for p in args.precisions.split(",") if p]

    from surfr.model.artifacts import PRECISION_GRAPHS, load_artifacts
    from surfr.model.engine import Engine
    unknown = sorted(set(precisions) - set(PRECISION_GRAPHS))
    if unknown:
        raise SystemExit(f"--precisions: unknown {unknown}; use {sorted(PRECISION_GRAPHS)}")
    engines = {p: Engine(args.artifacts, threads=args.threads, precision=p)
               for p in precisions}
    decoders = {p: PRECISION_GRAPHS[p]["decoder"] for p in precisions}
    _, graphs = load_artifacts(args.artifacts, tuple(decoders.values()))
    flops = {p: decoder_flops(graphs[decoders[p]]).per_query for p in precisions}
    clouds = {shape: load_cloud(cloud_path(args.data, "famous", "no-noise", shape))
              for shape in shape_names(args.data, "famous", args.limit)}
    peak = matmul_peak_gflops()

    for engine in engines.values() if resolutions else ():
        engine.mesh(engine.encode(next(iter(clouds.values()))), min(resolutions))
    progress = tqdm(total=len(clouds) * args.repeats * (len(engines) + (not args.no_poisson)),
                    desc="runs", unit="run")
    runs: dict[str, list[dict]] = {p: [] for p in precisions}
    poisson_seconds: list[float] = []
    for shape, points in clouds.items() if resolutions else ():
        for repeat in range(args.repeats):
            for precision, engine in engines.items():
                runs[precision].append({"shape": shape, "repeat": repeat,
                                        **time_cloud(engine, points, resolutions,
                                                     args.ensemble)})
                progress.update()
            if not args.no_poisson:
                from bench import poisson
                poisson_seconds.append(poisson.reconstruct(points).seconds)
                progress.update()
    progress.close()
    rows = [row for p in precisions if runs[p]
            for row in summarise(p, runs[p], poisson_seconds, flops[p], peak)]
    first_cloud = next(iter(clouds.values()))
    peaks = ([peak_run("encode", n, first_cloud, args.threads)
              for n in integers(args.big_clouds, "big-clouds")]
             + [peak_run("mesh", r, first_cloud, args.threads)
                for r in integers(args.peak_resolutions, "peak-resolutions")])

    print(format_table(rows, peak, flops))
    for entry in peaks:
        print(f"{entry['kind']} {entry['n']}: {entry['seconds']:.2f} s, peak {entry['peak_mb']:.0f}"
              f" MB (fresh process after warm-up); again in that process "
              f"{entry['repeat_seconds']:.2f} s")
    engine = next(iter(engines.values()))
    result = {
        "meta": {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                 "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                             "processor": platform.processor(),
                             "load_average": os.getloadavg()},
                 "model": {"version": engine.model_version,
                           "artifacts": str(args.artifacts or "model_artifacts"),
                           "training": engine.model_card.get("training", {})},
                 "clouds": {shape: len(points) for shape, points in clouds.items()},
                 "repeats": args.repeats, "precisions": precisions,
                 "float32_matmul_peak_gflops": peak,
                 "float32_matmul_peak_gflops_after": matmul_peak_gflops(),
                 "decoder_flops_per_query": flops, "targets": TARGETS},
        "rows": rows, "peaks": peaks, "poisson_seconds": poisson_seconds, "runs": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    log.info("wrote %s", args.out)


if __name__ == "__main__":
    main()
