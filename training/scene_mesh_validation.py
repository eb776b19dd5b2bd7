"""Validation on one scene mesh: a small yard apart from training and the benchmark, scanned,
tiled and meshed by the serving code with the checkpoint decoding in torch (its tile context),
scored by the scene benchmark's metrics. It shows what the crops' sign cannot: seams, holes in
the ground, what the trim leaves.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surfr.errors import NoSurfaceError
from surfr.model.encoding import Encoding
from surfr.model.engine import Engine
from surfr.options import DEFAULT_TILES
from surfr.scene.tiles import TiledEncoding
from surfr.timing import StageTimer
from training.model import SurfR
from training.scene_metrics import SceneTruth, score_scene
from training.scene_scanner import scan_to_count
from training.scene_validation import SceneCrop, build_scene_validation, validate_scenes
from training.scenes import BENCHMARK, benchmark_seed, build_scene
from training.tile_context import has_tile_context, tile_context
from training.validation import TorchSDF

MESH_SCENE_INDEX = 520
"""Benchmark-split seed index of the validation yard (the crops use 500 on, the benchmark the
first few)."""
MESH_SCENE_SIZE = 12.0
MESH_POINTS = 60_000
MESH_STATIONS = 2
MESH_VOXEL = 0.05
MESH_TILES = DEFAULT_TILES.replace(tile_above_points=20_000)
"""The yard is small, so it is tiled below the serving threshold (as the quick benchmark is)."""


@dataclass
class SceneMeshCase:
    points: np.ndarray
    truth: SceneTruth


def build_scene_mesh_validation() -> SceneMeshCase:
    """The validation yard's scan and truth (seeded: the same every time)."""
    seed = benchmark_seed(MESH_SCENE_INDEX)
    scene = build_scene("yard", seed, MESH_SCENE_SIZE, split=BENCHMARK)
    scan, _ = scan_to_count(scene, MESH_STATIONS, MESH_POINTS,
                            np.random.default_rng([MESH_SCENE_INDEX, 1]))
    return SceneMeshCase(scan.points, SceneTruth.from_scan(scene.truth, scan.points))


class TorchDecodingEngine(Engine):
    """The serving engine with a torch network as its decoder, in the context the encoding's
    network names: a checkpoint is validated through the serving meshing before it has
    graphs (the graphs still encode, their features unused)."""

    def __init__(self, network: SurfR, **options):
        super().__init__(**options)
        self.network, self.tiled = network, has_tile_context(network)
        self._fields: dict[int, tuple[Encoding, TorchSDF]] = {}  # the encoding held: ids stay

    def model_sdf(self, encoding: Encoding, queries: np.ndarray, timer: StageTimer,
                  knn) -> np.ndarray:
        with timer.stage("decode"), tile_context(self.network,
                                                 self.tiled and encoding.network == "tile"):
            held = self._fields.get(id(encoding))
            if held is None:  # the torch encoding of a tile, once for all its rounds
                held = self._fields[id(encoding)] = (encoding,
                                                     TorchSDF(self.network, encoding.points))
            return held[1](queries)


def validate_scene_mesh(model: SurfR, case: SceneMeshCase) -> dict[str, float]:
    """F-score at 5 cm, accuracy and completeness (cm) of the validation yard's mesh at
    ``MESH_VOXEL``; F 0 when no surface comes back."""
    was_training = model.training
    model.eval()
    engine = TorchDecodingEngine(model, threads=1, precision="fp32", tiles=MESH_TILES)
    encoding = engine.encode(case.points)
    if not isinstance(encoding, TiledEncoding):
        raise ValueError("the validation yard was not tiled: check MESH_TILES")
    try:
        mesh = engine.mesh(encoding, encoding.plan.resolution_for_voxel(MESH_VOXEL))
        scores = score_scene(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces),
                             case.truth)
    except NoSurfaceError:
        scores = None
    finally:
        model.train(was_training)
    if scores is None or scores.failed:
        return {"val_scene_mesh_f5": 0.0}
    return {"val_scene_mesh_f5": float(scores.to_dict()["f_score@5cm"]),
            "val_scene_mesh_accuracy_cm": float(scores.accuracy_cm),
            "val_scene_mesh_completeness_cm": float(scores.completeness_cm)}


def build_scene_checks() -> tuple[list[SceneCrop], SceneMeshCase]:
    """Everything a checkpoint's scene validation runs on: the crops and the yard."""
    return build_scene_validation(), build_scene_mesh_validation()


def scene_figures(model: SurfR, checks: tuple[list[SceneCrop], SceneMeshCase]) -> dict:
    """The crops' sign accuracy (``validate_scenes``) and the yard mesh's figures."""
    crops, case = checks
    return validate_scenes(model, crops) | validate_scene_mesh(model, case)
