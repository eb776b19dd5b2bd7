"""Validation that tracks meshes: sign accuracy at fixed offsets along the true normal, and the
Chamfer distance of meshes made through the serving meshing code.

The validation shapes are held apart from training: the val-abc meshes (never trained on) and a
fixed set of procedural organic, perforated, thin and narrow-gap shapes drawn with their own seed.
Each is scanned twice with the benchmark's scanner, clean and σ = 0.01 (unit frame, largest side
1). Sign accuracy (as the benchmark data set's README defines it): queries s ± d·n at surface
samples s with face normals n, for d in ``OFFSETS``; the truth is outside for +d and inside for
−d. The mesh CD×100 (at ``MESH_RESOLUTION``) uses ``training.metrics``, in the unit frame of the
shape.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from tqdm import tqdm

from training.metrics import SurfaceSamples, score_mesh
from surfr.mesh.grid import at_positions, cloud_levels
from surfr.mesh.surface_level import surface_level, surface_level_sample
from surfr.pipeline import mesh_field
from surfr.options import DEFAULT_MESH
from surfr.core.contract import served_sdf
from surfr.core.features import InCellKNN, Normalisation
from surfr.timing import StageTimer
from training.model import SurfR
from training.organic import FAMILIES
from training.scanner import scan
from training.shapes import list_mesh_files, load_mesh, rotate_and_normalise
from training.topology_validation import model_topology_figures

OFFSETS: tuple[float, ...] = (0.005, 0.01, 0.02)
"""Offsets d along the true normal, unit frame (largest side 1)."""

NOISE_LEVELS: tuple[float, ...] = (0.0, 0.01)
SURFACE_SAMPLES = 500       # per shape and scan: 2·len(OFFSETS)·1000 queries
SCAN_VIEWS = 10
MAX_POINTS = 8_000
MESH_RESOLUTION = 64
PROCEDURAL_PER_FAMILY = 2
VALIDATION_SEED = 20261214  # never used for training shapes
DECODE_BATCH = 8192
FAILED_MESH_CD = 20.0       # CD×100 charged for an empty mesh (a blob-sized error)


@dataclass
class ValCloud:
    name: str                  # shape name
    group: str                 # "abc" or "procedural"
    noise: float
    mesh: trimesh.Trimesh      # ground truth, unit frame
    normalisation: Normalisation
    points: np.ndarray         # [P, 3] model frame
    queries: np.ndarray        # [Q, 3] model frame, s ± d·n
    offset: np.ndarray         # [Q] unit-frame offset (+ outside, − inside)
    truth: SurfaceSamples | None  # samples of ``mesh`` when this cloud's mesh is scored


def validation_shapes(val_meshes: Path, group: str = "abc", procedural: bool = True
                      ) -> list[tuple[str, str, trimesh.Trimesh]]:
    """(name, group, unit-frame mesh) for the meshes of ``val_meshes`` (in ``group``) and,
    with ``procedural``, the fixed procedural shapes."""
    rng = np.random.default_rng(VALIDATION_SEED)
    shapes = [(path.stem, group, rotate_and_normalise(load_mesh(path), rng))
              for path in list_mesh_files(val_meshes)]
    for family, make in FAMILIES.items() if procedural else ():
        made = 0
        while made < PROCEDURAL_PER_FAMILY:
            try:
                mesh = make(rng)
            except ValueError:
                continue
            if mesh.is_watertight:
                shapes.append((f"{family}{made}", "procedural", rotate_and_normalise(mesh, rng)))
                made += 1
    return shapes


def build_validation(val_meshes: Path, mesh_scored_per_group: int = 3, mesh_group: str = "abc",
                     procedural: bool = True,
                     noise_levels: tuple[float, ...] = NOISE_LEVELS) -> list[ValCloud]:
    """Scans, queries and truth of every validation shape at every noise level (seeded); the
    meshes of ``val_meshes`` form ``mesh_group``, the procedural shapes (with ``procedural``)
    "procedural"."""
    rng = np.random.default_rng(VALIDATION_SEED + 1)
    clouds: list[ValCloud] = []
    scored = {mesh_group: 0, "procedural": 0}
    for name, group, mesh in tqdm(validation_shapes(val_meshes, mesh_group, procedural),
                                  desc="validation set"):
        surface, face = trimesh.sample.sample_surface(mesh, SURFACE_SAMPLES, seed=rng)
        normals = mesh.face_normals[face]
        offsets = np.concatenate([sign * d * np.ones(SURFACE_SAMPLES)
                                  for d in OFFSETS for sign in (1.0, -1.0)])
        queries_unit = np.tile(surface, (2 * len(OFFSETS), 1)) + offsets[:, None] * np.tile(
            normals, (2 * len(OFFSETS), 1))
        score_this = scored[group] < mesh_scored_per_group
        scored[group] += score_this
        truth = SurfaceSamples.from_trimesh(mesh) if score_this else None
        for noise in noise_levels:
            cloud = scan(mesh, SCAN_VIEWS, noise, rng)
            if len(cloud) > MAX_POINTS:
                cloud = cloud[rng.choice(len(cloud), MAX_POINTS, replace=False)]
            norm = Normalisation.fit(cloud)
            clouds.append(ValCloud(name, group, noise, mesh, norm, norm.to_model(cloud),
                                   norm.to_model(queries_unit), offsets,
                                   truth=truth if noise == 0.0 else None))
    return clouds


class TorchSDF:
    """The field the service reads from the network (``contract.served_sdf``; model frame) of
    one cloud, in fp32, batched like the engine."""

    def __init__(self, model: SurfR, points: np.ndarray):
        self.model = model
        self.points = torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32))[None]
        self.knn = InCellKNN(points, k=model.cfg.k, scales=model.cfg.scales)
        with torch.no_grad():
            self.encoding = model.encode(self.points)

    @torch.no_grad()
    def __call__(self, queries: np.ndarray) -> np.ndarray:
        out = np.empty(len(queries), dtype=np.float32)
        for begin in range(0, len(queries), DECODE_BATCH):
            batch = np.ascontiguousarray(queries[begin:begin + DECODE_BATCH], dtype=np.float32)
            neighbours = self.knn.query(batch)
            sdf, sign_logit, _ = self.model.decode(
                torch.from_numpy(batch)[None], self.points, self.encoding,
                [torch.from_numpy(n.index)[None] for n in neighbours],
                [torch.from_numpy(n.weight)[None] for n in neighbours])
            out[begin:begin + len(batch)] = served_sdf(sdf[0].numpy(), sign_logit[0].numpy())
        return out


def mesh_cloud(sdf: TorchSDF, points: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Model-frame vertices and faces through the serving meshing code (the cloud's surface
    level included)."""
    options = DEFAULT_MESH
    levels = cloud_levels(points, resolution, options)
    level = surface_level(sdf(points[surface_level_sample(points, options)]), options)
    vertices, faces = mesh_field(levels, points, at_positions(sdf), level, True, StageTimer(),
                                 options)
    return vertices, faces


def validate(model: SurfR, clouds: list[ValCloud]) -> dict[str, float]:
    """Sign accuracy per group, noise and offset; mean CD×100 / NC of the scored meshes; the
    handles wrong on shapes of known genus (``training.topology_validation``)."""
    was_training = model.training
    model.eval()
    figures: dict[str, float] = {}
    hits: dict[str, list[float]] = {}
    chamfer, normal_consistency, failures = [], [], 0
    for cloud in clouds:
        sdf = TorchSDF(model, cloud.points)
        predicted = sdf(cloud.queries)
        correct = (predicted > 0) == (cloud.offset > 0)
        noise = "clean" if cloud.noise == 0 else f"noise{cloud.noise:g}"
        for d in OFFSETS:
            at_d = np.isclose(np.abs(cloud.offset), d)
            hits.setdefault(f"sign_{cloud.group}_{noise}_{d:g}", []).append(correct[at_d].mean())
        if cloud.truth is not None:
            vertices, faces = mesh_cloud(sdf, cloud.points, MESH_RESOLUTION)
            scores = score_mesh(cloud.normalisation.to_input(vertices) if len(faces) else None,
                                faces if len(faces) else None, cloud.truth)
            if scores.failed:
                failures += 1
            else:
                chamfer.append(scores.chamfer_x100)
                normal_consistency.append(scores.normal_consistency)
    figures.update({key: float(np.mean(v)) for key, v in hits.items()})
    clean_02 = [v for k, v in figures.items() if k.endswith("clean_0.02")]
    figures["val_sign_clean_0.02"] = float(np.mean(clean_02))
    # an empty mesh is scored as FAILED_MESH_CD, so a model that loses a surface never looks best
    chamfer += [FAILED_MESH_CD] * failures
    figures["val_mesh_cd"] = float(np.mean(chamfer)) if chamfer else float("nan")
    figures["val_mesh_nc"] = (float(np.mean(normal_consistency)) if normal_consistency
                              else float("nan"))
    figures["val_mesh_failures"] = failures
    figures.update(model_topology_figures(model))
    model.train(was_training)
    return figures


def is_better(figures: dict, best: dict | None, tile_only: bool = False) -> bool:
    """Whether a validation's ``figures`` make a better checkpoint than the ``best`` so far:
    fewer failed meshes, else no more handles wrong on the known genera and a lower mesh CD
    (a tile-context run: a higher scene-crop sign)."""
    if best is None:
        return True
    if tile_only:  # the objects' figures cannot move: the scene crops' sign decides
        return figures["val_scene_sign"] > best["val_scene_sign"]
    if figures["val_mesh_failures"] != best["val_mesh_failures"]:
        return figures["val_mesh_failures"] < best["val_mesh_failures"]
    # never a best that gets more known genera wrong than the one before (a best without them: 0)
    return (figures.get("val_topology_errors", 0) <= best.get("val_topology_errors", 0)
            and figures["val_mesh_cd"] < best["val_mesh_cd"])
