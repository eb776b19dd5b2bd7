"""Clean-up of a marching-cubes mesh: drop tiny disconnected pieces, Taubin smoothing.

Both act on the mesh alone (no decoder queries), after marching cubes, in the model frame, with
the settings of ``CleanupOptions``.
- *Tiny components*: sign errors of the decoder away from the surface leave small closed
  bubbles; a component whose area is below ``min_component_share`` of the largest one's is
  dropped (never the largest).
- *Taubin smoothing* (λ|μ, trimesh's ``filter_taubin``): removes the voxel-scale roughness of a
  noisy SDF without shrinking the shape as plain Laplacian smoothing does; finer grids get more
  iterations (``CleanupOptions.taubin_steps``).
"""
from __future__ import annotations

import numpy as np
import trimesh
import trimesh.smoothing
from scipy import sparse
from scipy.sparse import csgraph

from surfr.memory import collect_cycles
from surfr.options import CleanupOptions


def clean_up(vertices: np.ndarray, faces: np.ndarray, lattice_resolution: float,
             options: CleanupOptions) -> tuple[np.ndarray, np.ndarray]:
    """Cleaned float64 vertices [V, 3] and int64 faces [F, 3] of a mesh made on a grid of
    ``lattice_resolution`` voxels along the model frame's largest side; face winding is kept."""
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    if len(faces) == 0:
        return vertices, faces
    iterations = options.taubin_steps(lattice_resolution)
    if options.min_component_share <= 0 and iterations <= 0:
        return vertices, faces
    adjacency = vertex_adjacency(faces, len(vertices))
    if options.min_component_share > 0:
        vertices, faces, used = drop_small_components(vertices, faces,
                                                      options.min_component_share, adjacency)
        if used is not None:  # the kept vertices' edges are all among themselves
            adjacency = adjacency[used][:, used]
    if iterations > 0:
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        trimesh.smoothing.filter_taubin(
            mesh, lamb=options.taubin_lambda, nu=-options.taubin_mu, iterations=iterations,
            laplacian_operator=umbrella_operator(adjacency))
        vertices = np.asarray(mesh.vertices, np.float64)
        del mesh
        collect_cycles()
    return vertices, faces


def vertex_adjacency(faces: np.ndarray, num_vertices: int) -> sparse.csr_matrix:
    """Symmetric 0/1 adjacency [V, V] of the vertices that share a face edge.

    Built straight from the face array (int32 pairs), because trimesh's cached edge and
    face-adjacency arrays cost ~400 MB on the 1M-face meshes of resolution 512.
    """
    tails, heads = half_edges(faces)                       # and each reversed
    rows, cols = np.concatenate([tails, heads]), np.concatenate([heads, tails])
    del tails, heads
    # int8 entries: a quarter of float32's bytes on a survey's millions of edges
    adjacency = sparse.csr_matrix((np.ones(len(rows), np.int8), (rows, cols)),
                                  shape=(num_vertices, num_vertices))
    adjacency.data[:] = 1                                  # interior edges were counted twice
    return adjacency


def half_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """int32 tails and heads [3F] of the faces' directed edges 0→1, 1→2, 2→0."""
    faces = faces.astype(np.int32)
    return faces.reshape(-1), np.roll(faces, -1, axis=1).reshape(-1)


def umbrella_operator(adjacency: sparse.csr_matrix) -> sparse.csr_matrix:
    """The equal-weight Laplacian smoothing operator (each row the mean of the vertex's
    neighbours), as ``trimesh.smoothing.laplacian_calculation(equal_weight=True)`` defines it."""
    # float32 degrees (the weights' rounding the pinned meshes were made with)
    degree = np.asarray(adjacency.sum(axis=1, dtype=np.float32)).reshape(-1)
    return (sparse.diags(1.0 / np.maximum(degree, 1.0)) @ adjacency.astype(np.float64)).tocsr()


def drop_small_components(vertices: np.ndarray, faces: np.ndarray, min_share: float,
                          adjacency: sparse.csr_matrix | None = None
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The mesh without the connected components whose area is below ``min_share`` of the
    largest component's area, and the boolean mask [V] of the vertices kept (None: all were);
    unused vertices are removed, face order and winding are kept.

    Components connect through shared vertices (scipy's ``connected_components`` on
    ``vertex_adjacency``, built here unless given): on marching cubes output, whose vertices
    each sit on one grid edge, that is the same as through edges. Areas are summed only when
    there are several components.
    """
    if adjacency is None:
        adjacency = vertex_adjacency(faces, len(vertices))
    count, labels = csgraph.connected_components(adjacency, directed=False)
    if count == 1:
        return vertices, faces, None
    face_label = labels[faces[:, 0]]
    area = np.bincount(face_label, weights=face_areas(vertices, faces), minlength=count)
    keep = area >= min_share * area.max()
    if keep.all():
        return vertices, faces, None
    faces = faces[keep[face_label]]
    used = keep[labels]  # a vertex belongs to one component, whose faces all share its fate
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces], used


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area [F] of each triangle: half the norm of the cross product of two of its edges,
    computed axis by axis on contiguous coordinate columns."""
    x, y, z = (np.ascontiguousarray(vertices[:, axis]) for axis in range(3))
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    ux, uy, uz = x[b] - x[a], y[b] - y[a], z[b] - z[a]
    vx, vy, vz = x[c] - x[a], y[c] - y[a], z[c] - z[a]
    cx, cy, cz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    return 0.5 * np.sqrt(cx * cx + cy * cy + cz * cz)
