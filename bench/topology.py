"""Topology of meshes of known genus, per mesh option: the bundled example (a torus fused to a
box, Euler 0) at 128 (int8) and the holed box (one through hole, Euler 0) over eight clouds at 64
(fp32), as ``tests/test_engine.py`` meshes them; the largest component's Euler number.

    python -m bench.topology [--mesh-options no-median,default,median-cross2,median-cross3]
                             [--out bench/results/topology.json]

``--mesh-options`` are ``bench.quality``'s names (``default``: the shipped settings).
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
import trimesh

from bench.quality import MESH_OPTIONS, option_settings
from bench.shapes import holed_box_mesh, sample_cloud
from bench.testsets import RESULTS, parse_list

REPO = Path(__file__).resolve().parents[1]
HOLED_BOX_SEEDS = tuple(range(3, 11))
"""The clouds of the holed box (``tests/test_engine.py``'s)."""


def largest_euler(mesh) -> int:
    pieces = mesh.to_trimesh().split(only_watertight=False)
    return int(max(pieces, key=lambda piece: piece.area).euler_number)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh-options", default="no-median,default,median-cross2,median-cross3")
    parser.add_argument("--out", type=Path, default=RESULTS / "topology.json")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    from surfr import Engine

    int8, fp32 = Engine(), Engine(precision="fp32")
    example = np.asarray(trimesh.load(REPO / "examples" / "example.ply", process=False).vertices,
                         np.float64)
    example_encoding = int8.encode(example)
    box = holed_box_mesh()
    box_encodings = [fp32.encode(sample_cloud(box, seed=seed)) for seed in HOLED_BOX_SEEDS]
    rows = []
    print("| mesh option | example Euler (truth 0) | holed box Euler per cloud (truth 0) |")
    print("|---|---|---|")
    for option in parse_list(args.mesh_options, MESH_OPTIONS, "mesh option"):
        _, kwargs = option_settings(option)
        row = {"option": option,
               "example": largest_euler(int8.mesh(example_encoding, 128, **kwargs)),
               "holed_box": [largest_euler(fp32.mesh(encoding, 64, **kwargs))
                             for encoding in box_encodings]}
        rows.append(row)
        print(f"| {option} | {row['example']} | {', '.join(map(str, row['holed_box']))} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"benchmark": "topology", "model": int8.model_version,
                                    "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
