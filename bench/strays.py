"""Meshes of clouds with stray points added, with the outlier rule (``surfr.prepare.outliers``) on and off.

    python -m bench.strays [--data DATA] [--sets famous] [--variant no-noise]
                           [--cases none,far,clump,uniform1,uniform5] [--limit N]
                           [--resolution 128] [--out bench/results/strays.json]

The benchmark's scanner makes no outliers; real ones do. Each case adds strays to every cloud of
the variant, the same ones (seeded) for both settings: *far* 5 points about two largest sides
from the box centre (a glitch), *clump* 30 points within ~0.01 of a spot 0.8 largest sides off
the centre along the diagonal (dust, a reflection), *uniform1* / *uniform5* 1 % / 5 % of the
cloud's points uniform in its bounding box grown by 20 %; *none* adds nothing (what the rule does
to genuine clouds). Prints mean CD×100 / NC per case and setting, with the genuine points and
the strays the rule left out, and writes every cloud's figures as JSON.
"""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from training.metrics import Scores, SurfaceSamples, score_mesh
from bench.testsets import (DEFAULT_DATA, RESULTS, cloud_path, load_cloud, load_ground_truth,
                            shape_names)
from surfr.options import DEFAULT_PREPARE
from surfr.prepare import outliers
from surfr.model.engine import Engine
from surfr.errors import InputError, NoSurfaceError
from surfr.core.features import bounds

CASES = ("none", "far", "clump", "uniform1", "uniform5")


def add_strays(points: np.ndarray, case: str, rng: np.random.Generator) -> np.ndarray:
    """The strays of ``case`` (module docstring) for a cloud [P, 3], in its frame."""
    lo, hi = bounds(points)
    centre, extent = (lo + hi) / 2, float((hi - lo).max())
    if case == "none":
        return np.empty((0, 3))
    if case == "far":
        direction = rng.normal(size=(5, 3))
        return centre + 2.0 * extent * direction / np.linalg.norm(direction, axis=1, keepdims=True)
    if case == "clump":
        return centre + 0.8 * extent / np.sqrt(3) + 0.01 * extent * rng.normal(size=(30, 3))
    share = {"uniform1": 0.01, "uniform5": 0.05}[case]
    return rng.uniform(centre - 0.6 * extent, centre + 0.6 * extent,
                       (int(share * len(points)), 3))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--sets", default="famous")
    parser.add_argument("--variant", default="no-noise")
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--out", type=Path, default=RESULTS / "strays.json")
    args = parser.parse_args(argv)
    cases = args.cases.split(",")
    unknown = sorted(set(cases) - set(CASES))
    if unknown:
        raise SystemExit(f"unknown cases {unknown}; choose from {', '.join(CASES)}")
    engines = {rule: Engine(prepare=DEFAULT_PREPARE.replace(remove_outliers=rule))
               for rule in (True, False)}
    jobs = [(s, shape) for s in args.sets.split(",") for shape in
            shape_names(args.data, s, args.limit)]
    rows = []
    for set_name, shape in tqdm(jobs, desc="clouds", unit="cloud"):
        truth = SurfaceSamples.from_trimesh(load_ground_truth(args.data, set_name, shape))
        points = load_cloud(cloud_path(args.data, set_name, args.variant, shape))
        for case in cases:
            strays = add_strays(points, case, np.random.default_rng(len(rows)))
            cloud = np.vstack([points, strays]).astype(np.float32)
            for rule, engine in engines.items():
                removed = outliers.find_outliers(cloud, engine.prepare, engine.workers)
                try:
                    result = engine.mesh(engine.encode(cloud), args.resolution)
                    scores = score_mesh(result.vertices, result.faces, truth)
                except (InputError, NoSurfaceError) as error:
                    scores = Scores.failed_because(str(error))
                rows.append({"set": set_name, "shape": shape, "case": case, "rule": rule,
                             "points": len(points), "strays": len(strays),
                             "genuine_removed": int(removed[:len(points)].sum()),
                             "strays_removed": int(removed[len(points):].sum()),
                             **scores.to_dict()})
    table = defaultdict(list)
    for row in rows:
        table[(row["case"], row["rule"])].append(row)
    means = []
    print(f"{'case':>9} {'rule':>4}  CD×100     NC  genuine left out  strays left out  failures")
    for case in cases:
        for rule in (True, False):
            picked = table[(case, rule)]
            ok = [r for r in picked if r["failure"] is None]
            mean = {"case": case, "rule": rule, "clouds": len(picked),
                    "failures": len(picked) - len(ok),
                    "chamfer_x100": float(np.mean([r["chamfer_x100"] for r in ok])) if ok
                    else float("nan"),
                    "normal_consistency": float(np.mean([r["normal_consistency"] for r in ok]))
                    if ok else float("nan"),
                    "genuine_removed": int(sum(r["genuine_removed"] for r in picked)),
                    "strays_removed": int(sum(r["strays_removed"] for r in picked)),
                    "strays": int(sum(r["strays"] for r in picked))}
            means.append(mean)
            print(f"{case:>9} {'on' if rule else 'off':>4}  {mean['chamfer_x100']:6.3f}  "
                  f"{mean['normal_consistency']:.3f}  {mean['genuine_removed']:16d}  "
                  f"{mean['strays_removed']:7d} of {mean['strays']:<6d}  {mean['failures']:8d}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"variant": args.variant, "resolution": args.resolution,
                                    "rule": DEFAULT_PREPARE.identity(),
                                    "model": engines[True].model_version,
                                    "means": means, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
