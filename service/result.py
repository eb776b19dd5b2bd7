"""What a reconstruction returns: a mesh in the input frame, with how it was made."""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from surfr.io.formats import write_mesh


@dataclass(eq=False)
class Mesh:
    """A mesh in the input frame: float64 vertices [V, 3], int64 faces [F, 3] with outward
    normals (counter-clockwise seen from outside), and the seconds each stage took."""

    vertices: np.ndarray
    faces: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
    num_queries: int = 0
    """Voxels (and points, for the surface level) whose decoded SDF meshing used (decoded now
    or found in the value cache; not the interpolated voxels of levels above 128)."""
    decoder_queries: int = 0
    """Of those, the ones the decoder ran on (the rest came from the value cache)."""
    surface_level: float = 0.0
    """The level of the decoder's SDF meshed (input units; ``surfr.mesh.surface_level``)."""
    tiles: dict | None = None
    """For a cloud meshed in tiles, the tile plan (``surfr.scene.plan.TilePlan.describe``)."""
    colors: np.ndarray | None = None
    """uint8 [V, 3] vertex colours (0..255) from a coloured cloud's points
    (``surfr.colour.vertex_colours``), or None."""

    def to_trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(vertices=self.vertices, faces=self.faces,
                               vertex_colors=self.colors, process=False)

    def save(self, path: str | os.PathLike) -> None:
        """Write the mesh to ``path``; the format comes from its suffix (glb, ply, obj, stl).
        A georeferenced mesh stays exact in each (``surfr.io.mesh_files``)."""
        path = Path(path)
        path.write_bytes(write_mesh(self, path.suffix.lower().lstrip(".")))
