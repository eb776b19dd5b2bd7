"""The canonical benchmark inputs (``testsets/`` in the data folder, see its README): where they
are and how to read them. Clouds and ground truths share one frame (unit cube), so no normalisation
happens here."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from training.samples import DATA_ROOT

PROJECT_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = DATA_ROOT
RESULTS = PROJECT_ROOT / "bench" / "results"

SETS: tuple[str, ...] = ("famous", "abc")
VARIANTS: tuple[str, ...] = ("no-noise", "med-noise", "max-noise", "sparse", "dense")


def set_folder(data: Path, set_name: str) -> Path:
    folder = data / "testsets" / set_name
    if not (folder / "gt").is_dir():
        raise SystemExit(f"no test set {set_name!r} at {folder}: pass --data pointing at the "
                         f"shared data folder (the one holding testsets/)")
    return folder


def shape_names(data: Path, set_name: str, limit: int | None = None) -> list[str]:
    """The set's shapes (ground-truth file stems), sorted, the first ``limit`` of them."""
    names = sorted(path.stem for path in (set_folder(data, set_name) / "gt").glob("*.ply"))
    return names[:limit] if limit else names


def cloud_path(data: Path, set_name: str, variant: str, shape: str) -> Path:
    return set_folder(data, set_name) / variant / f"{shape}.ply"


def load_cloud(path: Path) -> np.ndarray:
    """A test cloud [P, 3] float64 (binary PLY, float32 x, y, z)."""
    cloud = trimesh.load(path, process=False)
    return np.asarray(cloud.vertices, dtype=np.float64)


def load_ground_truth(data: Path, set_name: str, shape: str) -> trimesh.Trimesh:
    return trimesh.load(set_folder(data, set_name) / "gt" / f"{shape}.ply", force="mesh",
                        process=False)


def parse_list(text: str, allowed: tuple[str, ...], what: str) -> list[str]:
    """A comma-separated CLI list, each item checked against ``allowed``."""
    items = [item.strip() for item in text.split(",") if item.strip()]
    unknown = [item for item in items if item not in allowed]
    if unknown or not items:
        raise SystemExit(f"unknown {what} {unknown or text!r}: choose from {', '.join(allowed)}")
    return items
