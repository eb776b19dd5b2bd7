"""Clean-up of a marching-cubes mesh: drop tiny disconnected pieces, Taubin smoothing.

Both act on the mesh alone (no decoder queries), after marching cubes, in the model frame.
- *Tiny components*: sign errors of the decoder away from the surface leave small closed
  bubbles; a component whose area is below ``min_component_share`` of the largest one's is
  dropped (never the largest).
- *Taubin smoothing* (λ|μ, trimesh's ``filter_taubin``): removes the voxel-scale roughness of a
  noisy SDF without shrinking the shape as plain Laplacian smoothing does.
Defaults are chosen by measurement (``bench.quality --postprocess``; bench/NOTES.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
import trimesh.smoothing
from scipy import sparse
from scipy.sparse import csgraph


@dataclass(frozen=True)
class PostProcess:
    """What to do after marching cubes; ``PostProcess.none()`` keeps the raw mesh."""

    min_component_share: float = 0.01   # area share of the largest component; 0: keep all
    taubin_iterations: int = 10         # 0: no smoothing
    taubin_lambda: float = 0.5
    taubin_mu: float = -0.53

    @classmethod
    def none(cls) -> "PostProcess":
        return cls(min_component_share=0.0, taubin_iterations=0)

    def apply(self, vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cleaned float64 vertices [V, 3] and int64 faces [F, 3]; face winding is kept."""
        vertices = np.asarray(vertices, np.float64)
        faces = np.asarray(faces, np.int64)
        if len(faces) == 0:
            return vertices, faces
        if self.min_component_share > 0:
            vertices, faces = drop_small_components(vertices, faces, self.min_component_share)
        if self.taubin_iterations > 0:
            mesh = trimesh.Trimesh(vertices, faces, process=False)
            trimesh.smoothing.filter_taubin(
                mesh, lamb=self.taubin_lambda, nu=-self.taubin_mu,
                iterations=self.taubin_iterations,
                laplacian_operator=umbrella_operator(vertex_adjacency(faces, len(vertices))))
            vertices = np.asarray(mesh.vertices, np.float64)
        return vertices, faces


def vertex_adjacency(faces: np.ndarray, num_vertices: int) -> sparse.csr_matrix:
    """Symmetric 0/1 adjacency [V, V] of the vertices that share a face edge.

    Built straight from the face array (int32 pairs), because trimesh's cached edge and
    face-adjacency arrays cost ~400 MB on the 1M-face meshes of resolution 512 (bench/NOTES.md).
    """
    tails, heads = half_edges(faces)                       # and each reversed
    adjacency = sparse.csr_matrix(
        (np.ones(2 * len(tails), np.float32),
         (np.concatenate([tails, heads]), np.concatenate([heads, tails]))),
        shape=(num_vertices, num_vertices))
    adjacency.data[:] = 1.0                                # interior edges were counted twice
    return adjacency


def half_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """int32 tails and heads [3F] of the faces' directed edges 0→1, 1→2, 2→0."""
    faces = faces.astype(np.int32)
    return faces.reshape(-1), np.roll(faces, -1, axis=1).reshape(-1)


def umbrella_operator(adjacency: sparse.csr_matrix) -> sparse.csr_matrix:
    """The equal-weight Laplacian smoothing operator (each row the mean of the vertex's
    neighbours), as ``trimesh.smoothing.laplacian_calculation(equal_weight=True)`` defines it."""
    degree = np.asarray(adjacency.sum(axis=1)).reshape(-1)
    return (sparse.diags(1.0 / np.maximum(degree, 1.0)) @ adjacency.astype(np.float64)).tocsr()


def drop_small_components(vertices: np.ndarray, faces: np.ndarray, min_share: float
                          ) -> tuple[np.ndarray, np.ndarray]:
    """The mesh without the connected components whose area is below ``min_share`` of the
    largest component's area; unused vertices are removed, face order and winding are kept.

    Components connect through shared vertices (scipy's ``connected_components`` on the
    directed graph of the faces' half-edges, taken as undirected: half the entries of
    ``vertex_adjacency``): on marching cubes output, whose vertices each sit on one grid edge,
    that is the same as through edges. Areas are summed only when there are several components.
    """
    tails, heads = half_edges(faces)
    graph = sparse.csr_matrix((np.ones(len(tails), np.int8), (tails, heads)),
                              shape=(len(vertices), len(vertices)))
    del tails, heads
    _, labels = csgraph.connected_components(graph, directed=True, connection="weak")
    del graph
    face_label = labels[faces[:, 0]]
    if face_label.min() == face_label.max():
        return vertices, faces
    first = vertices[faces[:, 0]]
    face_area = 0.5 * np.linalg.norm(np.cross(vertices[faces[:, 1]] - first,
                                              vertices[faces[:, 2]] - first), axis=1)
    del first
    area = np.bincount(face_label, weights=face_area)
    keep = area >= min_share * area.max()
    if keep.all():
        return vertices, faces
    faces = faces[keep[face_label]]
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces]
