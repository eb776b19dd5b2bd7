"""Topology of meshes of known genus, per mesh option: the bundled example (a torus fused to a
box, Euler 0) at 128 (int8) and the holed box (one through hole, Euler 0) over eight clouds at 64
(fp32), as ``tests/test_engine.py`` meshes them; the largest component's Euler number. Beside
it, how flat the example's box faces come back: the mean angle between the truth's normal and
the mesh's nearest sample's over truth samples on the box's faces at least 2 voxels from any
edge or from the torus (``bench.error_kinds``'s roughness, on those samples alone). Screened
Poisson (``bench.poisson``) on the same clouds beside; its meshes are trimmed where its density
is low, so its Euler numbers count the holes the trim opens as well.

    python -m bench.topology [--mesh-options no-median,default,median-cross2,median-cross3]
                             [--artifacts DIR] [--no-poisson] [--out bench/results/topology.json]

``--mesh-options`` are ``bench.quality``'s names (``default``: the shipped settings).
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
import trimesh

from bench import poisson
from bench.error_kinds import FAR_VOXELS, Truth, unoriented_angle
from bench.quality import MESH_OPTIONS, option_settings
from training.known_shapes import holed_box_mesh, sample_cloud, torus_on_box_parts
from bench.testsets import RESULTS, parse_list
from training.metrics import SurfaceSamples

REPO = Path(__file__).resolve().parents[1]
HOLED_BOX_SEEDS = tuple(range(3, 11))
"""The clouds of the holed box (``tests/test_engine.py``'s)."""


def largest_euler(mesh) -> int:
    """The Euler number of the largest piece (by area) of a mesh with vertices and faces."""
    pieces = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).split(
        only_watertight=False)
    return int(max(pieces, key=lambda piece: piece.area).euler_number)


class BoxFaces:
    """The example's truth samples on its box's flat faces, and how far a mesh's normals are
    from theirs."""

    def __init__(self, resolution: int):
        shape, box = torus_on_box_parts()
        self.truth = Truth(shape, resolution)
        points = self.truth.samples.points
        low, high = box.bounds
        inside = np.all((points > low - 1e-6) & (points < high + 1e-6), axis=1)
        on_face = np.any(np.isclose(points, low, atol=1e-6) | np.isclose(points, high, atol=1e-6),
                         axis=1)
        self.flat = inside & on_face & self.truth.smooth

    def deviation_deg(self, mesh) -> float:
        recon = SurfaceSamples.from_trimesh(trimesh.Trimesh(mesh.vertices, mesh.faces,
                                                            process=False), len(self.flat))
        t = self.truth.samples
        distance, index = recon.tree.query(t.points[self.flat])
        angle = unoriented_angle(t.normals[self.flat], recon.normals[index])
        return float(angle[distance < FAR_VOXELS * self.truth.voxel].mean())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh-options", default="no-median,default,median-cross2,median-cross3")
    parser.add_argument("--artifacts", type=Path, default=None,
                        help="another exported model's folder (default: the shipped model)")
    parser.add_argument("--no-poisson", action="store_true",
                        help="leave out screened Poisson (bench.poisson) on the same clouds")
    parser.add_argument("--out", type=Path, default=RESULTS / "topology.json")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    from surfr import Engine

    int8 = Engine(artifacts=args.artifacts)
    fp32 = Engine(artifacts=args.artifacts, precision="fp32")
    example = np.asarray(trimesh.load(REPO / "examples" / "example.ply", process=False).vertices,
                         np.float64)
    example_encoding = int8.encode(example)
    box_faces = BoxFaces(128)
    box = holed_box_mesh()
    box_clouds = [sample_cloud(box, seed=seed) for seed in HOLED_BOX_SEEDS]
    box_encodings = [fp32.encode(cloud) for cloud in box_clouds]
    rows = []
    print("| mesh option | example Euler (truth 0) | example box faces (deg) "
          "| holed box Euler per cloud (truth 0) |")
    print("|---|---|---|---|")
    for option in parse_list(args.mesh_options, MESH_OPTIONS, "mesh option"):
        _, kwargs = option_settings(option)
        example_mesh = int8.mesh(example_encoding, 128, **kwargs)
        row = {"option": option, "example": largest_euler(example_mesh),
               "example_box_faces_deg": box_faces.deviation_deg(example_mesh),
               "holed_box": [largest_euler(fp32.mesh(encoding, 64, **kwargs))
                             for encoding in box_encodings]}
        rows.append(row)
    if not args.no_poisson:
        example_mesh = poisson.reconstruct(example)
        rows.append({"option": "poisson", "example": largest_euler(example_mesh),
                     "example_box_faces_deg": box_faces.deviation_deg(example_mesh),
                     "holed_box": [largest_euler(poisson.reconstruct(cloud))
                                   for cloud in box_clouds]})
    for row in rows:
        option = row["option"]
        print(f"| {option} | {row['example']} | {row['example_box_faces_deg']:.2f} "
              f"| {', '.join(map(str, row['holed_box']))} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"benchmark": "topology", "model": int8.model_version,
                                    "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
