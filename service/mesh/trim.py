"""Open surfaces: a scan sees surfaces, not solids, so faces far from every point (the closing
underside of a ground, the outside of a room's walls) are not part of what was scanned."""
from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from surfr.core.sampling import hashed_sample
from surfr.options import MeshOptions

MIN_PIECE_FACES = 16
"""Pieces smaller than this left by the trim are dropped."""
TRIM_SAMPLE = 200_000
"""Points the trim measures distances and local spacings on (an order-independent sample)."""


def trim_far_faces(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, voxel: float,
                   options: MeshOptions) -> np.ndarray:
    """The faces of an open surface: those whose centroid lies within ``trim_spacings`` local
    point spacings (the nearest point's distance to its 8th neighbour, on an order-independent
    sample) or ``trim_voxels`` voxels of a point."""
    if not len(faces):
        return faces
    sample = points[hashed_sample(points, TRIM_SAMPLE)]
    tree = cKDTree(sample)
    spacing = tree.query(sample, 9, workers=-1)[0][:, -1]
    distance, nearest = tree.query(vertices[faces].mean(axis=1), 1, workers=-1)
    reach = np.maximum(options.trim_spacings * spacing[nearest], options.trim_voxels * voxel)
    return without_crumbs(vertices, faces[distance <= reach])


def without_crumbs(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``faces`` without the pieces (faces joined by edges) of fewer than ``MIN_PIECE_FACES``
    faces that trimming cuts off at the edge of what was scanned."""
    if not len(faces):
        return faces
    adjacency = trimesh.Trimesh(vertices, faces, process=False).face_adjacency
    labels = trimesh.graph.connected_component_labels(adjacency, node_count=len(faces))
    return faces[np.bincount(labels)[labels] >= MIN_PIECE_FACES]


def used_vertices(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mesh without vertices no face uses (their order kept)."""
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces]
