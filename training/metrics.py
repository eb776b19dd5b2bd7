"""Surface-reconstruction metrics exactly as the benchmark data set's README defines them.

Both meshes are sampled with 10,000 area-weighted points; each sample carries the normal of the
face it lies on. Nearest neighbours come from scipy's cKDTree. Distances are in the units of the
meshes (the test sets' unit cube), so ``tau`` = 0.01 is 1 % of the largest side.

- Chamfer distance ×100 (Points2Surf): 100 · (mean rec→gt distance + mean gt→rec distance),
  unsquared means, not sums.
- Normal consistency (ONet/POCO): 0.5 · (mean |n_rec · n_gt| at each reconstruction sample's nearest
  ground-truth sample + the same the other way). Orientation-free, so it does not depend on the
  winding of the faces.
- F-score at tau: harmonic mean of precision (share of reconstruction samples within tau of the
  ground truth) and recall (share of ground-truth samples within tau of the reconstruction).

A reconstruction that is missing, empty, non-finite or of zero area is a *failure*: it gets a
``Scores`` with ``failure`` set and NaN figures, so tables count it instead of silently dropping it.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree

NUM_SAMPLES: int = 10_000
"""Area-weighted samples per mesh (Points2Surf's protocol)."""

F_SCORE_TAU: float = 0.01
"""F-score distance threshold, in the units of the unit-cube-normalised test sets."""

SAMPLE_SEED: int = 0
"""Seed of the surface sampling, so figures are reproducible run to run."""


@dataclass(frozen=True)
class SurfaceSamples:
    """Area-weighted samples of one mesh, the normals of the faces they lie on, and a kd-tree."""

    points: np.ndarray    # [N, 3] float64
    normals: np.ndarray   # [N, 3] float64, unit length
    tree: cKDTree

    @classmethod
    def from_mesh(cls, vertices: np.ndarray, faces: np.ndarray, count: int = NUM_SAMPLES,
                  seed: int = SAMPLE_SEED) -> "SurfaceSamples":
        """Sample a mesh; raises ``EmptySurfaceError`` if it has no faces or no area.

        Zero-area faces are never sampled (sampling is area-weighted), so their undefined normals
        never enter the normal consistency.
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        if len(faces) == 0 or len(vertices) == 0:
            raise EmptySurfaceError("the mesh has no faces")
        if not np.isfinite(vertices).all():
            raise EmptySurfaceError("the mesh has non-finite vertices")
        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
        if not mesh.area > 0.0:
            raise EmptySurfaceError("the mesh has zero surface area")
        points, face_index = trimesh.sample.sample_surface(mesh, count, seed=seed)
        return cls(points=np.asarray(points, dtype=np.float64),
                   normals=np.asarray(mesh.face_normals[face_index], dtype=np.float64),
                   tree=cKDTree(points))

    @classmethod
    def from_trimesh(cls, mesh: trimesh.Trimesh, count: int = NUM_SAMPLES,
                     seed: int = SAMPLE_SEED) -> "SurfaceSamples":
        return cls.from_mesh(mesh.vertices, mesh.faces, count, seed)


class EmptySurfaceError(ValueError):
    """A mesh that cannot be sampled: no faces, zero area or non-finite vertices."""


@dataclass(frozen=True)
class Scores:
    """The three figures of one reconstruction against its ground truth (NaN on failure)."""

    chamfer_x100: float
    normal_consistency: float
    f_score: float
    precision: float
    recall: float
    failure: str | None = None

    @property
    def failed(self) -> bool:
        return self.failure is not None

    @classmethod
    def failed_because(cls, reason: str) -> "Scores":
        nan = math.nan
        return cls(nan, nan, nan, nan, nan, failure=reason)

    def to_dict(self) -> dict:
        return asdict(self)


def compare(reconstruction: SurfaceSamples, ground_truth: SurfaceSamples,
            tau: float = F_SCORE_TAU) -> Scores:
    """CD×100, NC and F-score of one sampled reconstruction against the sampled ground truth."""
    rec_to_gt, nearest_gt = ground_truth.tree.query(reconstruction.points, k=1)
    gt_to_rec, nearest_rec = reconstruction.tree.query(ground_truth.points, k=1)
    chamfer = 100.0 * (rec_to_gt.mean() + gt_to_rec.mean())
    nc_rec = np.abs((reconstruction.normals * ground_truth.normals[nearest_gt]).sum(axis=1)).mean()
    nc_gt = np.abs((ground_truth.normals * reconstruction.normals[nearest_rec]).sum(axis=1)).mean()
    precision = float((rec_to_gt < tau).mean())
    recall = float((gt_to_rec < tau).mean())
    f_score = 2.0 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return Scores(chamfer_x100=float(chamfer), normal_consistency=float(0.5 * (nc_rec + nc_gt)),
                  f_score=float(f_score), precision=precision, recall=recall)


def score_mesh(vertices: np.ndarray | None, faces: np.ndarray | None,
               ground_truth: SurfaceSamples, tau: float = F_SCORE_TAU) -> Scores:
    """Scores of a reconstruction given as vertices/faces; a missing or empty one is a failure."""
    if vertices is None or faces is None:
        return Scores.failed_because("no reconstruction")
    try:
        samples = SurfaceSamples.from_mesh(vertices, faces)
    except EmptySurfaceError as error:
        return Scores.failed_because(f"empty reconstruction: {error}")
    return compare(samples, ground_truth, tau)
