"""Organic, perforated, thin and narrow-gap training shapes, generated on the fly.

The CSG solids of ``training.shapes`` are all boxy and thick; scans from users are statues, animals,
hands, handles and blades. Each family here covers one failure the first model showed: smooth
blobs (metaballs, noise-warped implicit fields), genus > 0 (handles, perforated shells), tubes
along random splines (limbs, tails), thin plates and rods (1–3% of the largest side), narrow
gaps (fingers, legs side by side) and CAD sheet parts (2–8% thick, holes, flanges). Implicit
families are meshed by marching cubes on a grid over [-0.6, 0.6]^3; thin, gap and sheet
families use manifold3d's exact solids (a grid cannot resolve 1%).
Every function returns a watertight ``trimesh.Trimesh`` in an arbitrary frame: callers rotate and
normalise it (``training.shapes.rotate_and_normalise``).
"""
from __future__ import annotations

from collections.abc import Callable

import manifold3d as m3
import numpy as np
import trimesh
from scipy.interpolate import CubicSpline
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

GRID_HALF_EXTENT = 0.6
"""Implicit fields are sampled over [-GRID_HALF_EXTENT, GRID_HALF_EXTENT]^3 (shape units)."""


def _grid(resolution: int) -> tuple[np.ndarray, float]:
    axis = np.linspace(-GRID_HALF_EXTENT, GRID_HALF_EXTENT, resolution)
    xyz = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    return xyz, float(axis[1] - axis[0])


def mesh_implicit(field: Callable[[np.ndarray], np.ndarray], resolution: int = 96
                  ) -> trimesh.Trimesh:
    """Marching cubes of ``field`` [N, 3] → [N] (negative inside) at level 0; the grid border
    is forced outside so the surface is closed. Raises ``ValueError`` if nothing is inside."""
    xyz, step = _grid(resolution)
    values = field(xyz).reshape(resolution, resolution, resolution).astype(np.float32)
    values[[0, -1]] = values[:, [0, -1]] = values[:, :, [0, -1]] = 1.0
    if values.min() >= 0:
        raise ValueError("the implicit field has no inside")
    verts, faces, _, _ = marching_cubes(values, 0.0, spacing=(step,) * 3)
    mesh = trimesh.Trimesh(verts - GRID_HALF_EXTENT, faces[:, ::-1], process=True)
    if mesh.volume < 0:
        mesh.invert()
    return _largest_component(mesh)


def _largest_component(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    parts = mesh.split(only_watertight=True)
    if len(parts) == 0:
        raise ValueError("marching cubes gave no closed surface")
    return max(parts, key=lambda m: m.volume)


def _fourier_warp(rng: np.random.Generator, amplitude: float) -> Callable[[np.ndarray], np.ndarray]:
    """A smooth random displacement field: a few random low-frequency sinusoids per axis."""
    modes = int(rng.integers(3, 7))
    freq = rng.normal(0, 1, (modes, 3)) * rng.uniform(2, 7, (modes, 1))
    phase = rng.uniform(0, 2 * np.pi, modes)
    direction = rng.normal(0, 1, (modes, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    weights = amplitude * rng.uniform(0.3, 1.0, modes)

    def warp(x: np.ndarray) -> np.ndarray:
        return x + (np.sin(x @ freq.T + phase) * weights) @ direction
    return warp


def metaball_blob(rng: np.random.Generator) -> trimesh.Trimesh:
    """A smooth organic blob: iso-surface of a sum of 3–10 Gaussian balls, optionally warped."""
    n = int(rng.integers(3, 11))
    centres = rng.uniform(-0.28, 0.28, (n, 3)) * rng.uniform(0.5, 1.0, 3)
    radii = rng.uniform(0.07, 0.22, n)
    warp = _fourier_warp(rng, float(rng.uniform(0.0, 0.04)))

    def field(x: np.ndarray) -> np.ndarray:
        x = warp(x)
        d2 = ((x[:, None, :] - centres[None]) ** 2).sum(-1)
        return 0.5 - np.exp(-d2 / radii ** 2).sum(1)
    return mesh_implicit(field)


def warped_superquadric(rng: np.random.Generator) -> trimesh.Trimesh:
    """An ellipsoid/superquadric with a noise-warped surface (rocks, fruit, heads, bodies)."""
    axes = rng.uniform(0.15, 0.45, 3)
    exponent = float(rng.uniform(1.2, 4.0))
    warp = _fourier_warp(rng, float(rng.uniform(0.01, 0.06)))

    def field(x: np.ndarray) -> np.ndarray:
        x = warp(x)
        r = (np.abs(x / axes) ** exponent).sum(1) ** (1.0 / exponent)
        return (r - 1.0) * axes.min()
    return mesh_implicit(field)


def _spline(rng: np.random.Generator, start: np.ndarray, length: float, samples: int
            ) -> np.ndarray:
    """Points along a smooth random curve from ``start`` (a random walk through 4 knots)."""
    direction = rng.normal(0, 1, 3)
    knots = [start]
    for _ in range(3):
        direction = direction / np.linalg.norm(direction) + rng.normal(0, 0.6, 3)
        knots.append(knots[-1] + length / 3 * direction / np.linalg.norm(direction))
    knots = np.clip(np.array(knots), -0.5, 0.5)
    return CubicSpline(np.linspace(0, 1, 4), knots)(np.linspace(0, 1, samples))


def _tube_field(curves: list[np.ndarray], radii: list[np.ndarray]
                ) -> Callable[[np.ndarray], np.ndarray]:
    """Approximate SDF of tubes: min over nearby curve samples of |x − c| − r(c)."""
    centres, radius = np.concatenate(curves), np.concatenate(radii)
    tree = cKDTree(centres)

    def field(x: np.ndarray) -> np.ndarray:
        dist, index = tree.query(x, k=8, distance_upper_bound=0.3)
        r = np.where(np.isfinite(dist), radius[np.minimum(index, len(radius) - 1)], 0.0)
        return np.min(np.where(np.isfinite(dist), dist - r, 0.3), axis=1)
    return field


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def tube_creature(rng: np.random.Generator) -> trimesh.Trimesh:
    """A body with 1–8 limbs along random splines, tapering (animals, tails, arachnid legs)."""
    body_axes = rng.uniform(0.06, 0.2, 3)
    legs = int(rng.integers(1, 9))
    curves, radii = [], []
    for _ in range(legs):
        start = rng.normal(0, 1, 3)
        start = start / np.linalg.norm(start) * body_axes * 0.8
        curve = _spline(rng, start, float(rng.uniform(0.3, 0.7)), 200)
        r0 = float(rng.uniform(0.02, 0.05))
        curves.append(curve)
        radii.append(np.linspace(r0, r0 * rng.uniform(0.4, 1.0), len(curve)))
    tubes = _tube_field(curves, radii)

    def field(x: np.ndarray) -> np.ndarray:
        body = (np.linalg.norm(x / body_axes, axis=1) - 1.0) * body_axes.min()
        return _smooth_min(body, tubes(x), 0.03)
    return mesh_implicit(field, resolution=112)


def _manifold_mesh(solid: m3.Manifold) -> trimesh.Trimesh:
    mesh = solid.to_mesh()
    if len(mesh.tri_verts) == 0:
        raise ValueError("the solid is empty")
    return trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts),
                           process=True)


def _place(solid: m3.Manifold, rng: np.random.Generator, spread: float) -> m3.Manifold:
    return solid.rotate(tuple(float(a) for a in rng.uniform(0, 360, 3))).translate(
        tuple(float(t) for t in rng.uniform(-spread, spread, 3)))


def genus_shape(rng: np.random.Generator) -> trimesh.Trimesh:
    """Genus > 0: chained tori (handles), or a shell / block perforated by through-holes."""
    kind = rng.choice(["tori", "perforated_shell", "perforated_block"])
    if kind == "tori":
        solid = None
        for _ in range(int(rng.integers(1, 4))):
            major = float(rng.uniform(0.15, 0.35))
            ring = m3.CrossSection.circle(float(rng.uniform(0.03, 0.3 * major)), 24)
            torus = _place(m3.Manifold.revolve(ring.translate((major, 0.0)), 64), rng, 0.2)
            solid = torus if solid is None else solid + torus
        return _manifold_mesh(solid)
    if kind == "perforated_shell":
        radius = float(rng.uniform(0.3, 0.5))
        thickness = float(rng.uniform(0.03, 0.1)) * radius
        solid = m3.Manifold.sphere(radius, 64) - m3.Manifold.sphere(radius - thickness, 64)
        if rng.random() < 0.5:
            size = tuple(rng.uniform(0.5, 1.0, 3))
            inner = tuple(s - 2 * thickness for s in size)
            solid = m3.Manifold.cube(size, center=True) - m3.Manifold.cube(inner, center=True)
        holes = int(rng.integers(2, 7))
    else:
        solid = m3.Manifold.cube(tuple(rng.uniform(0.3, 1.0, 3)), center=True)
        holes = int(rng.integers(1, 6))
    for _ in range(holes):
        hole = m3.Manifold.cylinder(2.0, float(rng.uniform(0.03, 0.15)), -1.0, 32, center=True)
        cut = solid - _place(hole, rng, 0.2)
        if cut.volume() > 0.4 * solid.volume():
            solid = cut
    return _manifold_mesh(solid)


def thin_part(rng: np.random.Generator) -> trimesh.Trimesh:
    """Plates, rods, blades and their unions, 1–3% of the largest side thick (blades, handles,
    brackets, a hammer)."""
    thickness = float(rng.uniform(0.01, 0.03))
    kind = rng.choice(["plate", "rod", "blade", "bracket", "hammer"])
    if kind == "plate":
        solid = m3.Manifold.cube((1.0, float(rng.uniform(0.1, 0.8)), thickness), center=True)
    elif kind == "rod":
        solid = m3.Manifold.cylinder(1.0, thickness / 2, thickness / 2, 24, center=True)
    elif kind == "blade":
        n = int(rng.integers(3, 7))
        x = np.sort(rng.uniform(-0.5, 0.5, n))
        outline = np.concatenate([np.stack([x, rng.uniform(0.02, 0.12, n)], 1),
                                  np.stack([x[::-1], -rng.uniform(0.0, 0.06, n)], 1)])
        solid = m3.Manifold.extrude(m3.CrossSection([outline[::-1]]), thickness)
    elif kind == "bracket":
        arm = (1.0, float(rng.uniform(0.1, 0.4)), thickness)
        solid = m3.Manifold.cube(arm, center=True)
        other = m3.Manifold.cube(arm, center=True).rotate((0.0, float(rng.uniform(30, 150)), 0.0))
        solid = solid + other.translate((0.5, 0.0, 0.0))
    else:
        handle = m3.Manifold.cylinder(1.0, thickness, thickness, 24, center=True)
        head = m3.Manifold.cube(tuple(rng.uniform([0.05, 0.05, 0.2], [0.12, 0.12, 0.35])),
                                center=True).translate((0.0, 0.0, 0.5))
        solid = handle + head.rotate((90.0, 0.0, 0.0)).translate((0.0, -0.5, 0.5))
    if rng.random() < 0.5:  # a second thin member crossing the first
        extra = m3.Manifold.cylinder(float(rng.uniform(0.3, 0.8)), thickness / 2, thickness / 2,
                                     24, center=True)
        solid = solid + _place(extra, rng, 0.15)
    return _manifold_mesh(solid)


def narrow_gaps(rng: np.random.Generator) -> trimesh.Trimesh:
    """Parallel fingers or legs on a base, separated by gaps of 1–4% of the largest side."""
    fingers = int(rng.integers(2, 6))
    radius = float(rng.uniform(0.03, 0.07))
    gap = float(rng.uniform(0.01, 0.04))
    length = float(rng.uniform(0.4, 0.9))
    base = m3.Manifold.cube((fingers * (2 * radius + gap) + 0.05, 2.5 * radius,
                             float(rng.uniform(0.1, 0.3))), center=True)
    solid = base
    for i in range(fingers):
        x = (i - (fingers - 1) / 2) * (2 * radius + gap)
        finger_length = length * float(rng.uniform(0.7, 1.0))
        finger = m3.Manifold.cylinder(finger_length, radius, radius * rng.uniform(0.7, 1.0), 32)
        tip = m3.Manifold.sphere(radius * 0.95, 32).translate((0.0, 0.0, finger_length))
        solid = solid + (finger + tip).rotate((float(rng.uniform(-4, 4)), 0.0, 0.0)).translate(
            (x, 0.0, 0.0))
    return _manifold_mesh(solid)


def sheet_part(rng: np.random.Generator) -> trimesh.Trimesh:
    """CAD sheet and plate parts 2–8% of the largest side thick (log-uniform): a plate with bolt
    holes and slots, optionally bent into an L or U profile, with ribs or bosses. Between the
    thin family's blades and the boxy CSG solids, as brackets and covers are in the ABC set."""
    thickness = float(np.exp(rng.uniform(np.log(0.02), np.log(0.08))))
    width = float(rng.uniform(0.2, 0.8))
    plate = m3.Manifold.cube((1.0, width, thickness), center=True)
    solid = plate
    profile = rng.choice(["flat", "L", "U"], p=[0.4, 0.35, 0.25])
    if profile != "flat":
        height = float(rng.uniform(0.15, 0.6))
        flange = m3.Manifold.cube((thickness, width, height), center=False).translate(
            (0.5 - thickness, -width / 2, -thickness / 2))
        solid = solid + flange
        if profile == "U":
            solid = solid + flange.translate((thickness - 1.0, 0.0, 0.0))
    for _ in range(int(rng.integers(0, 7))):  # bolt holes and slots through the plate
        radius = float(rng.uniform(0.015, min(0.1, width / 4)))
        hole = m3.Manifold.cylinder(4 * thickness, radius, radius, 32, center=True)
        if rng.random() < 0.3:
            length = float(rng.uniform(0.05, 0.25))
            hole = hole + hole.translate((length, 0.0, 0.0)) + m3.Manifold.cube(
                (length, 2 * radius, 4 * thickness), center=True).translate((length / 2, 0.0, 0.0))
        at = rng.uniform([-0.45, -width / 2 + radius], [0.45 - radius, width / 2 - radius])
        solid = solid - hole.translate((float(at[0]), float(at[1]), 0.0))
    if rng.random() < 0.4:  # ribs or bosses on one face
        for _ in range(int(rng.integers(1, 4))):
            if rng.random() < 0.5:
                rib = m3.Manifold.cube((float(rng.uniform(0.3, 0.9)), thickness,
                                        float(rng.uniform(1.0, 4.0)) * thickness), center=True)
                rib = rib.rotate((0.0, 0.0, float(rng.uniform(0, 180))))
            else:
                r = float(rng.uniform(0.02, 0.08))
                rib = m3.Manifold.cylinder(float(rng.uniform(1.0, 4.0)) * thickness, r, r, 32)
            at = rng.uniform([-0.4, -width / 3], [0.4, width / 3])
            solid = solid + rib.translate((float(at[0]), float(at[1]), thickness / 2))
    return _manifold_mesh(solid)


FAMILIES: dict[str, Callable[[np.random.Generator], trimesh.Trimesh]] = {
    "blob": metaball_blob,
    "warped": warped_superquadric,
    "tubes": tube_creature,
    "genus": genus_shape,
    "thin": thin_part,
    "gaps": narrow_gaps,
    "sheet": sheet_part,  # last: earlier families keep their validation shapes
}
"""Shape family name → generator; ``training.samples`` mixes them with the CSG solids and meshes."""
