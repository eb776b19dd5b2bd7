"""Open3D screened Poisson, the baseline of the benchmark data set's README, with exactly its
parameters.

Normals from the 16 nearest neighbours, oriented by Open3D's tangent-plane MST (k = 10), screened
Poisson at octree depth 8, then the 2 % of vertices with the lowest density (the least supported by
points) trimmed. The time covers normal estimation, orientation, Poisson and trimming: everything
after the cloud is in memory, as for SurfR's cold time.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import open3d as o3d

NORMAL_NEIGHBOURS: int = 16
ORIENTATION_NEIGHBOURS: int = 10
OCTREE_DEPTH: int = 8
DENSITY_TRIM_QUANTILE: float = 0.02

PARAMETERS: dict = {"method": "Open3D screened Poisson", "open3d": o3d.__version__,
                    "normal_neighbours": NORMAL_NEIGHBOURS,
                    "orientation": f"tangent-plane MST, k={ORIENTATION_NEIGHBOURS}",
                    "depth": OCTREE_DEPTH, "density_trim_quantile": DENSITY_TRIM_QUANTILE}
"""What the benchmark JSON records about this baseline."""


@dataclass(frozen=True)
class PoissonResult:
    vertices: np.ndarray   # [V, 3] float64, the cloud's frame
    faces: np.ndarray      # [F, 3] int64
    seconds: float


def reconstruct(points: np.ndarray) -> PoissonResult:
    """Screened Poisson surface of an unoriented cloud [P, 3], in the cloud's own frame."""
    start = time.perf_counter()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=NORMAL_NEIGHBOURS))
    cloud.orient_normals_consistent_tangent_plane(ORIENTATION_NEIGHBOURS)
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        cloud, depth=OCTREE_DEPTH)
    densities = np.asarray(densities)
    if len(densities):
        mesh.remove_vertices_by_mask(densities < np.quantile(densities, DENSITY_TRIM_QUANTILE))
    seconds = time.perf_counter() - start
    return PoissonResult(vertices=np.asarray(mesh.vertices, dtype=np.float64),
                         faces=np.asarray(mesh.triangles, dtype=np.int64), seconds=seconds)
