"""Dense, noisy clouds' points moved onto their local planes before encoding (model frame).

The encoder pools each cell's points by a max, which does not average scanner noise: a
30-view σ 0.01 scan with 20k–50k points meshes hardly better than a 10-view one of 8k, where
screened Poisson gains from the density. Projecting each point onto the plane fitted to its
``PLANE_NEIGHBOURS`` nearest points averages the noise across the surface; on the validation
shapes' dense scans this lowers CD, while on 8k-point scans the same neighbourhood is 1.5–2.5×
wider and rounds edges and thin parts instead (bench/NOTES.md, session 9). So the share of the
move depends on the cloud's density: the median distance from a point to its 32nd nearest one,
in full up to ``FULL_PROJECTION_SPACING`` and none from ``NO_PROJECTION_SPACING`` on (model
units; 0.025 and 0.03 of the cloud's largest side), linear between; and on its noise, since a
clean cloud has none to average and only loses its thin parts (a clean scan of a cow: its legs
and horns): the median over the neighbourhoods of √(λ₁/λ₂), the spread off the plane against
the spread along it, is ≤ 0.35 on clean scans and ≥ 0.53 on σ 0.01 dense ones; none up to
``NO_PROJECTION_NOISE``, in full from ``FULL_PROJECTION_NOISE``, linear between. Clouds of more
than ``PROJECTION_MAX_POINTS`` are left as they came: the rule was measured on scans of up to
50k points, and its neighbour search costs ~1 s per 50k points on 2 cores (issue 8's big
clouds).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from surfr.features import MODEL_EXTENT
from surfr.meshing import hashed_sample

PROJECT_DENSE_CLOUDS = True
"""The rule's switch (``bench.quality --mesh-options no-projection`` measures it off)."""
PLANE_NEIGHBOURS = 32
"""Points a local plane is fitted to (the point itself included)."""
FULL_PROJECTION_SPACING = 0.025 * MODEL_EXTENT
NO_PROJECTION_SPACING = 0.03 * MODEL_EXTENT
PROJECTION_MAX_POINTS = 100_000
NO_PROJECTION_NOISE = 0.4
FULL_PROJECTION_NOISE = 0.5
SPACING_SAMPLE = 4000
"""Points (``meshing.hashed_sample``: any upload order reads the same) the density is read at."""
PROJECTION_CHUNK = 65536
"""Points whose neighbourhoods are gathered at once: bounds the temporaries (≈ 25 MB)."""


def rule_id() -> str:
    """The rule as a short string, for the names of the encodings it makes (``Engine.graphs_id``,
    hence the cache keys): neighbours, the two spacings, the two roughnesses and the largest
    cloud projected."""
    if not PROJECT_DENSE_CLOUDS:
        return "raw"
    return (f"planes{PLANE_NEIGHBOURS}-{FULL_PROJECTION_SPACING:g}-{NO_PROJECTION_SPACING:g}-"
            f"{NO_PROJECTION_NOISE:g}-{FULL_PROJECTION_NOISE:g}-{PROJECTION_MAX_POINTS}")


def plane_fits(neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares planes of neighbourhoods [C, k, 3]: their centres [C, 3], the variances
    along their principal axes in ascending order [C, 3] (times k) and those axes [C, 3, 3]
    (columns; the first is the plane's normal)."""
    centre = neighbours.mean(axis=1)
    spread = neighbours - centre[:, None, :]
    variances, axes = np.linalg.eigh(spread.transpose(0, 2, 1) @ spread)
    return centre, np.maximum(variances, 0.0), axes


def projected_size(count: int) -> bool:
    """Whether the rule looks at a cloud of ``count`` points at all."""
    return PROJECT_DENSE_CLOUDS and PLANE_NEIGHBOURS < count <= PROJECTION_MAX_POINTS


def projection_share(points: np.ndarray, tree: cKDTree, workers: int = 1) -> float:
    """The share of each point's offset from its local plane that is removed: 1 for a dense,
    noisy cloud, 0 for a sparse or a clean one (module docstring), from the neighbourhoods of
    ``SPACING_SAMPLE`` points."""
    if not projected_size(len(points)):
        return 0.0
    sample = points[hashed_sample(points, SPACING_SAMPLE)]
    distances, index = tree.query(sample, PLANE_NEIGHBOURS, workers=workers)
    spacing = float(np.median(distances[:, -1]))
    density = np.clip((NO_PROJECTION_SPACING - spacing)
                      / (NO_PROJECTION_SPACING - FULL_PROJECTION_SPACING), 0.0, 1.0)
    if density <= 0.0:
        return 0.0
    _, variances, _ = plane_fits(points[index].astype(np.float64))
    roughness = float(np.median(np.sqrt(variances[:, 0] / np.maximum(variances[:, 1], 1e-30))))
    noise = np.clip((roughness - NO_PROJECTION_NOISE)
                    / (FULL_PROJECTION_NOISE - NO_PROJECTION_NOISE), 0.0, 1.0)
    return float(density * noise)


def project_dense_cloud(points: np.ndarray, workers: int = 1) -> np.ndarray:
    """Model-frame points [P, 3] → float32 points moved ``projection_share`` of the way onto
    the least-squares plane of their ``PLANE_NEIGHBOURS`` nearest points (the same array when
    the share is 0). ``workers``: threads of the neighbour search."""
    points = np.asarray(points, dtype=np.float32)
    if not projected_size(len(points)):
        return points  # no neighbour tree for clouds the rule leaves alone (500k: ~0.5 s)
    tree = cKDTree(points)
    share = projection_share(points, tree, workers)
    if share <= 0.0:
        return points
    moved = np.empty_like(points)
    for begin in range(0, len(points), PROJECTION_CHUNK):
        chunk = points[begin:begin + PROJECTION_CHUNK]
        _, index = tree.query(chunk, PLANE_NEIGHBOURS, workers=workers)
        centre, _, axes = plane_fits(points[index])
        normal = axes[:, :, 0]
        offset = np.einsum("ci,ci->c", chunk - centre, normal)
        moved[begin:begin + len(chunk)] = chunk - (share * offset)[:, None] * normal
    return moved
