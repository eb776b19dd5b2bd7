"""Which layers cost int8 its accuracy: the SDF with an int8 copy of one graph (encoder or
decoder) that keeps one layer (or a set of layers) in float32, against the float32 graphs, on the
queries a mesh really decodes.

    python -m bench.int8_layers [--graph decoder] [--clouds 8] [--keep-float NAME,NAME ...]

Calibration clouds are scans of train-cad meshes and of procedural training shapes (never a
benchmark test set, nor the val-abc meshes, which are the abc test set), clean and σ = 0.005.
Their queries are those ``Engine.mesh`` sends to the decoder at ``--resolution``. For each
variant prints the mean |ΔSDF| and the share of sign flips among queries within one voxel of the
float32 zero level (both against float32, same queries), and writes the table to ``--out``.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from tqdm import tqdm

from export.quantize import INT8_GRAPHS, gemm_to_matmul_add, quantize_graph, small_matmuls
from surfr.model.artifacts import load_artifacts
from surfr.model.engine import Engine
from surfr.model.sessions import session_options
from surfr.mesh.grid import check_resolution
from training.organic import FAMILIES
from training.samples import DEFAULT_TRAIN_MESHES
from training.scanner import scan
from training.shapes import list_mesh_files, load_mesh, rotate_and_normalise

CALIBRATION_SEED = 20261215
TRAIN_CAD = DEFAULT_TRAIN_MESHES


def calibration_meshes(count: int, rng: np.random.Generator) -> list:
    """Half train-cad meshes, half procedural shapes, unit frame, randomly rotated."""
    files = list_mesh_files(TRAIN_CAD)
    meshes = [rotate_and_normalise(load_mesh(files[i]), rng)
              for i in rng.choice(len(files), count // 2, replace=False)]
    families = list(FAMILIES.values())
    while len(meshes) < count:
        try:
            mesh = families[len(meshes) % len(families)](rng)
        except ValueError:
            continue
        if mesh.is_watertight:
            meshes.append(rotate_and_normalise(mesh, rng))
    return meshes


def recorded_queries(engine: Engine, points: np.ndarray, resolution: int) -> tuple:
    """(encoding, model-frame queries [Q, 3]) that ``engine.mesh`` decodes for ``points``
    (recorded by wrapping the engine's decoder call for one mesh)."""
    encoding = engine.encode(points)
    recorded: list[np.ndarray] = []
    model_sdf = engine.model_sdf

    def recording(encoding_, queries, timer, knn):
        recorded.append(np.array(queries, dtype=np.float32))
        return model_sdf(encoding_, queries, timer, knn)

    engine.model_sdf = recording
    try:
        engine.mesh(encoding, resolution, use_cache=False)
    finally:
        del engine.model_sdf
    return encoding, np.concatenate(recorded)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--graph", choices=sorted(INT8_GRAPHS), default="decoder")
    parser.add_argument("--clouds", type=int, default=8)
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--queries-per-cloud", type=int, default=20000)
    parser.add_argument("--keep-float", action="append", default=[],
                        help="comma-separated MatMul names kept float32 in one extra variant")
    parser.add_argument("--out", type=Path,
                        default=None, help="default: results/int8_layers_<graph>.json")
    args = parser.parse_args(argv)
    args.out = args.out or Path(__file__).parent / "results" / f"int8_layers_{args.graph}.json"
    resolution = check_resolution(args.resolution)
    rng = np.random.default_rng(CALIBRATION_SEED)
    engine = Engine(precision="fp32")
    cases = []
    for mesh in tqdm(calibration_meshes(args.clouds, rng), desc="calibration clouds"):
        for noise in (0.0, 0.005):
            points = scan(mesh, 10, noise, rng)
            encoding, queries = recorded_queries(engine, points, resolution)
            pick = rng.choice(len(queries), min(args.queries_per_cloud, len(queries)),
                              replace=False)
            cases.append((points, encoding.normalisation.to_input(queries[pick])))
    voxel = 2.0 / resolution  # model frame: the cloud's box spans about [-1, 1]
    _, graphs = load_artifacts(None, (args.graph,))
    model = gemm_to_matmul_add(onnx.load_from_string(graphs[args.graph]))
    layers = [n.name for n in model.graph.node if n.op_type == "MatMul"
              and n.name not in small_matmuls(model)]
    variants = {"int8 (all layers)": [],
                "shipped (INT8_GRAPHS keep_float)": list(INT8_GRAPHS[args.graph].keep_float)}
    variants.update({f"float {name}": [name] for name in layers})
    variants.update({f"float {spec}": spec.split(",") for spec in args.keep_float})
    role = f"_{args.graph}"  # the engine's session attribute of this graph

    def sdfs() -> list[np.ndarray]:
        """Model-frame SDF at each case's queries, the cloud encoded again."""
        out = []
        for points, queries in cases:
            encoding = engine.encode(points)
            out.append(engine.sdf(encoding, queries) * encoding.normalisation.scale)
        return out

    reference = sdfs()
    near = np.concatenate([np.abs(r) < voxel for r in reference])
    float_session = getattr(engine, role)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        source = Path(folder) / "float32.onnx"
        source.write_bytes(graphs[args.graph])
        for label, keep in tqdm(variants.items(), desc="variants"):
            out = quantize_graph(source, Path(folder) / "variant.onnx", keep_float=keep)
            setattr(engine, role, ort.InferenceSession(str(out), session_options(1),
                                                       providers=["CPUExecutionProvider"]))
            quantized = sdfs()
            diff = np.concatenate([np.abs(q - r) for q, r in zip(quantized, reference)])
            flips = np.concatenate([np.sign(q) != np.sign(r)
                                    for q, r in zip(quantized, reference)])
            rows.append({"variant": label, "float_layers": keep,
                         "mean_abs_voxels": float(diff.mean() / voxel),
                         "p99_abs_voxels": float(np.quantile(diff, 0.99) / voxel),
                         "near_sign_flips": float(flips[near].mean())})
    setattr(engine, role, float_session)
    print(f"{args.graph}: {len(cases)} clouds, {sum(len(q) for _, q in cases)} queries, resolution "
          f"{resolution}; errors against float32 in voxels")
    print(f"{'variant':42s} {'mean |Δ|':>9s} {'p99 |Δ|':>9s} {'flips<1vx':>10s}")
    for row in rows:
        print(f"{row['variant']:42s} {row['mean_abs_voxels']:9.4f} {row['p99_abs_voxels']:9.4f} "
              f"{row['near_sign_flips']:10.4f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"graph": args.graph, "resolution": resolution,
                                    "clouds": len(cases),
                                    "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
