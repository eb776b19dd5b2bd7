"""Procedural scenes in metres: a yard, a room, and the families training needs one at a time.

A scene is built from (kind, seed, size) and holds two views of the same geometry:

- the watertight *solids* that define inside and outside (the ground's slab or the room's shell,
  and every object), and their union ``solid``, so signed distances can be computed for training
  and so scanners have one closed surface to hit;
- the open *truth surface* for metrics: the part of the union's boundary a scanner can see (the
  ground's top, a room's interior faces, the objects' surfaces), without the slab's bottom and
  sides or the outside of a room's shell. Where an object stands in the ground the union has
  already removed the buried parts.

Objects stand on the ground: each is built with its footing reaching ``EMBED_DEPTH`` below the
lowest ground point under its footprint, and placed at the highest, so nothing floats on uneven
ground. Solids come from manifold3d's exact booleans (as ``training.shapes``).

Seeds are split between training and the benchmark (``BENCHMARK_SEED_START``): ``build_scene``
refuses a seed of the other split, so a training run cannot draw the benchmark's scenes.
"""
from __future__ import annotations

import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import manifold3d as m3
import numpy as np
import trimesh

BENCHMARK_SEED_START: int = 1_000_000
"""Seeds from here up are the benchmark's and validation's; training draws seeds below it."""
TRAINING: str = "training"
BENCHMARK: str = "benchmark"
SPLITS: tuple[str, ...] = (TRAINING, BENCHMARK)

GROUND_SPACING: float = 0.25
"""Grid step of the ground heightfield (m)."""
SLAB_THICKNESS: float = 0.5
"""Depth of the ground slab below the lowest ground point (m)."""
EMBED_DEPTH: float = 0.05
"""How far every object reaches below the lowest ground point under its footprint (m)."""
PLACEMENT_MARGIN: float = 1.0
"""Objects keep this far from the edge of an outdoor scene's ground (m)."""
OUTDOOR_CLEARANCE: float = 0.6
"""Least gap between two objects' footprints outdoors (m): room for a scanner between them."""
INDOOR_CLEARANCE: float = 0.25
"""Least gap between two pieces of furniture, and between furniture and a wall (m)."""
PLACEMENT_TRIES: int = 400
"""Random spots tried for one object before giving up on it."""
LAYOUT_ATTEMPTS: int = 20
"""Fresh layouts tried when a required object finds no spot."""
CIRCLE_SEGMENTS: int = 32
BOUNDARY_TOLERANCE: float = 1e-4
"""A face with all three vertices within this of an outer plane of the slab or shell is hidden."""
MIN_YARD_OBJECTS: int = 6


@dataclass(frozen=True, eq=False)
class Heightfield:
    """Ground height over a regular grid, piecewise linear over the same triangles as the mesh
    (each cell split along its (i, j)–(i+1, j+1) diagonal): ``height`` is exactly the mesh's."""

    origin: tuple[float, float]
    spacing: float
    heights: np.ndarray   # [nx, ny] float64

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Ground height [N] under points [N, 2] (clamped to the grid)."""
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        nx, ny = self.heights.shape
        u = np.clip((xy[:, 0] - self.origin[0]) / self.spacing, 0.0, nx - 1 - 1e-9)
        v = np.clip((xy[:, 1] - self.origin[1]) / self.spacing, 0.0, ny - 1 - 1e-9)
        i, j = np.floor(u).astype(int), np.floor(v).astype(int)
        fu, fv = u - i, v - j
        h = self.heights
        h00, h10, h01, h11 = h[i, j], h[i + 1, j], h[i, j + 1], h[i + 1, j + 1]
        lower = h00 + fu * (h10 - h00) + fv * (h11 - h10)
        upper = h00 + fv * (h01 - h00) + fu * (h11 - h01)
        return np.where(fu >= fv, lower, upper)

    def grid_xy(self) -> np.ndarray:
        nx, ny = self.heights.shape
        x = self.origin[0] + self.spacing * np.arange(nx)
        y = self.origin[1] + self.spacing * np.arange(ny)
        return np.stack(np.meshgrid(x, y, indexing="ij"), axis=-1)


@dataclass(frozen=True, eq=False)
class Scene:
    """One procedural scene (metres, z up)."""

    kind: str
    seed: int
    size: float
    solids: dict[str, trimesh.Trimesh]
    """Each watertight: "ground" (slab) or "shell" (room), then one per object ("stairs_0", ...)."""
    solid: trimesh.Trimesh
    """The union of ``solids``, watertight: inside/outside, and what scanners hit."""
    truth: trimesh.Trimesh
    """The open truth surface: ``solid``'s boundary less the faces no scanner inside can see."""
    ground: Heightfield
    """The floor stations stand on (a room's is flat at 0)."""
    walkable: tuple[float, float, float, float]
    """xmin, ymin, xmax, ymax of where a scanner may stand."""
    indoor: bool
    """A ceiling closes the scene (drones see nothing of it)."""


@dataclass(frozen=True)
class ObjectSpec:
    """An object before placement: footprint half extents in its own frame (centred at the
    origin, base at z = 0) and a builder taking the depth its footing must reach below z = 0."""

    family: str
    half: tuple[float, float]
    build: Callable[[float], m3.Manifold]
    required: bool = True
    against_wall: bool = False


@dataclass(frozen=True)
class _Footprint:
    centre: np.ndarray   # [2]
    half: np.ndarray     # [2]
    yaw: float           # radians

    def axes(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, s], [-s, c]])

    def corners(self, pad: float = 0.0) -> np.ndarray:
        signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)
        return self.centre + (signs * (self.half + pad)) @ self.axes()

    def overlaps(self, other: "_Footprint", gap: float) -> bool:
        """Separating-axis test of the two rectangles, each grown by ``gap`` / 2."""
        mine, theirs = self.corners(gap / 2), other.corners(gap / 2)
        for axis in np.concatenate([self.axes(), other.axes()]):
            a, b = mine @ axis, theirs @ axis
            if a.max() < b.min() or b.max() < a.min():
                return False
        return True

    def samples(self) -> np.ndarray:
        """Points [N, 2] covering the rectangle at least every ``GROUND_SPACING``."""
        counts = np.maximum(2, np.ceil(2 * self.half / GROUND_SPACING).astype(int) + 1)
        u = np.linspace(-self.half[0], self.half[0], counts[0])
        v = np.linspace(-self.half[1], self.half[1], counts[1])
        local = np.stack(np.meshgrid(u, v, indexing="ij"), axis=-1).reshape(-1, 2)
        return self.centre + local @ self.axes()


# --- seeds -------------------------------------------------------------------------------------

def seed_split(seed: int) -> str:
    """``TRAINING`` for seeds 0 ≤ seed < BENCHMARK_SEED_START, ``BENCHMARK`` above."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"a scene seed is a non-negative integer, got {seed!r}")
    return BENCHMARK if seed >= BENCHMARK_SEED_START else TRAINING


def check_seed(seed: int, split: str) -> int:
    """``seed`` if it belongs to ``split``; ValueError otherwise (keeps the splits apart)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if seed_split(seed) != split:
        raise ValueError(f"seed {seed} belongs to the {seed_split(seed)} split, not {split}: "
                         f"training seeds are below {BENCHMARK_SEED_START}, benchmark and "
                         "validation seeds from it up")
    return int(seed)


def benchmark_seed(index: int) -> int:
    """The ``index``-th benchmark seed."""
    return BENCHMARK_SEED_START + int(index)


# --- solids ------------------------------------------------------------------------------------

def _box(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> m3.Manifold:
    lo_, hi_ = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    return m3.Manifold.cube(tuple(float(v) for v in hi_ - lo_)).translate(
        tuple(float(v) for v in lo_))


def _rod(x: float, y: float, z0: float, z1: float, radius: float) -> m3.Manifold:
    """A vertical cylinder from z0 to z1 centred on (x, y)."""
    return m3.Manifold.cylinder(z1 - z0, radius, radius, CIRCLE_SEGMENTS).translate((x, y, z0))


def _union(parts: list[m3.Manifold]) -> m3.Manifold:
    return m3.Manifold.batch_boolean(parts, m3.OpType.Add)


def _to_trimesh(solid: m3.Manifold) -> trimesh.Trimesh:
    mesh = solid.to_mesh64()
    if len(mesh.tri_verts) == 0:
        raise ValueError("the solid is empty")
    return trimesh.Trimesh(np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3],
                           np.asarray(mesh.tri_verts, dtype=np.int64), process=True)


def _to_manifold(mesh: trimesh.Trimesh) -> m3.Manifold:
    solid = m3.Manifold(m3.Mesh64(vert_properties=np.ascontiguousarray(mesh.vertices,
                                                                       dtype=np.float64),
                                  tri_verts=np.ascontiguousarray(mesh.faces, dtype=np.uint32)))
    if solid.status() != m3.Error.NoError:
        raise ValueError(f"not a closed oriented manifold: {solid.status()}")
    return solid


def ground_slab(ground: Heightfield, bottom: float) -> trimesh.Trimesh:
    """The watertight solid under a heightfield: its top, four sides and a flat bottom."""
    nx, ny = ground.heights.shape
    xy = ground.grid_xy().reshape(-1, 2)
    top = np.column_stack([xy, ground.heights.reshape(-1)])
    index = np.arange(nx * ny).reshape(nx, ny)
    a, b = index[:-1, :-1].ravel(), index[1:, :-1].ravel()
    c, d = index[1:, 1:].ravel(), index[:-1, 1:].ravel()
    faces = [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]
    ring = np.concatenate([index[:, 0], index[-1, 1:], index[-2::-1, -1], index[0, -2:0:-1]])
    below = len(top) + np.arange(len(ring))
    centre = len(top) + len(ring)
    vertices = np.concatenate([top, np.column_stack([top[ring, :2], np.full(len(ring), bottom)]),
                               [[*xy.mean(axis=0), bottom]]])
    nxt = np.roll(np.arange(len(ring)), -1)
    faces += [np.stack([ring, below, below[nxt]], 1), np.stack([ring, below[nxt], ring[nxt]], 1),
              np.stack([np.full(len(ring), centre), below[nxt], below], 1)]
    slab = trimesh.Trimesh(vertices, np.concatenate(faces), process=False)
    if not (slab.is_watertight and slab.is_winding_consistent and slab.volume > 0):
        raise RuntimeError("the ground slab is not a closed outward-facing solid")
    return slab


def random_ground(rng: np.random.Generator, size: float, relief: float) -> Heightfield:
    """Uneven ground over [-size/2, size/2]²: a gentle slope, a few long swells and short
    bumps, about ``relief`` metres from lowest to highest."""
    cells = max(2, int(math.ceil(size / GROUND_SPACING)))
    spacing = size / cells
    origin = (-size / 2, -size / 2)
    probe = Heightfield(origin, spacing, np.zeros((cells + 1, cells + 1)))
    xy = probe.grid_xy()
    slope = rng.normal(0.0, 1.0, 2)
    heights = xy @ (slope / np.linalg.norm(slope)) * float(rng.uniform(0.0, 0.012))
    for wavelength, weight in ((rng.uniform(8.0, 25.0), 1.0), (rng.uniform(3.0, 8.0), 0.35),
                               (rng.uniform(1.0, 2.5), 0.06)):
        for _ in range(3):
            direction = rng.normal(0.0, 1.0, 2)
            k = 2 * math.pi / wavelength * direction / np.linalg.norm(direction)
            heights = heights + weight * np.sin(xy @ k + rng.uniform(0, 2 * math.pi))
    span = float(heights.max() - heights.min())
    swell = heights - heights.mean()
    return Heightfield(origin, spacing, swell * (relief / span if span > 0 else 0.0))


# --- object families ---------------------------------------------------------------------------

def crate(rng: np.random.Generator) -> ObjectSpec:
    """A box standing on the ground (a crate, a planter, a bin)."""
    w, d = rng.uniform(0.4, 2.0, 2)
    h = float(rng.uniform(0.4, 1.6))
    return ObjectSpec("box", (w / 2, d / 2),
                      lambda embed: _box((-w / 2, -d / 2, -embed), (w / 2, d / 2, h)))


def table(rng: np.random.Generator, bench: bool = False) -> ObjectSpec:
    """A table (or a bench): a thin top on four thin square legs."""
    if bench:
        length, width = rng.uniform(1.4, 2.2), rng.uniform(0.35, 0.45)
        height, top, leg = rng.uniform(0.42, 0.48), rng.uniform(0.04, 0.06), rng.uniform(0.05, 0.07)
    else:
        length, width = rng.uniform(1.2, 2.0), rng.uniform(0.7, 1.0)
        height, top, leg = rng.uniform(0.72, 0.78), rng.uniform(0.03, 0.05), rng.uniform(0.04, 0.06)
    inset = float(rng.uniform(0.03, 0.12))
    hx, hy = length / 2, width / 2

    def build(embed: float) -> m3.Manifold:
        parts = [_box((-hx, -hy, height - top), (hx, hy, height))]
        for sx in (-1, 1):
            for sy in (-1, 1):
                x, y = sx * (hx - inset - leg / 2), sy * (hy - min(inset, hy / 3) - leg / 2)
                parts.append(_box((x - leg / 2, y - leg / 2, -embed),
                                  (x + leg / 2, y + leg / 2, height - top / 2)))
        return _union(parts)
    return ObjectSpec("bench" if bench else "table", (hx, hy), build)


def chair(rng: np.random.Generator) -> ObjectSpec:
    """A chair: a seat on four thin legs, the back legs running up to a backrest."""
    seat, height = float(rng.uniform(0.4, 0.46)), float(rng.uniform(0.42, 0.48))
    thick, leg = float(rng.uniform(0.025, 0.04)), float(rng.uniform(0.03, 0.04))
    back = float(rng.uniform(0.35, 0.45))
    h = seat / 2

    def build(embed: float) -> m3.Manifold:
        parts = [_box((-h, -h, height - thick), (h, h, height))]
        for sx in (-1, 1):
            for sy in (-1, 1):
                top = height + back if sy > 0 else height - thick / 2
                x, y = sx * (h - leg / 2), sy * (h - leg / 2)
                parts.append(_box((x - leg / 2, y - leg / 2, -embed), (x + leg / 2, y + leg / 2,
                                                                         top)))
        parts.append(_box((-h, h - leg, height + back - 0.12), (h, h, height + back)))
        return _union(parts)
    return ObjectSpec("chair", (h, h), build)


def shelf(rng: np.random.Generator) -> ObjectSpec:
    """An open shelf (sides, top, bottom, back, boards; open towards -y) or a closed cabinet;
    its back (+y) goes against a wall."""
    width, depth, height = rng.uniform(0.8, 1.6), rng.uniform(0.3, 0.45), rng.uniform(1.4, 2.2)
    board = float(rng.uniform(0.02, 0.03))
    boards = int(rng.integers(2, 5))
    closed = bool(rng.random() < 0.4)
    hx, hy = width / 2, depth / 2

    def build(embed: float) -> m3.Manifold:
        if closed:
            return _union([_box((-hx + 0.03, -hy + 0.03, -embed), (hx - 0.03, hy, 0.1)),
                           _box((-hx, -hy, 0.1), (hx, hy, height))])
        parts = [_box((-hx, -hy, -embed), (-hx + board, hy, height)),
                 _box((hx - board, -hy, -embed), (hx, hy, height)),
                 _box((-hx, hy - board, 0.0), (hx, hy, height)),
                 _box((-hx, -hy, height - board), (hx, hy, height)),
                 _box((-hx, -hy, 0.0), (hx, hy, 0.08))]
        for level in np.linspace(0.08, height - board, boards + 2)[1:-1]:
            parts.append(_box((-hx, -hy, level - board / 2), (hx, hy, level + board / 2)))
        return _union(parts)
    return ObjectSpec("cabinet" if closed else "shelf", (hx, hy), build, against_wall=True)


def pole(rng: np.random.Generator) -> ObjectSpec:
    """A thin pole (a lamp post, a sign post): round or square, 2.5–6 m tall."""
    radius, height = float(rng.uniform(0.04, 0.1)), float(rng.uniform(2.5, 6.0))
    if rng.random() < 0.7:
        return ObjectSpec("pole", (radius, radius),
                          lambda embed: _rod(0, 0, -embed, height, radius))
    return ObjectSpec("pole", (radius, radius),
                      lambda embed: _box((-radius, -radius, -embed), (radius, radius, height)))


def fence(rng: np.random.Generator, max_length: float) -> ObjectSpec:
    """A rail or fence along local x: posts every ≤ 2.2 m and one to three round rails."""
    length = float(rng.uniform(min(3.0, max_length), max(3.0, min(10.0, max_length))))
    height = float(rng.uniform(0.9, 1.2))
    post = float(rng.uniform(0.03, 0.045))
    rail = float(rng.uniform(0.02, 0.03))
    rails = int(rng.integers(1, 4))
    posts = int(math.ceil(length / 2.2)) + 1
    square = bool(rng.random() < 0.5)
    hx = length / 2

    def build(embed: float) -> m3.Manifold:
        parts = []
        for x in np.linspace(-hx, hx, posts):
            parts.append(_box((x - post, -post, -embed), (x + post, post, height)) if square
                         else _rod(float(x), 0.0, -embed, height, post))
        for z in np.linspace(height - rail - 0.02, 0.3, rails) if rails > 1 else [height - rail]:
            bar = m3.Manifold.cylinder(length, rail, rail, CIRCLE_SEGMENTS, center=True)
            parts.append(bar.rotate((0.0, 90.0, 0.0)).translate((0.0, 0.0, float(z))))
        return _union(parts)
    return ObjectSpec("fence", (hx + post, post), build)


def kerb(rng: np.random.Generator, length: float) -> ObjectSpec:
    """A raised pavement along local x with its kerb stone on the -y side (the road's)."""
    pavement, stone = float(rng.uniform(1.2, 2.5)), float(rng.uniform(0.12, 0.25))
    height, lip = float(rng.uniform(0.1, 0.18)), float(rng.uniform(0.0, 0.02))
    hx, hy = length / 2, (pavement + stone) / 2

    def build(embed: float) -> m3.Manifold:
        return _union([_box((-hx, -hy + stone, -embed), (hx, hy, height)),
                       _box((-hx, -hy, -embed), (hx, -hy + stone, height + lip))])
    return ObjectSpec("kerb", (hx, hy), build)


def stairs(rng: np.random.Generator) -> ObjectSpec:
    """A flight of 3–8 steps up along local +x to a landing, optionally with side walls."""
    steps = int(rng.integers(3, 9))
    rise, tread = float(rng.uniform(0.15, 0.19)), float(rng.uniform(0.26, 0.32))
    width, landing = float(rng.uniform(1.0, 2.5)), float(rng.uniform(0.8, 1.5))
    cheeks = bool(rng.random() < 0.4)
    total = (steps - 1) * tread + landing
    hx, hy = total / 2, width / 2 + (0.15 if cheeks else 0.0)

    def build(embed: float) -> m3.Manifold:
        parts = [_box((-hx + i * tread, -width / 2, -embed), (hx, width / 2, (i + 1) * rise))
                 for i in range(steps)]
        if cheeks:
            for side in (-1, 1):
                y0 = side * width / 2
                parts.append(_box((-hx, min(y0, y0 + 0.15 * side), -embed),
                                  (hx, max(y0, y0 + 0.15 * side), steps * rise + 0.9)))
        return _union(parts)
    return ObjectSpec("stairs", (hx, hy), build)


def facade(rng: np.random.Generator, max_length: float) -> ObjectSpec:
    """A free-standing façade wall along local x with window openings (and maybe a door)
    through it, and a sill under each window."""
    length = float(rng.uniform(min(4.0, max_length), max(4.0, min(12.0, max_length))))
    height, thick = float(rng.uniform(3.0, 6.0)), float(rng.uniform(0.25, 0.4))
    floors = 1 if height < 4.5 else 2
    per_floor = max(1, int(length / rng.uniform(2.2, 3.2)))
    pitch = length / per_floor
    win_w = float(min(rng.uniform(0.8, 1.4), pitch - 0.5))
    win_h = float(rng.uniform(1.0, 1.4))
    storey = height / floors
    door = int(rng.integers(0, per_floor)) if rng.random() < 0.5 else -1
    hx, hy = length / 2, thick / 2

    def build(embed: float) -> m3.Manifold:
        wall = _box((-hx, -hy, -embed), (hx, hy, height))
        cuts, sills = [], []
        for floor in range(floors):
            sill = floor * storey + min(0.9, storey - win_h - 0.3)
            for k in range(per_floor):
                x = -hx + (k + 0.5) * pitch
                if floor == 0 and k == door:
                    cuts.append(_box((x - 0.5, -hy - 0.1, 0.0), (x + 0.5, hy + 0.1, 2.1)))
                    continue
                cuts.append(_box((x - win_w / 2, -hy - 0.1, sill),
                                 (x + win_w / 2, hy + 0.1, sill + win_h)))
                sills.append(_box((x - win_w / 2 - 0.05, -hy - 0.05, sill - 0.05),
                                  (x + win_w / 2 + 0.05, -hy + 0.01, sill)))
        return _union([m3.Manifold.batch_boolean([wall, *cuts], m3.OpType.Subtract), *sills])
    return ObjectSpec("facade", (hx, hy + 0.05), build)


# --- placement and assembly --------------------------------------------------------------------

def _layout(specs: list[ObjectSpec], propose: Callable[[ObjectSpec], _Footprint],
            inside: Callable[[ObjectSpec, _Footprint], bool], gap: float, rng: np.random.Generator,
            where: str) -> list[tuple[ObjectSpec, _Footprint]]:
    """A footprint for each spec, from ``propose``, ``inside`` the scene and at least ``gap``
    from the others; required specs first, larger first. An optional spec that finds no spot is
    left out; when a required one finds none the whole layout starts again (RuntimeError after
    ``LAYOUT_ATTEMPTS``)."""
    order = sorted(specs, key=lambda s: (not s.required, -s.half[0] * s.half[1]))
    for _ in range(LAYOUT_ATTEMPTS):
        placed: list[tuple[ObjectSpec, _Footprint]] = []
        for spec in order:
            for _ in range(PLACEMENT_TRIES):
                footprint = propose(spec)
                if inside(spec, footprint) and not any(footprint.overlaps(other, gap)
                                                 for _, other in placed):
                    placed.append((spec, footprint))
                    break
            else:
                if spec.required:
                    break
        else:
            return placed
    raise RuntimeError(f"no room for the {spec.family} in {where}")


def _place(specs: list[ObjectSpec], ground: Heightfield, region: tuple[float, float, float, float],
           gap: float, rng: np.random.Generator) -> list[tuple[str, m3.Manifold]]:
    """Each spec at a random free spot and heading inside ``region`` (at least ``gap`` from the
    others), raised to the highest ground under it, its footing below the lowest."""
    xmin, ymin, xmax, ymax = region

    def propose(spec: ObjectSpec) -> _Footprint:
        return _Footprint(rng.uniform([xmin, ymin], [xmax, ymax]),
                          np.asarray(spec.half, dtype=np.float64),
                          float(rng.uniform(0, 2 * math.pi)))

    def inside(spec: ObjectSpec, footprint: _Footprint) -> bool:
        corners = footprint.corners()
        return bool((corners.min(axis=0) >= [xmin, ymin]).all()
                    and (corners.max(axis=0) <= [xmax, ymax]).all())

    solids = []
    for spec, footprint in _layout(specs, propose, inside, gap, rng,
                                   f"a scene of {xmax - xmin:.1f} x {ymax - ymin:.1f} m"):
        heights = ground.height(footprint.samples())
        base = float(heights.max())
        solid = spec.build(base - float(heights.min()) + EMBED_DEPTH)
        solids.append((spec.family, solid.rotate((0.0, 0.0, math.degrees(footprint.yaw)))
                       .translate((float(footprint.centre[0]), float(footprint.centre[1]), base))))
    return solids


def _place_indoors(specs: list[ObjectSpec], interior: tuple[float, float], rng: np.random.Generator
                   ) -> list[tuple[str, m3.Manifold]]:
    """Furniture on a flat floor at z = 0 inside [0, lx] × [0, ly]: pieces that go against a
    wall stand with their back 1 cm into it; the others a clearance from walls and each other."""
    lx, ly = interior

    def propose(spec: ObjectSpec) -> _Footprint:
        half = np.asarray(spec.half, dtype=np.float64)
        if not spec.against_wall:
            return _Footprint(rng.uniform([0, 0], [lx, ly]), half,
                              float(rng.integers(0, 4) * math.pi / 2 + rng.normal(0, 0.15)))
        wall = int(rng.integers(0, 4))
        yaw = (0.0, math.pi / 2, math.pi, 1.5 * math.pi)[wall]  # turns local +y to that wall
        along = float(rng.uniform(0, lx if wall % 2 == 0 else ly))
        depth = half[1] - 0.01
        centre = [(along, ly - depth), (depth, along), (along, depth), (lx - depth, along)][wall]
        return _Footprint(np.array(centre), half, yaw)

    def inside(spec: ObjectSpec, footprint: _Footprint) -> bool:
        corners = footprint.corners()
        # a piece against a wall reaches 1 cm into it; the others keep the clearance
        wall_gap = -0.011 if spec.against_wall else INDOOR_CLEARANCE
        return bool((corners.min(axis=0) >= wall_gap).all()
                    and (corners.max(axis=0) <= np.array([lx, ly]) - wall_gap).all())

    return [(spec.family, spec.build(EMBED_DEPTH).rotate((0.0, 0.0, math.degrees(footprint.yaw)))
             .translate((float(footprint.centre[0]), float(footprint.centre[1]), 0.0)))
            for spec, footprint in _layout(specs, propose, inside, INDOOR_CLEARANCE, rng,
                                           f"a room of {lx:.1f} x {ly:.1f} m")]


def _visible(union: trimesh.Trimesh, planes: list[tuple[int, float]]) -> trimesh.Trimesh:
    """``union`` less the faces lying on any of the outer planes (axis, value)."""
    corners = union.vertices[union.faces]   # [F, 3, 3]
    hidden = np.zeros(len(union.faces), dtype=bool)
    for axis, value in planes:
        hidden |= (np.abs(corners[:, :, axis] - value) < BOUNDARY_TOLERANCE).all(axis=1)
    truth = trimesh.Trimesh(union.vertices, union.faces[~hidden], process=False)
    truth.remove_unreferenced_vertices()
    return truth


def _named(pieces: list[tuple[str, m3.Manifold]]) -> dict[str, m3.Manifold]:
    counts: dict[str, int] = {}
    named = {}
    for family, solid in pieces:
        named[f"{family}_{counts.get(family, 0)}"] = solid
        counts[family] = counts.get(family, 0) + 1
    return named


def _assemble(kind: str, seed: int, size: float, base_name: str, base: m3.Manifold,
              objects: list[tuple[str, m3.Manifold]], planes: list[tuple[int, float]],
              ground: Heightfield, walkable: tuple[float, float, float, float],
              indoor: bool) -> Scene:
    named = {base_name: base, **_named(objects)}
    union = _to_trimesh(_union(list(named.values())))
    return Scene(kind=kind, seed=seed, size=size,
                 solids={name: _to_trimesh(solid) for name, solid in named.items()},
                 solid=union, truth=_visible(union, planes), ground=ground, walkable=walkable,
                 indoor=indoor)


def outdoor_scene(kind: str, seed: int, size: float, specs: list[ObjectSpec],
                  rng: np.random.Generator, relief: float) -> Scene:
    """Uneven ground of side ``size`` with ``specs`` placed on it."""
    ground = random_ground(rng, size, relief)
    bottom = float(ground.heights.min()) - SLAB_THICKNESS
    half = size / 2 - PLACEMENT_MARGIN
    objects = _place(specs, ground, (-half, -half, half, half), OUTDOOR_CLEARANCE, rng)
    edge = size / 2
    planes = [(0, -edge), (0, edge), (1, -edge), (1, edge), (2, bottom)]
    return _assemble(kind, seed, size, "ground", _to_manifold(ground_slab(ground, bottom)),
                     objects, planes, ground, (-half, -half, half, half), indoor=False)


def _optional(specs: list[ObjectSpec]) -> list[ObjectSpec]:
    """The same objects, left out when there is no room for them."""
    return [replace(spec, required=False) for spec in specs]


# --- kinds -------------------------------------------------------------------------------------

def _yard(rng: np.random.Generator, seed: int, size: float) -> Scene:
    longest = 0.4 * size
    specs = [facade(rng, longest), kerb(rng, float(rng.uniform(0.35, 0.6)) * size), stairs(rng),
             fence(rng, longest), table(rng, bench=bool(rng.random() < 0.5)), pole(rng), crate(rng)]
    specs += _optional([table(rng, bench=True)]
                       + [pole(rng) for _ in range(int(rng.integers(1, 4)))]
                       + [crate(rng) for _ in range(int(rng.integers(1, 4)))])
    return outdoor_scene("yard", seed, size, specs, rng, relief=float(rng.uniform(0.2, 0.5)))


def _facade_kind(rng: np.random.Generator, seed: int, size: float) -> Scene:
    specs = [facade(rng, 0.7 * size)]
    if rng.random() < 0.5:
        specs += _optional([facade(rng, 0.5 * size)])
    return outdoor_scene("facade", seed, size, specs, rng, relief=float(rng.uniform(0.05, 0.3)))


def _stairs_kind(rng: np.random.Generator, seed: int, size: float) -> Scene:
    specs = [stairs(rng)] + _optional([stairs(rng) for _ in range(int(rng.integers(0, 2)))])
    return outdoor_scene("stairs", seed, size, specs, rng, relief=float(rng.uniform(0.05, 0.3)))


def _kerb_kind(rng: np.random.Generator, seed: int, size: float) -> Scene:
    length = 0.7 * (size - 2 * PLACEMENT_MARGIN)
    specs = [kerb(rng, length)]
    if rng.random() < 0.5:
        specs += _optional([kerb(rng, length)])
    return outdoor_scene("kerb", seed, size, specs, rng, relief=float(rng.uniform(0.02, 0.2)))


def _poles_and_rails_kind(rng: np.random.Generator, seed: int, size: float) -> Scene:
    specs = [fence(rng, 0.7 * size), pole(rng), pole(rng)]
    specs += _optional([pole(rng) for _ in range(int(rng.integers(0, 5)))]
                       + [fence(rng, 0.5 * size) for _ in range(int(rng.integers(0, 2)))])
    return outdoor_scene("poles_and_rails", seed, size, specs, rng,
                         relief=float(rng.uniform(0.05, 0.3)))


def _room(rng: np.random.Generator, seed: int, size: float) -> Scene:
    """A closed room: floor, walls and ceiling one solid shell around the interior
    [0, lx] × [0, ly] × [0, height]; a table, chairs and a shelf or cabinet inside."""
    lx, ly = size, size * float(rng.uniform(0.84, 0.95))
    height = float(rng.uniform(2.5, 3.0))
    wall, floor, ceiling = (float(t) for t in rng.uniform(0.15, 0.3, 3))
    outer_lo, outer_hi = (-wall, -wall, -floor), (lx + wall, ly + wall, height + ceiling)
    shell = _box(outer_lo, outer_hi) - _box((0.0, 0.0, 0.0), (lx, ly, height))
    specs = [shelf(rng), table(rng)] + [chair(rng) for _ in range(2)]
    specs += _optional([chair(rng) for _ in range(int(rng.integers(0, 3)))]
                       + ([shelf(rng)] if rng.random() < 0.6 else []))
    objects = _place_indoors(specs, (lx, ly), rng)
    planes = [(axis, value) for axis in range(3) for value in (outer_lo[axis], outer_hi[axis])]
    floor_field = Heightfield((0.0, 0.0), max(lx, ly), np.zeros((2, 2)))
    margin = 0.5
    return _assemble("room", seed, size, "shell", shell, objects, planes, floor_field,
                     (margin, margin, lx - margin, ly - margin), indoor=True)


@dataclass(frozen=True)
class SceneKind:
    """A kind's generator, its default and least size (m: a yard's side, a room's longer
    interior side, a family patch's side)."""

    generate: Callable[[np.random.Generator, int, float], Scene] = field(repr=False)
    default_size: float
    min_size: float


KINDS: dict[str, SceneKind] = {
    "yard": SceneKind(_yard, 30.0, 12.0),
    "room": SceneKind(_room, 7.0, 4.0),
    "facade": SceneKind(_facade_kind, 12.0, 6.0),
    "stairs": SceneKind(_stairs_kind, 8.0, 6.0),
    "kerb": SceneKind(_kerb_kind, 8.0, 6.0),
    "poles_and_rails": SceneKind(_poles_and_rails_kind, 10.0, 6.0),
}


def build_scene(kind: str, seed: int, size: float | None = None, split: str = TRAINING) -> Scene:
    """The scene of ``kind`` for ``seed`` (the same seed gives the same scene), ``size`` metres
    across (None: the kind's default). ``split`` says whose seed it is: ValueError for a seed of
    the other split, an unknown kind or a size under the kind's least."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {sorted(KINDS)}, got {kind!r}")
    check_seed(seed, split)
    spec = KINDS[kind]
    size = spec.default_size if size is None else float(size)
    if not size >= spec.min_size:
        raise ValueError(f"a {kind} is at least {spec.min_size} m across, got {size}")
    rng = np.random.default_rng([int(seed), zlib.crc32(kind.encode())])
    scene = spec.generate(rng, int(seed), size)
    if kind == "yard" and len(scene.solids) - 1 < MIN_YARD_OBJECTS:
        raise RuntimeError(f"the yard has only {len(scene.solids) - 1} objects")
    return scene
