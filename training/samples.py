"""Precomputed training samples: scan a shape, place queries, exact SDF, in-cell kNN, into shards.

    python -m training.samples --samples 12000 --out data/train

One sample = a virtual scan of one randomly rotated shape (``training.scanner``), normalised to
the model frame exactly as serving normalises a cloud (``surfr.core.features.Normalisation``), with
queries, their ground-truth signed distances (model-frame units, negative inside) and the in-cell
kNN of every query at every scale. Shapes come from every family of ``SampleConfig.family_weights``;
point counts and scan set-ups vary per shard and sample. Shard i of a seed is a pure function of (seed, i): generation is
deterministic and resumable (existing shards are kept).
"""
from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh
from tqdm import tqdm

from surfr.core.contract import K, SCALES
from surfr.core.features import InCellKNN, Normalisation
from training.scanner import scan
from training.organic import FAMILIES
from training.shapes import list_mesh_files, load_mesh, procedural_solid, rotate_and_normalise

QUERY_SURFACE, QUERY_NEAR_POINTS, QUERY_UNIFORM = 0, 1, 2

DATA_ROOT = Path(os.environ.get("SURFR_DATA", Path(__file__).resolve().parents[1] / "data"))
"""The data folder (``meshes/``, ``testsets/``; its README has the layout): ``SURFR_DATA``, or
``data/`` in the checkout (link the data set's two folders there)."""
DEFAULT_TRAIN_MESHES = DATA_ROOT / "meshes" / "train-cad"
DEFAULT_VAL_MESHES = DATA_ROOT / "meshes" / "val-abc"


@dataclass(frozen=True)
class SampleConfig:
    point_counts: tuple[int, ...] = (1024, 2048, 4096, 8192, 16384, 32768)
    point_count_weights: tuple[float, ...] = (0.14, 0.19, 0.28, 0.19, 0.12, 0.08)
    """Points per cloud: one count per shard (a batch needs one P), drawn with these weights, so
    sparse and dense clouds are in distribution (mean ≈ 8k; the paper's 6k). 32k since the model
    trained up to 16k did worse on dense 20k–50k scans than on the same scans subsampled to 16k
    (docs/design.md, *Training data*)."""
    num_queries: int = 1000
    surface_fraction: float = 0.5      # on the surface, offset along the normal
    near_points_fraction: float = 0.3  # around input points: where meshing evaluates
    surface_offset: float = 0.02       # U[-a, a] along the normal, unit-frame (largest side 1)
    near_points_sigma: float = 0.02    # Gaussian offset around input points, unit frame
    min_views: int = 5
    max_views: int = 30
    max_noise: float = 0.05            # largest σ along the ray, unit frame
    clean_fraction: float = 0.3        # share of noise-free scans
    low_noise_fraction: float = 0.4    # share with σ ~ U[0, 0.01]; the rest σ ~ U[0.01, max_noise]
    samples_per_shape: int = 2         # scans (each its own rotation) of one generated shape
    family_weights: tuple[tuple[str, float], ...] = (
        ("csg", 0.26), ("cad", 0.12), ("blob", 0.14), ("warped", 0.08), ("tubes", 0.12),
        ("genus", 0.08), ("thin", 0.08), ("gaps", 0.06), ("sheet", 0.10))
    """Shape families (``training.organic.FAMILIES`` plus CSG solids and the train-cad meshes)."""
    k: int = K

    def noise_sigma(self, rng: np.random.Generator) -> float:
        u = rng.random()
        if u < self.clean_fraction:
            return 0.0
        if u < self.clean_fraction + self.low_noise_fraction:
            return float(rng.uniform(0.0, 0.01))
        return float(rng.uniform(0.01, self.max_noise))


def signed_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Exact distance to the mesh, negative inside (majority of 3 parity rays)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32)),
                                         nsamples=3).numpy()


def make_sample(mesh: trimesh.Trimesh, rng: np.random.Generator, cfg: SampleConfig,
                num_points: int = 6000, surface_only: bool = False) -> dict[str, np.ndarray]:
    """One sample of ``num_points`` points from a unit-frame ``mesh``; arrays in the model frame
    of its noisy scan."""
    sigma = cfg.noise_sigma(rng)
    views = int(rng.integers(cfg.min_views, cfg.max_views + 1))
    cloud = scan(mesh, views, sigma, rng)
    zoom = 1
    while len(cloud) < num_points and zoom < 4:
        zoom *= 2
        cloud = np.concatenate([cloud, scan(mesh, views, sigma, rng, zoom=zoom)])
    cloud = cloud[rng.choice(len(cloud), num_points, replace=len(cloud) < num_points)]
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
        "scales": np.asarray(SCALES, np.int16), "k": np.int16(cfg.k),
    }


def training_shape(family: str, rng: np.random.Generator, mesh_files: list[Path]
                   ) -> trimesh.Trimesh:
    """A random shape of ``family`` (unit frame, not yet rotated); retries a failed draw."""
    for _ in range(5):
        try:
            if family == "cad":
                return load_mesh(mesh_files[int(rng.integers(len(mesh_files)))])
            if family == "csg":
                return procedural_solid(rng)
            mesh = FAMILIES[family](rng)
            if mesh.is_watertight:
                return mesh
        except ValueError:
            pass
    return procedural_solid(rng)


def _shard_shapes(rng: np.random.Generator, count: int, cfg: SampleConfig,
                  mesh_files: list[Path]):
    names = [name for name, _ in cfg.family_weights if name != "cad" or mesh_files]
    weights = np.array([w for name, w in cfg.family_weights if name in names])
    while count > 0:
        family = str(rng.choice(names, p=weights / weights.sum()))
        shape = training_shape(family, rng, mesh_files)
        for _ in range(min(count, cfg.samples_per_shape)):
            count -= 1
            yield rotate_and_normalise(shape, rng)


def write_shard(out: Path, split: str, seed: int, shard: int, count: int, cfg: SampleConfig,
                mesh_files: list[Path]) -> Path:
    """Generate shard ``shard`` of ``count`` training samples to ``out``/{split}-{shard:05d}.npz;
    all samples of a shard have the same point count (drawn from ``cfg.point_counts``)."""
    path = out / f"{split}-{shard:05d}.npz"
    if path.exists():
        return path
    rng = np.random.default_rng([seed, shard])
    weights = np.asarray(cfg.point_count_weights)
    num_points = int(rng.choice(cfg.point_counts, p=weights / weights.sum()))
    samples = [make_sample(mesh, rng, cfg, num_points)
               for mesh in _shard_shapes(rng, count, cfg, mesh_files)]
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **{key: np.stack([s[key] for s in samples]) for key in samples[0]})
    tmp.rename(path)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--samples", type=int, default=12000)
    parser.add_argument("--shard-size", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--meshes", type=Path, default=DEFAULT_TRAIN_MESHES,
                        help="training mesh folder (default: meshes/train-cad in DATA_ROOT)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    cfg = SampleConfig()
    mesh_files = [p for p in (list_mesh_files(args.meshes) if args.meshes.exists() else [])
                  if load_mesh(p).is_watertight]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "train-config.json").write_text(json.dumps(
        {"sample_config": asdict(cfg), "seed": args.seed, "samples": args.samples,
         "scales": SCALES, "meshes": [p.name for p in mesh_files]}, indent=1))
    shards = [(i, min(args.shard_size, args.samples - i * args.shard_size))
              for i in range(-(-args.samples // args.shard_size))]
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [pool.submit(write_shard, args.out, "train", args.seed, i, n, cfg, mesh_files)
                   for i, n in shards]
        for future in tqdm(futures, desc="train shards", unit="shard"):
            future.result()


if __name__ == "__main__":
    main()
