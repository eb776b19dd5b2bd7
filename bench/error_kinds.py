"""What kind of error each dev-set reconstruction makes: roughness, topology, thin parts, missing
and extra surface; SurfR and screened Poisson side by side, per shape.

    python -m bench.error_kinds [--sets famous,abc] [--variants no-noise,dense,...]
                                [--resolution 128] [--mesh-options default,no-median]
                                [--no-poisson] [--out bench/results/error_kinds.json]

For each cloud, SurfR (the shipped model, default options) meshes at ``--resolution`` and Poisson
(``bench.poisson``) runs once; both are sampled and compared with the ground truth (``voxel`` =
the truth's largest extent / resolution):

- *roughness*: mean angle (degrees, unoriented) between the truth's normal and the
  reconstruction's nearest sample's, over truth samples on smooth regions (every truth sample
  within 2 voxels has a normal within ``SMOOTH_DEG`` of its own); *edges*: the same over the
  others (sharp CAD edges rounded off show here);
- *topology*: Euler number of the mesh (vertices merged) against the truth's, handles added
  ((truth − mesh) / 2 where both are one closed piece), pieces;
- *thin parts*: truth samples with an opposite-facing truth sample within 2 voxels (a wall, a
  blade, a thin handle); kept = a reconstruction sample within one voxel facing the same way;
- *missing*: truth samples farther than 2 voxels from the reconstruction; *extra*: the
  reconstruction's samples farther than 2 voxels from the truth.

Prints one table per set and variant (means over shapes) and the shapes whose topology differs;
the JSON has every shape's figures.
"""
from __future__ import annotations

import argparse
import datetime
import json
import logging
import math
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from bench import poisson
from bench.quality import MESH_OPTIONS, json_safe, option_settings
from bench.testsets import (DEFAULT_DATA, RESULTS, SETS, VARIANTS, cloud_path, load_cloud,
                            load_ground_truth, parse_list, shape_names)
from training.metrics import SurfaceSamples

log = logging.getLogger("surfr.bench.error_kinds")

SAMPLES = 60_000
SMOOTH_DEG = 10.0
THIN_VOXELS = 2.0
FAR_VOXELS = 2.0
KINDS = ("roughness_deg", "edges_deg", "euler", "handles_added", "pieces", "thin_share",
         "thin_kept", "missing", "extra")


def unoriented_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.abs(np.sum(a * b, axis=1)), 0.0, 1.0)))


class Truth:
    """A ground truth's samples, which of them are smooth or thin, and its topology."""

    def __init__(self, mesh: trimesh.Trimesh, resolution: int):
        self.voxel = float(np.ptp(mesh.bounds, axis=0).max()) / resolution
        self.samples = SurfaceSamples.from_trimesh(mesh, SAMPLES)
        points, tree = self.samples.points, self.samples.tree
        self.smooth = self._smooth(tree.query_ball_point(points, 2 * self.voxel))
        self.thin = self._thin(tree.query_ball_point(points, THIN_VOXELS * self.voxel))
        self.euler, self.pieces = topology(mesh)

    def _smooth(self, near: list) -> np.ndarray:
        normals = self.samples.normals
        cosine = math.cos(math.radians(SMOOTH_DEG))
        return np.array([np.all(np.abs(normals[n] @ normals[i]) > cosine)
                         for i, n in enumerate(near)])

    def _thin(self, near: list) -> np.ndarray:
        normals = self.samples.normals
        return np.array([bool(len(n)) and bool(np.any(normals[n] @ normals[i] < -0.5))
                         for i, n in enumerate(near)])


def topology(mesh: trimesh.Trimesh) -> tuple[int, int]:
    """Euler number (vertices merged) and the number of connected pieces."""
    merged = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    merged.merge_vertices()
    pieces = len(trimesh.graph.connected_components(merged.face_adjacency,
                                                    nodes=np.arange(len(merged.faces)),
                                                    min_len=1))
    return int(merged.euler_number), pieces


def error_kinds(vertices: np.ndarray, faces: np.ndarray, truth: Truth) -> dict:
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    recon = SurfaceSamples.from_trimesh(mesh, SAMPLES)
    t = truth.samples
    distance, index = recon.tree.query(t.points)
    angle = unoriented_angle(t.normals, recon.normals[index])
    back, _ = t.tree.query(recon.points)
    euler, pieces = topology(mesh)
    handles = ((truth.euler - euler) / 2 if truth.pieces == 1 and pieces == 1 else math.nan)
    facing = np.abs(np.sum(t.normals * recon.normals[index], axis=1)) > 0.5
    kept = (distance < truth.voxel) & facing
    return {"roughness_deg": float(angle[truth.smooth & (distance < FAR_VOXELS * truth.voxel)]
                                   .mean()),
            "edges_deg": float(angle[~truth.smooth & (distance < FAR_VOXELS * truth.voxel)]
                               .mean()) if (~truth.smooth).any() else math.nan,
            "euler": euler, "truth_euler": truth.euler, "handles_added": handles,
            "pieces": pieces, "truth_pieces": truth.pieces,
            "thin_share": float(truth.thin.mean()),
            "thin_kept": float(kept[truth.thin].mean()) if truth.thin.any() else math.nan,
            "missing": float(np.mean(distance > FAR_VOXELS * truth.voxel)),
            "extra": float(np.mean(back > FAR_VOXELS * truth.voxel))}


def reconstructions(engine, points: np.ndarray, resolution: int, options: list[str],
                    with_poisson: bool = True) -> dict:
    """SurfR's mesh with each of ``options`` (``bench.quality.MESH_OPTIONS``; rows ``surfr``
    and ``surfr-<option>``) and Poisson's, or the failure's text."""
    out = {}
    encoding = None
    for option in options:
        method = "surfr" if option == "default" else f"surfr-{option}"
        try:
            _, kwargs = option_settings(option)  # the mesh's settings (encoded once)
            encoding = engine.encode(points) if encoding is None else encoding
            mesh = engine.mesh(encoding, resolution, **kwargs)
            out[method] = (mesh.vertices, mesh.faces)
        except Exception as error:  # a benchmark records the failure and goes on
            out[method] = f"{type(error).__name__}: {error}"
    if not with_poisson:
        return out
    try:
        result = poisson.reconstruct(points)
        out["poisson"] = (result.vertices, result.faces)
    except Exception as error:  # a benchmark records the failure and goes on
        out["poisson"] = f"{type(error).__name__}: {error}"
    return out


def mean_table(rows: list[dict]) -> str:
    lines = ["| set | variant | method | " + " | ".join(KINDS) + " |",
             "|---|---|---|" + "---|" * len(KINDS)]
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        if "failure" not in row:
            groups.setdefault((row["set"], row["variant"], row["method"]), []).append(row)
    for (set_name, variant, method), found in groups.items():
        cells = []
        for kind in KINDS:
            values = [r[kind] for r in found if not (isinstance(r[kind], float)
                                                     and math.isnan(r[kind]))]
            cells.append(f"{np.mean(values):.3g}" if values else "-")
        lines.append(f"| {set_name} | {variant} | {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--sets", default=",".join(SETS))
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--limit", type=int, default=None, help="first N shapes of each set")
    parser.add_argument("--artifacts", type=Path, default=None)
    parser.add_argument("--mesh-options", default="default",
                        help="comma-separated bench.quality mesh options (rows surfr-<option>)")
    parser.add_argument("--no-poisson", action="store_true", help="SurfR rows only")
    parser.add_argument("--out", type=Path, default=RESULTS / "error_kinds.json")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    from surfr.model.engine import Engine

    sets = parse_list(args.sets, SETS, "set")
    variants = parse_list(args.variants, VARIANTS, "variant")
    options = parse_list(args.mesh_options, MESH_OPTIONS, "mesh option")
    engine = Engine(args.artifacts)
    jobs = [(s, shape) for s in sets for shape in shape_names(args.data, s, args.limit)]
    rows: list[dict] = []
    progress = tqdm(total=len(jobs) * len(variants), desc="clouds", unit="cloud")
    for set_name, shape in jobs:
        truth = Truth(load_ground_truth(args.data, set_name, shape), args.resolution)
        for variant in variants:
            points = load_cloud(cloud_path(args.data, set_name, variant, shape))
            for method, result in reconstructions(engine, points, args.resolution, options,
                                                  not args.no_poisson).items():
                row = {"set": set_name, "variant": variant, "shape": shape, "method": method}
                if isinstance(result, str):
                    row["failure"] = result
                else:
                    row.update(error_kinds(*result, truth))
                rows.append(row)
            progress.update()
    progress.close()
    report = {"benchmark": "error_kinds",
              "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "model": engine.model_version, "resolution": args.resolution,
              "samples": SAMPLES, "smooth_deg": SMOOTH_DEG, "thin_voxels": THIN_VOXELS,
              "far_voxels": FAR_VOXELS, "poisson": poisson.PARAMETERS, "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(json_safe(report), indent=1))
    print(mean_table(rows))
    print("\nshapes whose topology differs from the truth (Euler number mesh / truth):")
    for row in rows:
        if "failure" not in row and row["euler"] != row["truth_euler"]:
            print(f"  {row['set']}/{row['variant']}/{row['shape']} {row['method']}: "
                  f"{row['euler']} / {row['truth_euler']}, pieces {row['pieces']} / "
                  f"{row['truth_pieces']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
