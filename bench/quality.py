"""Reconstruction quality of SurfR and Open3D screened Poisson on the canonical test sets.

    python -m bench.quality [--data DATA] [--sets famous,abc] [--variants ...]
                            [--resolutions 64,128,256] [--methods surfr,poisson] [--limit N]
                            [--out bench/results/quality.json]

For every cloud of every variant, SurfR encodes once and meshes at each resolution (its time is
the cold time: encode + mesh), and Poisson runs once, in the same run, on the same machine. Every
reconstruction is scored against the set's ground truth with ``training.metrics`` (CD×100, NC, F1 at
tau = 0.01). A reconstruction that raises or comes back empty is a failure row: the tables count
failures and average the figures over the shapes that did reconstruct.

Writes the per-shape and mean figures as JSON (``--out``) and, next to it, a PNG of mean CD×100
against mean time per variant (the paper's Fig. 1), and prints one table per set.
"""
from __future__ import annotations

import argparse
import datetime
import json
import logging
import math
import os
import platform
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import open3d as o3d
from tqdm import tqdm

from bench import poisson
from training.metrics import F_SCORE_TAU, NUM_SAMPLES, Scores, SurfaceSamples, score_mesh
from bench.testsets import (DEFAULT_DATA, RESULTS, SETS, VARIANTS, cloud_path, load_cloud,
                            load_ground_truth, parse_list, shape_names)
from surfr.model.artifacts import DEFAULT_PRECISION

log = logging.getLogger("surfr.bench.quality")

METHODS: tuple[str, ...] = ("surfr", "poisson")
SURFR_METHODS: dict[str, str] = {"fp32": "surfr", "int8": "surfr-int8"}
"""The rows' method name for each precision."""
SURFR_LABELS: dict[str, str] = {"surfr": "SurfR", "surfr-int8": "SurfR int8"}
FIGURES: tuple[str, ...] = ("chamfer_x100", "normal_consistency", "f_score", "seconds")
MESH_OPTIONS: tuple[str, ...] = ("default", "raw", "ensemble2", "ensemble4", "zero-level",
                                  "no-projection", "no-median", "median-cross1", "median-cross2",
                                  "median-cross3", "median-cross4", "median-box1",
                                  "no-open-space")
"""SurfR mesh options measured side by side (``--mesh-options``): the defaults, the raw
marching-cubes mesh (rows ``surfr-raw``), a 2- or 4-rotation ensemble (rows ``surfr-ensemble2``,
``surfr-ensemble4``), the zero set of the decoder's SDF instead of the cloud's surface level
(rows ``surfr-zero-level``; ``MeshOptions.mesh_surface_level`` off), and dense clouds encoded as
they came (rows ``surfr-no-projection``; ``PrepareOptions.project_dense_clouds`` off), and the
finest lattice extracted without its median filter, or with the cross's (1 to 4 passes) or the
3³ box's (rows ``surfr-no-median``, ``surfr-median-cross<passes>``, ``surfr-median-box1``;
``MeshOptions.median_filter``, ``median_passes``), and without carving the decoded solid that
hangs in open space (rows ``surfr-no-open-space``; ``MeshOptions.open_space_spacings`` 0)."""


def option_settings(option: str):
    """The ``PrepareOptions`` and the ``Engine.mesh`` keyword arguments of a ``MESH_OPTIONS``
    name."""
    from surfr.options import DEFAULT_MESH, DEFAULT_PREPARE, CleanupOptions
    prepare = DEFAULT_PREPARE.replace(project_dense_clouds=option != "no-projection")
    meshing = DEFAULT_MESH.replace(mesh_surface_level=option != "zero-level")
    if option == "no-median":
        meshing = meshing.replace(median_filter="none")
    elif option == "no-open-space":
        meshing = meshing.replace(open_space_spacings=0.0)
    elif option.startswith("median-"):  # median-<footprint><passes>
        meshing = meshing.replace(median_filter=option[7:-1], median_passes=int(option[-1]))
    kwargs: dict = {"meshing": meshing}
    if option == "raw":
        kwargs["cleanup"] = CleanupOptions.none()
    if option.startswith("ensemble"):
        kwargs["ensemble"] = int(option.removeprefix("ensemble"))
    return prepare, kwargs


def json_safe(value):
    """``value`` with NaN floats as null, so the JSON is standard (NaN marks a failure)."""
    if isinstance(value, dict):
        return {key: json_safe(item) for key, item in value.items()}
    if isinstance(value, list):
        return [json_safe(item) for item in value]
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def failure_reason(error: Exception) -> str:
    return f"{type(error).__name__}: {error}"


def surfr_records(engine, points: np.ndarray, ground_truth: SurfaceSamples,
                  resolutions: list[int], method: str = "surfr",
                  options: dict | None = None) -> list[dict]:
    """SurfR at each resolution from one encoding; seconds = encode + mesh (cold). ``method``
    names the rows (``SURFR_METHODS``: one per decoder precision)."""
    start = time.perf_counter()
    try:
        encoding = engine.encode(points)
    except Exception as error:   # a benchmark records the failure and goes on
        reason = failure_reason(error)
        return [{"method": method, "resolution": r, **Scores.failed_because(reason).to_dict(),
                 "seconds": math.nan} for r in resolutions]
    encode_seconds = time.perf_counter() - start
    records = []
    for resolution in resolutions:
        start = time.perf_counter()
        try:
            result = engine.mesh(encoding, resolution, **(options or {}))
        except Exception as error:   # a benchmark records the failure and goes on
            scores, faces, stages = Scores.failed_because(failure_reason(error)), 0, {}
        else:
            scores = score_mesh(result.vertices, result.faces, ground_truth)
            faces, stages = len(result.faces), dict(result.timings)
        mesh_seconds = time.perf_counter() - start
        records.append({"method": method, "resolution": resolution, **scores.to_dict(),
                        "seconds": encode_seconds + mesh_seconds,
                        "encode_seconds": encode_seconds, "mesh_seconds": mesh_seconds,
                        "faces": faces, "stages": stages})
    return records


def poisson_record(points: np.ndarray, ground_truth: SurfaceSamples) -> dict:
    try:
        result = poisson.reconstruct(points)
    except Exception as error:   # a benchmark records the failure and goes on
        return {"method": "poisson", "resolution": None,
                **Scores.failed_because(failure_reason(error)).to_dict(), "seconds": math.nan}
    scores = score_mesh(result.vertices, result.faces, ground_truth)
    return {"method": "poisson", "resolution": None, **scores.to_dict(),
            "seconds": result.seconds, "faces": len(result.faces)}


def mean_rows(records: list[dict]) -> list[dict]:
    """Means over shapes per (set, variant, method, resolution), failures counted, not averaged."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for record in records:
        groups[(record["set"], record["variant"], record["method"], record["resolution"])].append(record)
    rows = []
    for (set_name, variant, method, resolution), group in groups.items():
        ok = [r for r in group if r["failure"] is None]
        row = {"set": set_name, "variant": variant, "method": method, "resolution": resolution,
               "shapes": len(group), "failures": len(group) - len(ok)}
        for figure in FIGURES:
            row[figure] = float(np.mean([r[figure] for r in ok])) if ok else math.nan
        rows.append(row)
    order = {v: i for i, v in enumerate(VARIANTS)}
    rows.sort(key=lambda r: (SETS.index(r["set"]), order[r["variant"]],
                             METHODS.index(r["method"].split("-")[0]), r["method"],
                             r["resolution"] or 0))
    return rows


def format_table(rows: list[dict], set_name: str) -> str:
    header = (f"{set_name}: mean over shapes\n"
              f"{'variant':<10} {'method':<16} {'res':>4} {'CD×100':>7} {'NC':>6} {'F1':>6} "
              f"{'seconds':>8} {'failures':>8}")
    lines = [header, "-" * len(header.splitlines()[1])]
    for row in rows:
        if row["set"] != set_name:
            continue
        resolution = str(row["resolution"]) if row["resolution"] else "-"
        lines.append(f"{row['variant']:<10} {row['method']:<16} {resolution:>4} "
                     f"{row['chamfer_x100']:7.3f} {row['normal_consistency']:6.3f} "
                     f"{row['f_score']:6.3f} {row['seconds']:8.2f} "
                     f"{row['failures']:>4}/{row['shapes']:<3}")
    return "\n".join(lines)


def plot_error_against_time(rows: list[dict], path: Path) -> None:
    """Mean CD×100 against mean seconds, one panel per set and variant (the paper's Fig. 1)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FormatStrFormatter, FuncFormatter

    def minor_label(x: float, _position: int) -> str:
        """Label the 2 and 5 of each decade only, so the log axis stays legible."""
        mantissa = round(x / 10 ** math.floor(math.log10(x)))
        return f"{x:g}" if mantissa in (2, 5) else ""

    sets = [s for s in SETS if any(r["set"] == s for r in rows)]
    variants = [v for v in VARIANTS if any(r["variant"] == v for r in rows)]
    figure, axes = plt.subplots(len(sets), len(variants), squeeze=False,
                                figsize=(3.2 * len(variants), 3.0 * len(sets)))
    for i, set_name in enumerate(sets):
        for j, variant in enumerate(variants):
            ax = axes[i][j]
            cell = [r for r in rows if r["set"] == set_name and r["variant"] == variant
                    and not math.isnan(r["chamfer_x100"])]
            for (method, label), colour in zip(SURFR_LABELS.items(), ("tab:blue", "tab:green")):
                surfr = sorted((r for r in cell if r["method"] == method),
                               key=lambda r: r["resolution"])
                if not surfr:
                    continue
                ax.plot([r["seconds"] for r in surfr], [r["chamfer_x100"] for r in surfr], "o-",
                        color=colour, label=label)
                for r in surfr:
                    ax.annotate(str(r["resolution"]), (r["seconds"], r["chamfer_x100"]),
                                textcoords="offset points", xytext=(4, 4), fontsize=8)
            for r in cell:
                if r["method"] == "poisson":
                    ax.plot(r["seconds"], r["chamfer_x100"], "s", color="tab:orange",
                            label="Poisson (Open3D)")
            ax.set_xscale("log")
            ax.xaxis.set_major_formatter(FormatStrFormatter("%g"))
            ax.xaxis.set_minor_formatter(FuncFormatter(minor_label))
            ax.tick_params(axis="x", which="both", labelsize=7)
            ax.margins(0.15)
            ax.set_title(f"{set_name} / {variant}", fontsize=9)
            ax.set_xlabel("mean seconds per cloud")
            if j == 0:
                ax.set_ylabel("mean CD×100")
            ax.grid(True, which="both", alpha=0.3)
            if i == 0 and j == 0:
                ax.legend(fontsize=8)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)


def run(data: Path, sets: list[str], variants: list[str], resolutions: list[int],
        methods: list[str], limit: int | None,
        artifacts: Path | None, precisions: tuple[str, ...] = (DEFAULT_PRECISION,),
        mesh_options: tuple[str, ...] = ("default",)) -> tuple[list[dict], dict]:
    engines = {}
    if "surfr" in methods:
        from surfr.model.engine import Engine
        for p in precisions:
            for option in mesh_options:
                prepare, _ = option_settings(option)
                if (p, prepare) not in engines:
                    engines[p, prepare] = Engine(artifacts, precision=p, prepare=prepare)
    engine = next(iter(engines.values()), None)
    jobs = [(s, shape) for s in sets for shape in shape_names(data, s, limit)]
    records: list[dict] = []
    progress = tqdm(total=len(jobs) * len(variants), desc="clouds", unit="cloud")
    for set_name, shape in jobs:
        ground_truth = SurfaceSamples.from_trimesh(load_ground_truth(data, set_name, shape))
        for variant in variants:
            progress.set_postfix_str(f"{set_name}/{variant}/{shape}")
            points = load_cloud(cloud_path(data, set_name, variant, shape))
            found = []
            for precision in (precisions if engines else ()):
                method = SURFR_METHODS[precision]
                for option in mesh_options:
                    name = method if option == "default" else f"{method}-{option}"
                    prepare, kwargs = option_settings(option)
                    found += surfr_records(engines[precision, prepare], points, ground_truth,
                                           resolutions, name, kwargs)
            if "poisson" in methods:
                found.append(poisson_record(points, ground_truth))
            for record in found:
                record.update({"set": set_name, "variant": variant, "shape": shape,
                               "points": len(points)})
                if record["failure"]:
                    log.warning("%s failed on %s/%s/%s: %s", record["method"], set_name, variant,
                                shape, record["failure"])
            records += found
            progress.update()
    progress.close()
    meta = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                        "processor": platform.processor()},
            "data": str(data), "sets": sets, "variants": variants, "resolutions": resolutions,
            "methods": methods, "limit": limit, "precisions": list(precisions),
            "mesh_options": list(mesh_options),
            "metrics": {"samples_per_mesh": NUM_SAMPLES, "f_score_tau": F_SCORE_TAU,
                        "means": "over shapes that reconstructed; failures counted separately"},
            "poisson": poisson.PARAMETERS}
    if engine is not None:
        meta["model"] = {"version": engine.model_version,
                         "artifacts": str(artifacts or "model_artifacts"),
                         "training": engine.model_card.get("training", {}),
                         "graphs": engine.model_card.get("graphs", {})}
    return records, meta


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA,
                        help="the shared data folder holding testsets/ (default: %(default)s)")
    parser.add_argument("--sets", default=",".join(SETS))
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--resolutions", default="64,128,256")
    parser.add_argument("--methods", default=",".join(METHODS),
                        help="surfr and/or poisson (default: both, in the same run)")
    parser.add_argument("--limit", type=int, default=None, help="only the first N shapes per set")
    parser.add_argument("--artifacts", type=Path, default=None,
                        help="a folder of exported graphs and model.json to benchmark instead of "
                             "the shipped model_artifacts (e.g. a candidate export)")
    parser.add_argument("--precision", default=DEFAULT_PRECISION,
                        help="SurfR graphs, in the same run: fp32, int8 or fp32,int8 (rows surfr "
                             "and surfr-int8; default: the engine's default)")
    parser.add_argument("--mesh-options", default="default",
                        help="SurfR mesh options, in the same run: default, raw, ensemble2, "
                             "ensemble4, zero-level, no-projection (rows surfr, surfr-raw, "
                             "surfr-ensembleN, surfr-zero-level, surfr-no-projection)")
    parser.add_argument("--out", type=Path, default=RESULTS / "quality.json",
                        help="the JSON of figures; the PNG goes next to it (default: %(default)s)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    sets = parse_list(args.sets, SETS, "set")
    variants = parse_list(args.variants, VARIANTS, "variant")
    methods = parse_list(args.methods, METHODS, "method")
    try:
        resolutions = [int(r) for r in args.resolutions.split(",")]
    except ValueError:
        raise SystemExit(f"--resolutions takes comma-separated integers, not {args.resolutions!r}")

    records, meta = run(args.data, sets, variants, resolutions, methods, args.limit,
                        args.artifacts,
                        tuple(parse_list(args.precision, tuple(SURFR_METHODS), "precision")),
                        tuple(parse_list(args.mesh_options, MESH_OPTIONS, "mesh option")))
    rows = mean_rows(records)
    for set_name in sets:
        print(format_table(rows, set_name), end="\n\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(json_safe({"meta": meta, "means": rows, "shapes": records}),
                                   indent=1))
    plot = args.out.with_suffix(".png")
    plot_error_against_time(rows, plot)
    log.info("wrote %s and %s", args.out, plot)


if __name__ == "__main__":
    main()
