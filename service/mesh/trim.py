"""Open surfaces: a scan sees surfaces, not solids, so faces far from every point (the closing
underside of a ground, the outside of a room's walls) are not part of what was scanned."""
from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from surfr.core.sampling import hashed_sample
from surfr.options import MeshOptions

MIN_PIECE_FACES = 16
"""Pieces smaller than this left by the trim are dropped."""
TRIM_SAMPLE = 200_000
"""Points the trim measures distances and local spacings on (an order-independent sample)."""
TRIM_CHUNK = 500_000
"""Faces measured at once (bounded temporaries on a scene's mesh of millions of faces)."""


def trim_far_faces(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, voxel: float,
                   options: MeshOptions, workers: int = 1) -> np.ndarray:
    """The faces of an open surface: those whose centroid lies within ``trim_spacings`` local
    point spacings (the nearest point's distance to its 8th neighbour, on an order-independent
    sample) or ``trim_voxels`` voxels of a point, and whose nearest point does not lie more than
    ``trim_behind_voxels`` voxels behind them (inside the solid: the underside of a ground
    closed as a slab, the outer side of a wall scanned from within), nor hidden behind the
    scanned surface (``hidden_behind_the_surface``). ``workers``: threads of the neighbour
    searches."""
    if not len(faces):
        return faces
    sample = points[hashed_sample(points, TRIM_SAMPLE)]
    tree = cKDTree(sample)
    spacing = tree.query(sample, 9, workers=workers)[0][:, -1]
    distance = np.empty(len(faces), dtype=np.float32)
    nearest = np.empty(len(faces), dtype=np.int64)
    for begin in range(0, len(faces), TRIM_CHUNK):  # chunks: a scene's mesh has millions
        chunk = faces[begin:begin + TRIM_CHUNK]
        centroids = (vertices[chunk[:, 0]] + vertices[chunk[:, 1]] + vertices[chunk[:, 2]]) / 3
        distance[begin:begin + TRIM_CHUNK], nearest[begin:begin + TRIM_CHUNK] = tree.query(
            centroids, 1, workers=workers)
    near = distance <= np.maximum(options.trim_spacings * spacing[nearest],
                                  options.trim_voxels * voxel)
    keep = near & ~behind_the_points(vertices, faces, tree, sample,
                                     options.trim_behind_voxels * voxel, workers)
    keep &= ~hidden_behind_the_surface(vertices, faces, sample, distance, nearest,
                                       options.trim_hidden_voxels * voxel, keep, workers)
    return without_crumbs(vertices, faces[keep])


def hidden_behind_the_surface(vertices: np.ndarray, faces: np.ndarray, sample: np.ndarray,
                              distance: np.ndarray, nearest: np.ndarray, depth: float,
                              among: np.ndarray, workers: int = 1) -> np.ndarray:
    """Boolean [F]: faces of ``among`` farther than ``depth`` from their nearest point
    (``sample[nearest]``, at ``distance``) where the mesh vertex nearest to that point lies more
    than ``depth`` ahead of the face, along its normal: the point is explained by a sheet in
    front, so the face is a second sheet behind the scanned surface (a ground closed as a slab
    over a gap, whose lower sheet faces up towards the points). Sparse ground keeps its faces
    between the points: there the nearest vertex lies beside the face, not ahead of it."""
    hidden = np.zeros(len(faces), dtype=bool)
    candidates = np.flatnonzero(among & (distance > depth))
    if not len(candidates) or not np.isfinite(depth):
        return hidden
    used = np.unique(nearest[candidates])
    explained = np.full(len(sample), -1, dtype=np.int64)
    explained[used] = cKDTree(vertices).query(sample[used], 1, workers=workers)[1]
    for begin in range(0, len(candidates), TRIM_CHUNK):
        rows = candidates[begin:begin + TRIM_CHUNK]
        corners = vertices[faces[rows]]
        normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        lengths = np.linalg.norm(normals, axis=1)
        ahead = np.sum((vertices[explained[nearest[rows]]] - corners.mean(axis=1)) * normals,
                       axis=1)
        hidden[rows] = ahead > depth * np.maximum(lengths, 1e-30)
    return hidden


def behind_the_points(vertices: np.ndarray, faces: np.ndarray, tree: cKDTree,
                      sample: np.ndarray, depth: float, workers: int = 1) -> np.ndarray:
    """Boolean [F]: faces with two or more vertices farther than ``depth`` from every point
    whose nearest point lies behind them (more than 60° from the vertex normal's side). Vertex
    normals (area-weighted) rather than face normals, so a staircase of propagated signs counts
    by its slope, not by each riser."""
    normals = np.zeros_like(vertices)
    for begin in range(0, len(faces), TRIM_CHUNK):
        chunk = faces[begin:begin + TRIM_CHUNK]
        first = vertices[chunk[:, 0]]
        face_normals = np.cross(vertices[chunk[:, 1]] - first, vertices[chunk[:, 2]] - first)
        corners = chunk.T.reshape(-1)  # corner by corner: the sums np.add.at would make
        for axis in range(3):  # a weighted bincount: a third of np.add.at's time
            normals[:, axis] += np.bincount(corners, np.tile(face_normals[:, axis], 3),
                                            minlength=len(vertices))
    distance, nearest = tree.query(vertices, 1, workers=workers)
    towards = np.sum((sample[nearest] - vertices) * normals, axis=1)
    vertex_behind = (towards < -0.5 * distance * np.linalg.norm(normals, axis=1)) & (
        distance > depth)
    return vertex_behind[faces].sum(axis=1) >= 2


def without_crumbs(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``faces`` without the pieces (faces joined by vertices) of fewer than ``MIN_PIECE_FACES``
    faces that trimming cuts off at the edge of what was scanned."""
    if not len(faces):
        return faces
    # pieces by shared vertices, from two edges of each face (the third joins the same
    # vertices): trimesh's face adjacency costs ~150 bytes a face, gigabytes on a survey's mesh
    corners = faces.astype(np.int32)
    graph = sparse.csr_matrix((np.ones(2 * len(faces), dtype=np.int8),
                               (np.concatenate([corners[:, 0], corners[:, 1]]),
                                np.concatenate([corners[:, 1], corners[:, 2]]))),
                              shape=(len(vertices), len(vertices)))
    _, labels = connected_components(graph, directed=False)
    pieces = labels[corners[:, 0]]
    return faces[np.bincount(pieces)[pieces] >= MIN_PIECE_FACES]


def used_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mesh without vertices no face uses (their order kept)."""
    used = used_mask(faces, len(vertices))
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces]


def used_mask(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """Boolean [V]: the vertices some face uses."""
    used = np.zeros(num_vertices, dtype=bool)
    used[faces.reshape(-1)] = True
    return used
