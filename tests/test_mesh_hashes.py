"""The meshes' bytes are pinned: a change of the code that moves one vertex or reorders one face
fails here. The hashes were taken with the shipped model on the reference machine (x86-64 AVX2,
onnxruntime's CPU kernels); ``python -m bench.mesh_hashes --compare`` checks every dev-set mesh
the same way. A change that is meant to change meshes re-pins these with its reason."""
from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import holed_box_mesh, sample_cloud, sphere_mesh, torus_mesh

from bench.mesh_hashes import mesh_hash
from surfr import CleanupOptions, Engine
from surfr.io.formats import write_mesh
from surfr.model.lattice import ValueLattice

REPO = Path(__file__).resolve().parents[1]
REGION = (-0.5, -0.5, -0.5, 0.1, 0.1, 0.1)

PINNED = {
    ("sphere", "int8", 64, "default"): "308c2535d845d790",
    ("sphere", "int8", 128, "default"): "291fedcc60e35fec",
    ("torus", "int8", 128, "default"): "81153fff6d2c4da3",
    ("holed_box", "int8", 128, "default"): "d456305007b7d4f0",
    ("holed_box", "fp32", 64, "default"): "d4d09cb7305b3a96",
    ("example", "int8", 128, "default"): "2f26bf23676cb979",
    ("example", "fp32", 128, "default"): "dba3db1affa89c7c",
    ("example", "int8", 128, "raw"): "d52e0bb9fc92352b",
    ("example", "int8", 128, "region"): "712a8f75078403c9",
    ("example", "int8", 64, "ensemble2"): "a7e19f8f909a6bf1",
    ("example", "int8", 256, "default"): "008d41ab161c703b",
}
PINNED_FILES = {"glb": "329cdb45ed85f01e", "ply": "4fa13bfaea7ecc9c",
                "obj": "8dc78578d064244f", "stl": "be823ea787c8c73c"}
"""The example's mesh at 128 (int8) as each format's bytes."""


def cloud(name: str) -> np.ndarray:
    if name == "example":
        return np.asarray(trimesh.load(REPO / "examples" / "example.ply", process=False).vertices,
                          np.float64)
    mesh, seed = {"sphere": (sphere_mesh, 1), "torus": (torus_mesh, 2),
                  "holed_box": (holed_box_mesh, 3)}[name]
    return sample_cloud(mesh(), seed=seed)


@pytest.fixture(scope="module")
def engines(engine) -> dict[str, Engine]:
    return {"int8": engine, "fp32": Engine(threads=2, precision="fp32")}


@pytest.fixture(scope="module")
def encodings(engines):
    return {(name, precision): engines[precision].encode(cloud(name))
            for name, precision, _, _ in PINNED}


@pytest.mark.parametrize("name, precision, resolution, variant", sorted(PINNED))
def test_mesh_bytes_are_pinned(engines, encodings, name, precision, resolution, variant):
    engine = engines[precision]
    encoding = dataclasses.replace(encodings[name, precision], values=ValueLattice())  # no cache
    keywords = {"raw": {"cleanup": CleanupOptions.none()}, "region": {"region": REGION},
                "ensemble2": {"ensemble": 2}}.get(variant, {})
    mesh = engine.mesh(encoding, resolution, **keywords)
    assert len(mesh.faces) > 1000
    assert mesh_hash(mesh.vertices, mesh.faces) == PINNED[name, precision, resolution, variant]


def test_file_bytes_are_pinned(engines, encodings):
    encoding = dataclasses.replace(encodings["example", "int8"], values=ValueLattice())
    mesh = engines["int8"].mesh(encoding, 128)
    for fmt, pinned in PINNED_FILES.items():
        assert hashlib.sha256(write_mesh(mesh, fmt)).hexdigest()[:16] == pinned, fmt
