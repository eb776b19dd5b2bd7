"""Scene reconstruction metrics (metres in, centimetres out), scored against a scene's open
truth surface (``training.scenes.Scene.truth``) and the scan the reconstruction came from.

Each mesh is sampled with ``NUM_SAMPLES`` area-weighted points (a fixed seed). Distances run
from one mesh's samples to the *surface* of the other (point to nearest triangle, Open3D's
``RaycastingScene``), so a perfect reconstruction scores 0 whatever the sample spacing (400,000
samples on a 30 m yard lie about 5 cm apart).

- *Accuracy* (cm): mean distance to the truth of the reconstruction samples inside the scan's
  bounding box grown by ``BOX_MARGIN`` (what lies beyond the scan is not judged).
- *Completeness* (cm): mean distance to the reconstruction of the truth samples with a scan
  point within ``SEEN_RADIUS`` (the surface the scanner saw).
- *F-score* at each of ``F_SCORE_TAUS``: harmonic mean of precision (share of the accuracy
  samples within tau of the truth) and recall (share of the completeness samples within tau of
  the reconstruction).

A reconstruction that is missing, empty, non-finite, of zero area or with no sample in the box
is a *failure*: its ``SceneScores`` has ``failure`` set and NaN figures, never a dropped row.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import cKDTree

from training.metrics import EmptySurfaceError, SurfaceSamples

NUM_SAMPLES: int = 400_000
"""Area-weighted samples per mesh."""
SAMPLE_SEED: int = 0
BOX_MARGIN: float = 0.2
"""The scan's bounding box is grown by this much (m) to select the judged reconstruction."""
SEEN_RADIUS: float = 0.1
"""A truth sample with a scan point this close (m) counts as seen."""
F_SCORE_TAUS: tuple[float, ...] = (0.02, 0.05)
"""F-score distance thresholds (m)."""
CM: float = 100.0


def tau_label(tau: float) -> str:
    """"2cm" for 0.02: the key of a threshold in the figures' names."""
    return f"{tau * CM:g}cm"


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int = NUM_SAMPLES,
                   seed: int = SAMPLE_SEED) -> np.ndarray:
    """``count`` area-weighted points [count, 3] on a mesh; EmptySurfaceError if it has none
    (the object metrics' sampling, ``training.metrics.SurfaceSamples``)."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    return SurfaceSamples.from_mesh(vertices, faces, count, seed).points


def surface_distance(vertices: np.ndarray, faces: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Distance [N] from each query point to the nearest triangle of a mesh."""
    caster = o3d.t.geometry.RaycastingScene()
    caster.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                         o3d.core.Tensor(np.asarray(faces, np.uint32)))
    return caster.compute_distance(o3d.core.Tensor(np.asarray(queries, np.float32))
                                   ).numpy().astype(np.float64)


@dataclass(frozen=True, eq=False)
class SceneTruth:
    """What every reconstruction of one scan is scored against: the truth mesh, the seen
    truth samples and the judged box."""

    vertices: np.ndarray   # [V, 3] the truth surface
    faces: np.ndarray      # [F, 3]
    seen: np.ndarray       # [M, 3] truth samples with a scan point within SEEN_RADIUS
    box: tuple[np.ndarray, np.ndarray]   # the scan's bounds grown by BOX_MARGIN
    samples: int

    @classmethod
    def from_scan(cls, truth: trimesh.Trimesh, scan_points: np.ndarray,
                  count: int = NUM_SAMPLES, seed: int = SAMPLE_SEED) -> "SceneTruth":
        scan_points = np.asarray(scan_points, dtype=np.float64)
        if len(scan_points) == 0:
            raise ValueError("the scan has no points")
        samples = sample_surface(truth.vertices, truth.faces, count, seed)
        nearest, _ = cKDTree(scan_points).query(samples, k=1,
                                                 distance_upper_bound=SEEN_RADIUS * (1 + 1e-9))
        seen = samples[nearest <= SEEN_RADIUS]
        if len(seen) == 0:
            raise ValueError("no truth sample lies near the scan: scan and truth do not match")
        box = (scan_points.min(axis=0) - BOX_MARGIN, scan_points.max(axis=0) + BOX_MARGIN)
        return cls(vertices=np.asarray(truth.vertices, dtype=np.float64),
                   faces=np.asarray(truth.faces, dtype=np.int64), seen=seen, box=box,
                   samples=count)


@dataclass(frozen=True)
class SceneScores:
    """The figures of one reconstruction of a scene (NaN on failure)."""

    accuracy_cm: float
    completeness_cm: float
    f_score: dict[str, float]     # tau label ("2cm") → F-score
    precision: dict[str, float]
    recall: dict[str, float]
    judged_samples: int           # reconstruction samples inside the box
    seen_samples: int             # truth samples counted for completeness
    failure: str | None = None

    @property
    def failed(self) -> bool:
        return self.failure is not None

    @classmethod
    def failed_because(cls, reason: str) -> "SceneScores":
        nan = {tau_label(tau): math.nan for tau in F_SCORE_TAUS}
        return cls(math.nan, math.nan, dict(nan), dict(nan), dict(nan), 0, 0, failure=reason)

    def to_dict(self) -> dict:
        """Flat figures: accuracy_cm, completeness_cm, f_score@2cm, precision@2cm, ..."""
        flat = {"accuracy_cm": self.accuracy_cm, "completeness_cm": self.completeness_cm}
        for name in ("f_score", "precision", "recall"):
            flat.update({f"{name}@{label}": value
                         for label, value in getattr(self, name).items()})
        flat.update(judged_samples=self.judged_samples, seen_samples=self.seen_samples,
                    failure=self.failure)
        return flat


def score_scene(vertices: np.ndarray | None, faces: np.ndarray | None, truth: SceneTruth
                ) -> SceneScores:
    """Accuracy, completeness and F-scores of a reconstruction; a missing or empty one, or one
    with nothing inside the scan's box, is a failure."""
    if vertices is None or faces is None:
        return SceneScores.failed_because("no reconstruction")
    try:
        samples = sample_surface(vertices, faces, truth.samples)
    except EmptySurfaceError as error:
        return SceneScores.failed_because(f"empty reconstruction: {error}")
    lo, hi = truth.box
    judged = samples[((samples >= lo) & (samples <= hi)).all(axis=1)]
    if len(judged) == 0:
        return SceneScores.failed_because("no reconstruction surface inside the scan's box")
    to_truth = surface_distance(truth.vertices, truth.faces, judged)
    to_reconstruction = surface_distance(vertices, faces, truth.seen)
    f_score, precision, recall = {}, {}, {}
    for tau in F_SCORE_TAUS:
        label = tau_label(tau)
        p, r = float((to_truth < tau).mean()), float((to_reconstruction < tau).mean())
        precision[label], recall[label] = p, r
        f_score[label] = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return SceneScores(accuracy_cm=float(to_truth.mean() * CM),
                       completeness_cm=float(to_reconstruction.mean() * CM),
                       f_score=f_score, precision=precision, recall=recall,
                       judged_samples=len(judged), seen_samples=len(truth.seen))
