"""Hashes of every dev-set mesh, to show that a change of the code leaves the meshes' bytes alone.

    python -m bench.mesh_hashes --out mesh_hashes_before.json        # on the old code
    python -m bench.mesh_hashes --compare mesh_hashes_before.json    # on the new code

Each cloud of the dev sets (every variant) is encoded once by the default engine and meshed at
every ``--resolutions``; a mesh's hash is the sha256 of its float64 vertices and int64 faces.
``--compare`` prints the meshes whose bytes changed and exits 1 if any did. The test suite pins
a few synthetic shapes' hashes the same way (``tests/test_mesh_hashes.py``).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.testsets import DEFAULT_DATA, SETS, VARIANTS, cloud_path, load_cloud, shape_names

log = logging.getLogger("surfr.bench.mesh_hashes")


def mesh_hash(vertices: np.ndarray, faces: np.ndarray) -> str:
    """The first 16 hex digits of the sha256 of float64 vertices and int64 faces."""
    digest = hashlib.sha256(np.ascontiguousarray(vertices, np.float64).tobytes())
    digest.update(np.ascontiguousarray(faces, np.int64).tobytes())
    return digest.hexdigest()[:16]


def dev_set_hashes(data: Path, resolutions: list[int], threads: int | None) -> dict[str, str]:
    """``set/variant/shape/resolution`` → the mesh's hash ("no surface" for a failure)."""
    from surfr import Engine, NoSurfaceError

    engine = Engine(threads=threads)
    clouds = [(s, v, shape) for s in SETS for v in VARIANTS for shape in shape_names(data, s)]
    hashes = {}
    for set_name, variant, shape in tqdm(clouds, desc="clouds", unit="cloud"):
        encoding = engine.encode(load_cloud(cloud_path(data, set_name, variant, shape)))
        for resolution in resolutions:
            key = f"{set_name}/{variant}/{shape}/{resolution}"
            try:
                mesh = engine.mesh(encoding, resolution)
            except NoSurfaceError:
                hashes[key] = "no surface"
            else:
                hashes[key] = mesh_hash(mesh.vertices, mesh.faces)
    return hashes


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--resolutions", default="64,128")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--out", type=Path, default=None, help="write the hashes as JSON")
    parser.add_argument("--compare", type=Path, default=None,
                        help="a JSON written before: list the meshes whose bytes changed")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    hashes = dev_set_hashes(args.data, [int(r) for r in args.resolutions.split(",")],
                            args.threads)
    if args.out:
        args.out.write_text(json.dumps(hashes, indent=1, sort_keys=True))
    if args.compare is None:
        print(f"{len(hashes)} meshes hashed")
        return 0
    before = json.loads(args.compare.read_text())
    changed = sorted(k for k in before.keys() | hashes.keys() if before.get(k) != hashes.get(k))
    for key in changed:
        print(f"changed: {key} {before.get(key)} -> {hashes.get(key)}")
    print(f"{len(hashes)} meshes, {len(changed)} changed")
    return 1 if changed else 0


if __name__ == "__main__":
    sys.exit(main())
