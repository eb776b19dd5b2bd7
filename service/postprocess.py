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
        if len(faces) == 0:
            return vertices, faces
        mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64),
                               process=False)
        if self.min_component_share > 0:
            mesh = drop_small_components(mesh, self.min_component_share)
        if self.taubin_iterations > 0:
            trimesh.smoothing.filter_taubin(mesh, lamb=self.taubin_lambda, nu=-self.taubin_mu,
                                            iterations=self.taubin_iterations)
        return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def drop_small_components(mesh: trimesh.Trimesh, min_share: float) -> trimesh.Trimesh:
    """``mesh`` without the face-connected components whose area is below ``min_share`` of the
    largest component's area."""
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, len(mesh.faces))
    area = np.bincount(labels, weights=mesh.area_faces)
    keep = area >= min_share * area.max()
    if keep.all():
        return mesh
    kept = mesh.submesh([np.flatnonzero(keep[labels])], append=True, repair=False)
    return kept
