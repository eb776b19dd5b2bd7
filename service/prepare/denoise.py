"""Dense, noisy clouds' points moved onto their local planes before encoding (model frame).

The encoder pools each cell's points by a max, which does not average scanner noise, so a dense
noisy scan meshes hardly better than a sparse one where screened Poisson gains from the
density. Projecting each point onto the plane of its nearest points averages the noise across
the surface; on sparse clouds the same neighbourhood is wider and rounds edges and thin parts,
and a clean cloud has no noise to average and only loses its thin parts. So the share of the
move grows with the cloud's density and its roughness (√(λ₁/λ₂) of the local planes: ≤ 0.35
on clean scans, ≥ 0.53 on σ 0.01 dense ones); the thresholds are ``PrepareOptions`` fields.
Clouds above ``projection_max_points`` are left as they came (the rule was measured on scans
of up to 50k points). Figures: docs/results.md, "Dense-cloud denoising".
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from surfr.core.sampling import hashed_sample
from surfr.options import DEFAULT_PREPARE, PrepareOptions

PROJECTION_CHUNK = 65536
"""Points whose neighbourhoods are gathered at once: bounds the temporaries (≈ 25 MB)."""


def plane_fits(neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares planes of neighbourhoods [C, k, 3]: their centres [C, 3], the variances
    along their principal axes in ascending order [C, 3] (times k) and those axes [C, 3, 3]
    (columns; the first is the plane's normal)."""
    centre = neighbours.mean(axis=1)
    spread = neighbours - centre[:, None, :]
    variances, axes = np.linalg.eigh(spread.transpose(0, 2, 1) @ spread)
    return centre, np.maximum(variances, 0.0), axes


def projected_size(count: int, options: PrepareOptions = DEFAULT_PREPARE) -> bool:
    """Whether the rule looks at a cloud of ``count`` points at all."""
    return (options.project_dense_clouds
            and options.plane_neighbours < count <= options.projection_max_points)


def projection_share(points: np.ndarray, tree: cKDTree,
                     options: PrepareOptions = DEFAULT_PREPARE, workers: int = 1) -> float:
    """The share of each point's offset from its local plane that is removed: 1 for a dense,
    noisy cloud, 0 for a sparse or a clean one (module docstring), from the neighbourhoods of
    ``options.spacing_sample`` points."""
    if not projected_size(len(points), options):
        return 0.0
    sample = points[hashed_sample(points, options.spacing_sample)]
    distances, index = tree.query(sample, options.plane_neighbours, workers=workers)
    spacing = float(np.median(distances[:, -1]))
    density = np.clip((options.no_projection_spacing - spacing)
                      / (options.no_projection_spacing - options.full_projection_spacing),
                      0.0, 1.0)
    if density <= 0.0:
        return 0.0
    _, variances, _ = plane_fits(points[index].astype(np.float64))
    roughness = float(np.median(np.sqrt(variances[:, 0] / np.maximum(variances[:, 1], 1e-30))))
    noise = np.clip((roughness - options.no_projection_noise)
                    / (options.full_projection_noise - options.no_projection_noise), 0.0, 1.0)
    return float(density * noise)


def project_dense_cloud(points: np.ndarray, options: PrepareOptions = DEFAULT_PREPARE,
                        workers: int = 1) -> np.ndarray:
    """Model-frame points [P, 3] → float32 points moved ``projection_share`` of the way onto
    the least-squares plane of their ``options.plane_neighbours`` nearest points (the same
    array when the share is 0). ``workers``: threads of the neighbour search."""
    points = np.asarray(points, dtype=np.float32)
    if not projected_size(len(points), options):
        return points  # no neighbour tree for clouds the rule leaves alone (500k: ~0.5 s)
    tree = cKDTree(points)
    share = projection_share(points, tree, options, workers)
    if share <= 0.0:
        return points
    moved = np.empty_like(points)
    for begin in range(0, len(points), PROJECTION_CHUNK):
        chunk = points[begin:begin + PROJECTION_CHUNK]
        _, index = tree.query(chunk, options.plane_neighbours, workers=workers)
        centre, _, axes = plane_fits(points[index])
        normal = axes[:, :, 0]
        offset = np.einsum("ci,ci->c", chunk - centre, normal)
        moved[begin:begin + len(chunk)] = chunk - (share * offset)[:, None] * normal
    return moved
