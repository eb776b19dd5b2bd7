"""Validation on scene crops: the network's sign where scenes are cut into tiles, per scene kind
(the command adds one scene mesh's figures, ``training.scene_mesh_validation``).

The crops are cut exactly as training's and inference's (``training.scene_samples``), from
scenes of the benchmark split at seeds the scene benchmark does not use
(``VALIDATION_SCENE_INDEX``), so they are apart from both. A query counts where its true
distance is at least ``MIN_DISTANCE`` (model units), so the sign is unambiguous.

    python -m training.scene_validation model_artifacts/training/checkpoint.pt runs/x/best.pt
"""
from __future__ import annotations

import argparse
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from training.model import SurfR, load_checkpoint
from training.tile_context import has_tile_context, tile_context
from training.scene_samples import SceneSampleConfig, scan_samples, scan_scene
from training.scenes import BENCHMARK, benchmark_seed, build_scene
from training.validation import TorchSDF

log = logging.getLogger("surfr.training.scene_validation")

VALIDATION_SCENES: tuple[tuple[str, float], ...] = (("yard", 14.0), ("room", 6.0),
                                                    ("facade", 12.0), ("stairs", 8.0))
"""Kinds and sizes (m) of the validation scenes: one scene each."""
VALIDATION_SCENE_INDEX = 500
"""Benchmark-split seeds from ``benchmark_seed(500)`` on: the scene benchmark uses the first
few, training none."""
CROPS_PER_SCENE = 3
CROP_POINTS = 8192
MIN_DISTANCE = 0.01
"""Queries nearer the true surface than this (model units) are not judged."""


@dataclass
class SceneCrop:
    kind: str
    points: np.ndarray   # [P, 3] the tile's model frame
    queries: np.ndarray  # [Q, 3]
    sdf: np.ndarray      # [Q] true signed distance, model units


def build_scene_validation(scenes: tuple[tuple[str, float], ...] = VALIDATION_SCENES,
                           crops_per_scene: int = CROPS_PER_SCENE) -> list[SceneCrop]:
    """The validation crops (seeded: the same every time)."""
    cfg = SceneSampleConfig()
    crops = []
    for index, (kind, size) in enumerate(tqdm(scenes, desc="scene validation")):
        rng = np.random.default_rng([VALIDATION_SCENE_INDEX, index])
        scene = build_scene(kind, benchmark_seed(VALIDATION_SCENE_INDEX + index), size,
                            split=BENCHMARK)
        scan, sigma = scan_scene(scene, rng, cfg)
        samples = scan_samples(scene, scan, sigma, CROP_POINTS, rng, cfg)[:crops_per_scene]
        crops += [SceneCrop(kind, s["points"], s["queries"], s["sdf"]) for s in samples]
    return crops


def validate_scenes(model: SurfR, crops: list[SceneCrop]) -> dict[str, float]:
    """Sign accuracy per scene kind and over all crops (``val_scene_sign``), and over the
    queries inside the solids alone (``val_scene_sign_inside``: the ground's and the walls'
    solid, which a model of objects calls outside)."""
    was_training = model.training
    model.eval()
    hits: dict[str, list[np.ndarray]] = {}
    with tile_context(model, has_tile_context(model)):
        predicted_signs = [TorchSDF(model, crop.points)(crop.queries) for crop in crops]
    for crop, predicted in zip(crops, predicted_signs):
        judged = np.abs(crop.sdf) >= MIN_DISTANCE
        correct = ((predicted > 0) == (crop.sdf > 0))[judged]
        hits.setdefault(f"val_scene_sign_{crop.kind}", []).append(correct)
        hits.setdefault("val_scene_sign", []).append(correct)
        hits.setdefault("val_scene_sign_inside", []).append(
            ((predicted <= 0) & (crop.sdf < 0))[judged][crop.sdf[judged] < 0])
    model.train(was_training)
    return {key: float(np.concatenate(values).mean()) for key, values in hits.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, default=None, help="write the table as JSON")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    from training.scene_mesh_validation import build_scene_checks, scene_figures
    checks = build_scene_checks()
    rows = {}
    for path in args.checkpoints:
        model, _ = load_checkpoint(path)
        rows[str(path)] = scene_figures(model, checks)
    keys = sorted({key for row in rows.values() for key in row})
    labels = [k.removeprefix("val_scene_").removeprefix("sign").strip("_") or "all" for k in keys]
    print("checkpoint".ljust(48) + "".join(label[:9].rjust(10) for label in labels))
    for path, row in rows.items():
        print(path[-48:].ljust(48) + "".join(f"{row[k]:10.3f}" for k in keys))
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
