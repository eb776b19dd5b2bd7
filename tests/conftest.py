"""Shared fixtures: synthetic shapes with their clouds, one engine per session, Chamfer distance.

Every shape is made here (trimesh primitives, manifold3d booleans) in a unit frame (largest side
1, centred at the origin, like the benchmark test sets), so tests never read the benchmark data.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from surfr.model.engine import Engine

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Shape:
    """A watertight ground-truth mesh, its genus, and a cloud sampled on it (unit frame)."""

    name: str
    mesh: trimesh.Trimesh
    genus: int
    points: np.ndarray


def unit_frame(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh centred on its bounding box with largest side 1."""
    mesh = mesh.copy()
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    mesh.apply_scale(1.0 / mesh.extents.max())
    return mesh


def sample_cloud(mesh: trimesh.Trimesh, num_points: int = 6000, noise: float = 0.0,
                 seed: int = 0) -> np.ndarray:
    """Area-weighted surface samples [P, 3], with isotropic Gaussian noise σ = ``noise``."""
    rng = np.random.default_rng(seed)
    points, _ = trimesh.sample.sample_surface(mesh, num_points, seed=rng)
    return points + rng.normal(0.0, noise, points.shape) if noise > 0 else points


def sphere_mesh() -> trimesh.Trimesh:
    return unit_frame(trimesh.creation.icosphere(subdivisions=5))


def torus_mesh() -> trimesh.Trimesh:
    """Radii 0.35 / 0.15 before normalising: a hole of 40% of the width, a tube of 30%."""
    return unit_frame(trimesh.creation.torus(major_radius=0.35, minor_radius=0.15,
                                             major_sections=96, minor_sections=48))


def holed_box_mesh() -> trimesh.Trimesh:
    """A 1 × 0.8 × 0.5 box with a cylindrical through hole of diameter 0.36 along z."""
    box = trimesh.creation.box(extents=(1.0, 0.8, 0.5))
    drill = trimesh.creation.cylinder(radius=0.18, height=1.0, sections=96)
    return unit_frame(trimesh.boolean.difference([box, drill], engine="manifold"))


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
