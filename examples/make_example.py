"""Make ``examples/example.ply``: a virtual scan of a torus fused to a box, the README's cloud.

    python examples/make_example.py

The shape is synthesised here (trimesh primitives, a manifold3d union), scanned from 8 random
views by the project's time-of-flight scanner (``training.scanner``, the benchmark protocol) with
noise σ = 0.2% of the largest side along each ray, and thinned to 8000 points: a binary PLY of
float32 x, y, z, in units of the shape (largest side 1). Deterministic (fixed seed).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from training.scanner import scan

NUM_POINTS = 8000
NUM_VIEWS = 8
NOISE_SIGMA = 0.002
SEED = 7


def torus_on_box() -> trimesh.Trimesh:
    """A 0.8 × 0.5 × 0.25 box with an upright torus (radii 0.3 / 0.09) rising from its top."""
    box = trimesh.creation.box(extents=(0.8, 0.5, 0.25))
    torus = trimesh.creation.torus(major_radius=0.3, minor_radius=0.09,
                                   major_sections=64, minor_sections=32)
    torus.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
    torus.apply_translation((0.0, 0.0, 0.125 + 0.3 - 0.05))
    shape = trimesh.boolean.union([box, torus], engine="manifold")
    shape.apply_translation(-shape.bounds.mean(axis=0))
    shape.apply_scale(1.0 / shape.extents.max())
    return shape


def main() -> None:
    rng = np.random.default_rng(SEED)
    points = scan(torus_on_box(), NUM_VIEWS, NOISE_SIGMA, rng)
    points = points[rng.choice(len(points), NUM_POINTS, replace=False)].astype(np.float32)
    out = Path(__file__).resolve().parent / "example.ply"
    out.write_bytes(trimesh.PointCloud(points).export(file_type="ply", encoding="binary"))
    print(f"wrote {len(points)} points to {out}")


if __name__ == "__main__":
    main()
