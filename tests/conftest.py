"""Shared fixtures: synthetic shapes with their clouds, one engine per session, Chamfer distance.

Every shape is made by ``training.known_shapes`` (trimesh primitives, manifold3d booleans) in a unit frame
(largest side 1, centred at the origin, like the benchmark test sets), so tests never read the
benchmark data.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from training.known_shapes import (holed_box_mesh, sample_cloud, sphere_mesh,  # noqa: F401 (for the tests)
                                   torus_mesh, two_holed_box_mesh, unit_frame)
from surfr.model.engine import Engine

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Shape:
    """A watertight ground-truth mesh, its genus, and a cloud sampled on it (unit frame)."""

    name: str
    mesh: trimesh.Trimesh
    genus: int
    points: np.ndarray


@pytest.fixture(scope="session")
def sphere() -> Shape:
    mesh = sphere_mesh()
    return Shape("sphere", mesh, 0, sample_cloud(mesh, seed=1))


@pytest.fixture(scope="session")
def torus() -> Shape:
    mesh = torus_mesh()
    return Shape("torus", mesh, 1, sample_cloud(mesh, seed=2))


@pytest.fixture(scope="session")
def holed_box() -> Shape:
    mesh = holed_box_mesh()
    return Shape("holed box", mesh, 1, sample_cloud(mesh, seed=3))


@pytest.fixture(scope="session")
def engine() -> Engine:
    """The shipped graphs, two threads (the machine's cores)."""
    return Engine(threads=2)


def chamfer_distance(a: trimesh.Trimesh, b: trimesh.Trimesh, samples: int = 20000,
                     seed: int = 0) -> float:
    """Symmetric Chamfer distance as the benchmarks define it (mean nearest-sample distance one
    way plus the other, unsquared), on ``samples`` area-weighted samples of each mesh."""
    rng = np.random.default_rng(seed)
    pa, _ = trimesh.sample.sample_surface(a, samples, seed=rng)
    pb, _ = trimesh.sample.sample_surface(b, samples, seed=rng)
    return float(cKDTree(pb).query(pa)[0].mean() + cKDTree(pa).query(pb)[0].mean())


def largest_component(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The connected component with the most faces."""
    parts = mesh.split(only_watertight=False)
    return max(parts, key=lambda part: len(part.faces))
