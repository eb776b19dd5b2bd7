"""Synthetic shapes of known topology in a unit frame (largest side 1, centred at the origin,
like the benchmark test sets), and clouds sampled on them: what the tests, training's
topology validation and ``bench.topology`` mesh without the benchmark data."""
from __future__ import annotations

import numpy as np
import trimesh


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


def two_holed_box_mesh() -> trimesh.Trimesh:
    """A 1 × 0.5 × 0.3 box with two cylindrical through holes of diameter 0.24 along z:
    genus 2."""
    box = trimesh.creation.box(extents=(1.0, 0.5, 0.3))
    drills = [trimesh.creation.cylinder(radius=0.12, height=1.0, sections=64) for _ in range(2)]
    drills[0].apply_translation((-0.25, 0.0, 0.0))
    drills[1].apply_translation((0.25, 0.0, 0.0))
    return unit_frame(trimesh.boolean.difference([box, *drills], engine="manifold"))


def torus_on_box_parts() -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """The bundled example's shape (a 0.8 × 0.5 × 0.25 box with an upright torus of radii
    0.3 / 0.09 rising from its top, one piece of genus 1) and its box alone, both in the shape's
    unit frame: the box's faces are where the example's flat faces are judged."""
    box = trimesh.creation.box(extents=(0.8, 0.5, 0.25))
    torus = trimesh.creation.torus(major_radius=0.3, minor_radius=0.09,
                                   major_sections=64, minor_sections=32)
    torus.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0)))
    torus.apply_translation((0.0, 0.0, 0.125 + 0.3 - 0.05))
    shape = trimesh.boolean.union([box, torus], engine="manifold")
    shift, scale = -shape.bounds.mean(axis=0), 1.0 / shape.extents.max()
    for mesh in (shape, box):
        mesh.apply_translation(shift)
        mesh.apply_scale(scale)
    return shape, box
