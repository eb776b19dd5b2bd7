"""Make ``examples/example.ply``: a virtual scan of a torus fused to a box, the README's cloud.

    python -m examples.make_example

The shape is ``training.known_shapes.torus_on_box_parts`` (trimesh primitives, a manifold3d union),
scanned from 8 random views by the project's time-of-flight scanner (``training.scanner``, the benchmark protocol) with
noise σ = 0.2% of the largest side along each ray, and thinned to 8000 points: a binary PLY of
float32 x, y, z, in units of the shape (largest side 1). Deterministic (fixed seed).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from training.known_shapes import torus_on_box_parts
from training.scanner import scan

NUM_POINTS = 8000
NUM_VIEWS = 8
NOISE_SIGMA = 0.002
SEED = 7


def main() -> None:
    rng = np.random.default_rng(SEED)
    points = scan(torus_on_box_parts()[0], NUM_VIEWS, NOISE_SIGMA, rng)
    points = points[rng.choice(len(points), NUM_POINTS, replace=False)].astype(np.float32)
    out = Path(__file__).resolve().parent / "example.ply"
    out.write_bytes(trimesh.PointCloud(points).export(file_type="ply", encoding="binary"))
    print(f"wrote {len(points)} points to {out}")


if __name__ == "__main__":
    main()
