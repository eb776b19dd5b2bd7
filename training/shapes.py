"""Training shapes: procedural CAD-like solids (exact booleans with manifold3d) and mesh files.

Every shape comes out as a ``trimesh.Trimesh`` randomly rotated and normalised like the benchmark
ground truth: bounding-box centre at the origin, largest side 1.
"""
from __future__ import annotations

import functools
from pathlib import Path

import manifold3d as m3
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

MESH_SUFFIXES = {".stl", ".obj", ".off", ".ply"}


def _random_polygon(rng: np.random.Generator) -> m3.CrossSection:
    """A star-shaped polygon (5–12 vertices) or a rounded rectangle, radius ~0.5."""
    if rng.random() < 0.5:
        n = int(rng.integers(5, 13))
        angles = np.sort(rng.uniform(0, 2 * np.pi, n))
        radii = rng.uniform(0.25, 0.6, n)
        return m3.CrossSection([np.stack([radii * np.cos(angles), radii * np.sin(angles)], 1)])
    w, h = rng.uniform(0.3, 1.0, 2)
    return m3.CrossSection.square((w, h), center=True).offset(
        float(rng.uniform(0.02, 0.15)), m3.JoinType.Round, circular_segments=24)


def random_primitive(rng: np.random.Generator) -> m3.Manifold:
    """One box, cylinder (or cone), sphere, torus or extrusion, randomly sized, rotated, placed."""
    kind = rng.choice(["box", "cylinder", "sphere", "torus", "extrusion"], p=[.3, .25, .15, .1, .2])
    if kind == "box":
        solid = m3.Manifold.cube(tuple(rng.uniform(0.1, 1.0, 3)), center=True)
    elif kind == "cylinder":
        r = float(rng.uniform(0.05, 0.4))
        top = r if rng.random() < 0.7 else float(rng.uniform(0.0, r))
        solid = m3.Manifold.cylinder(float(rng.uniform(0.1, 1.0)), r, top, 48, center=True)
    elif kind == "sphere":
        solid = m3.Manifold.sphere(float(rng.uniform(0.1, 0.45)), 48)
    elif kind == "torus":
        major = float(rng.uniform(0.15, 0.4))
        minor = float(rng.uniform(0.03, major * 0.6))
        ring = m3.CrossSection.circle(minor, 24).translate((major, 0.0))
        solid = m3.Manifold.revolve(ring, 48)
    else:
        solid = m3.Manifold.extrude(_random_polygon(rng), float(rng.uniform(0.05, 0.6))
                                    ).translate((0.0, 0.0, -0.2))
    angles = rng.uniform(0, 360, 3) if rng.random() < 0.6 else 90.0 * rng.integers(0, 4, 3)
    return solid.rotate(tuple(float(a) for a in angles)).translate(tuple(rng.uniform(-0.35, 0.35, 3)))


def procedural_solid(rng: np.random.Generator) -> trimesh.Trimesh:
    """A random union of 1–5 primitives minus 0–3 others: watertight by construction."""
    solid = random_primitive(rng)
    for _ in range(int(rng.integers(0, 5))):
        solid = solid + random_primitive(rng)
    for _ in range(int(rng.integers(0, 4))):
        cut = solid - random_primitive(rng)
        if cut.volume() > 0.3 * solid.volume():
            solid = cut
    mesh = solid.to_mesh()
    return trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts),
                           process=True)


def list_mesh_files(folder: Path) -> list[Path]:
    return sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in MESH_SUFFIXES)


@functools.lru_cache(maxsize=64)
def load_mesh(path: Path) -> trimesh.Trimesh:
    """A mesh file, read once per process (callers copy before changing it:
    ``rotate_and_normalise`` does)."""
    mesh = trimesh.load(path, force="mesh", process=True)
    if len(mesh.faces) == 0:
        raise ValueError(f"{path} has no triangles")
    return mesh


def rotate_and_normalise(mesh: trimesh.Trimesh, rng: np.random.Generator | None) -> trimesh.Trimesh:
    """A random rotation (none if ``rng`` is None), then bbox centre → 0 and largest side → 1."""
    mesh = mesh.copy()
    if rng is not None:
        transform = np.eye(4)
        transform[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        mesh.apply_transform(transform)
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    mesh.apply_scale(1.0 / float((hi - lo).max()))
    return mesh
