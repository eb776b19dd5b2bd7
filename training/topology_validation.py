"""Topology in validation: meshes of shapes of known genus (a sphere, a torus, the holed box
over eight clouds, a box with two holes), so that the checkpoint kept as best never adds a
handle that an earlier best did not.

    python -m training.topology_validation CKPT [CKPT ...]

Each shape is sampled (6,000 points, seeded) and meshed at ``TOPOLOGY_RESOLUTION`` through the
serving meshing code (``training.validation.mesh_cloud``); a mesh's error is the number of
handles its largest component has too many or too few, |Euler − (2 − 2·genus)| / 2, and an
empty mesh counts ``EMPTY_MESH_ERRORS``.
"""
from __future__ import annotations

import argparse
import functools
from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh

from surfr.core.features import Normalisation
from training.known_shapes import (holed_box_mesh, sample_cloud, sphere_mesh, torus_mesh,
                                   two_holed_box_mesh)

TOPOLOGY_RESOLUTION = 64
EMPTY_MESH_ERRORS = 4
HOLED_BOX_SEEDS = tuple(range(3, 11))


@functools.lru_cache(maxsize=1)
def topology_clouds() -> tuple[tuple[str, int, np.ndarray], ...]:
    """(name, genus, model-frame points) of every shape's cloud."""
    shapes = [("sphere", 0, sphere_mesh(), 1), ("torus", 1, torus_mesh(), 2),
              *((f"holed_box{seed}", 1, holed_box_mesh(), seed) for seed in HOLED_BOX_SEEDS),
              ("two_holed_box", 2, two_holed_box_mesh(), 4)]
    clouds = []
    for name, genus, mesh, seed in shapes:
        points = sample_cloud(mesh, seed=seed)
        clouds.append((name, genus, Normalisation.fit(points).to_model(points)))
    return tuple(clouds)


def handle_errors(vertices: np.ndarray, faces: np.ndarray, genus: int) -> int:
    """Handles the mesh's largest component has too many or too few for ``genus``."""
    if not len(faces):
        return EMPTY_MESH_ERRORS
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    largest = max(mesh.split(only_watertight=False), key=lambda part: part.area)
    return abs(largest.euler_number - (2 - 2 * genus)) // 2


def topology_figures(mesh_of: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
                     ) -> dict[str, float]:
    """``val_topology_errors`` (handles wrong, summed over the shapes) and
    ``val_topology_exact`` (the share of shapes meshed with their genus) of the meshes
    ``mesh_of`` makes of each cloud (model-frame points → vertices, faces)."""
    errors = [handle_errors(*mesh_of(points), genus) for _, genus, points in topology_clouds()]
    return {"val_topology_errors": int(sum(errors)),
            "val_topology_exact": float(np.mean([e == 0 for e in errors]))}


def model_topology_figures(model) -> dict[str, float]:
    """``topology_figures`` of a torch model's meshes (``training.validation.mesh_cloud``)."""
    from training.validation import TorchSDF, mesh_cloud  # validation imports this module
    return topology_figures(lambda points: mesh_cloud(TorchSDF(model, points), points,
                                                      TOPOLOGY_RESOLUTION))


def main(argv: list[str] | None = None) -> None:
    from training.model import load_checkpoint
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", type=Path, nargs="+")
    args = parser.parse_args(argv)
    for path in args.checkpoints:
        model, _ = load_checkpoint(path)
        print(path, model_topology_figures(model))


if __name__ == "__main__":
    main()
