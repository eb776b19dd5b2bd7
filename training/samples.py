"""Precomputed training samples: scan a shape, place queries, exact SDF, in-cell kNN, into shards.

    python -m training.samples --split train --samples 12000 --out data/train
    python -m training.samples --split val --out data/val

One sample = a virtual scan of one randomly rotated shape (``training.scanner``), normalised to
the model frame exactly as serving normalises a cloud (``service.features.Normalisation``), with
queries, their ground-truth signed distances (model-frame units, negative inside) and the in-cell
kNN of every query at every scale. Shard i of a seed is a pure function of (seed, i): generation is
deterministic and resumable (existing shards are kept).
"""
from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
from tqdm import tqdm

from service.features import DEFAULT_K, SCALES, InCellKNN, Normalisation
from training.scanner import scan
from training.shapes import (list_mesh_files, load_mesh, procedural_solid, rotate_and_normalise)

QUERY_SURFACE, QUERY_NEAR_POINTS, QUERY_UNIFORM = 0, 1, 2


@dataclass(frozen=True)
class SampleConfig:
    num_points: int = 6000
    num_queries: int = 1000
    surface_fraction: float = 0.5      # on the surface, offset along the normal
    near_points_fraction: float = 0.3  # around input points: where meshing evaluates
    surface_offset: float = 0.02       # U[-a, a] along the normal, unit-frame (largest side 1)
    near_points_sigma: float = 0.02    # Gaussian offset around input points, unit frame
    min_views: int = 5
    max_views: int = 30
    max_noise: float = 0.05            # σ ~ U[0, max_noise] along the ray, unit frame
    cad_fraction: float = 0.25         # share of samples from mesh files, the rest procedural
    k: int = DEFAULT_K


def signed_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Exact distance to the mesh, negative inside (majority of 3 parity rays)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32)),
                                         nsamples=3).numpy()


def make_sample(mesh: trimesh.Trimesh, rng: np.random.Generator, cfg: SampleConfig,
                surface_only: bool = False) -> dict[str, np.ndarray]:
    """One sample from a unit-frame ``mesh``; arrays in the model frame of its noisy scan."""
    sigma = float(rng.uniform(0.0, cfg.max_noise))
    views = int(rng.integers(cfg.min_views, cfg.max_views + 1))
    cloud = scan(mesh, views, sigma, rng)
    if len(cloud) < cfg.num_points:
        cloud = scan(mesh, views, sigma, rng, zoom=2)
    cloud = cloud[rng.choice(len(cloud), cfg.num_points, replace=len(cloud) < cfg.num_points)]
    norm = Normalisation.fit(cloud)

    n_surface = cfg.num_queries if surface_only else int(cfg.num_queries * cfg.surface_fraction)
    n_near = 0 if surface_only else int(cfg.num_queries * cfg.near_points_fraction)
    n_uniform = cfg.num_queries - n_surface - n_near
    on_surface, face = trimesh.sample.sample_surface(mesh, n_surface, seed=rng)
    offset = rng.uniform(-cfg.surface_offset, cfg.surface_offset, (n_surface, 1))
    surface = on_surface + offset * mesh.face_normals[face]
    near = cloud[rng.integers(0, len(cloud), n_near)] + rng.normal(0, cfg.near_points_sigma,
                                                                    (n_near, 3))
    uniform = norm.to_input(rng.uniform(-1.0, 1.0, (n_uniform, 3)))
    queries_unit = np.concatenate([surface, near, uniform])
    kind = np.repeat([QUERY_SURFACE, QUERY_NEAR_POINTS, QUERY_UNIFORM],
                     [n_surface, n_near, n_uniform]).astype(np.int8)

    points = norm.to_model(cloud)
    queries = norm.to_model(queries_unit)
    sdf = (signed_distance(mesh, queries_unit) * norm.scale).astype(np.float32)
    neighbours = InCellKNN(points, k=cfg.k).query(queries)
    return {
        "points": points, "queries": queries, "sdf": sdf, "query_kind": kind,
        "knn_index": np.stack([n.index for n in neighbours]).astype(np.int16),
        "knn_weight": np.stack([n.weight for n in neighbours]),
        "noise_sigma": np.float32(sigma), "views": np.int16(views),
        "centre": norm.centre.astype(np.float32), "scale": np.float32(norm.scale),
    }


def _shard_shapes(split: str, rng: np.random.Generator, count: int, cfg: SampleConfig,
                  mesh_files: list[Path]):
    for _ in range(count):
        if split == "val" or (mesh_files and rng.random() < cfg.cad_fraction):
            path = mesh_files[int(rng.integers(len(mesh_files)))]
            yield rotate_and_normalise(load_mesh(path), rng)
        else:
            yield rotate_and_normalise(procedural_solid(rng), rng)


def write_shard(out: Path, split: str, seed: int, shard: int, count: int, cfg: SampleConfig,
                mesh_files: list[Path]) -> Path:
    """Generate shard ``shard`` of ``count`` samples to ``out``/{split}-{shard:05d}.npz."""
    path = out / f"{split}-{shard:05d}.npz"
    if path.exists():
        return path
    rng = np.random.default_rng([seed, shard])
    samples = [make_sample(mesh, rng, cfg, surface_only=split == "val")
               for mesh in _shard_shapes(split, rng, count, cfg, mesh_files)]
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **{key: np.stack([s[key] for s in samples]) for key in samples[0]})
    tmp.rename(path)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--split", choices=["train", "val"], default="train")
    parser.add_argument("--samples", type=int, default=12000)
    parser.add_argument("--shard-size", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--meshes", type=Path, default=None,
                        help="mesh folder (default: ../shared/data/meshes/train-cad for train, "
                             "val-abc for val)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    cfg = SampleConfig()
    default = {"train": "train-cad", "val": "val-abc"}[args.split]
    meshes = args.meshes or Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / \
        "meshes" / default
    mesh_files = [p for p in (list_mesh_files(meshes) if meshes.exists() else [])
                  if load_mesh(p).is_watertight]
    if args.split == "val" and not mesh_files:
        raise SystemExit(f"validation needs the val-abc meshes; none found in {meshes}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.split}-config.json").write_text(json.dumps(
        {"sample_config": asdict(cfg), "seed": args.seed, "samples": args.samples,
         "scales": SCALES, "meshes": [p.name for p in mesh_files]}, indent=1))
    shards = [(i, min(args.shard_size, args.samples - i * args.shard_size))
              for i in range(-(-args.samples // args.shard_size))]
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [pool.submit(write_shard, args.out, args.split, args.seed, i, n, cfg, mesh_files)
                   for i, n in shards]
        for future in tqdm(futures, desc=f"{args.split} shards", unit="shard"):
            future.result()


if __name__ == "__main__":
    main()
